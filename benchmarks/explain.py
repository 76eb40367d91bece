"""Explaining failures: our search vs a breadth-first search asking pgmpy at every node.

    .venv/bin/python benchmarks/explain.py [--model models/sphere_dropping --trials data/sphere_dropping/trials.parquet]
                                          [--failures 10000] [--baseline-failures 200]

Both run the same breadth-first search (pipeline.explain.search, the same settings, the
same failures) and produce the same explanation records; they differ in how P(goal) of a
node is obtained:
- ours: the outcome's CPT entry when every parent of the outcome is given or set (exact:
  the parents block every other path), otherwise CausalModel.p_goal on the precomputed
  joint; P and support cached per configuration across failures. Failures are searched
  afresh (no reuse of a search across failures with the same states), so the latency is
  that of a new failure; the stage also reuses searches, timed separately ("ours + reuse").
- baseline: pgmpy's VariableElimination on the mutilated network at every node
  (pipeline.causal.bn.mutilated_query), no caching.
Without --model, a sphere model is fitted on the planted sphere table of the tests
(tests/planted.py). Per-failure latency is the wall time (and the process CPU time, which a
busy shared machine does not inflate) of one explanation record with its search tree;
throughput is failures per second in one process. Both searches must give identical records.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from pipeline.causal import bn as bnlib  # noqa: E402
from pipeline.causal.model import CausalModel, fit_model  # noqa: E402
from pipeline.cli.explain import Params, search_settings  # noqa: E402
from pipeline.explain.batch import failed_trials  # noqa: E402
from pipeline.explain.records import explanation_record  # noqa: E402
from pipeline.explain.search import Explainer  # noqa: E402
from pipeline.tasks import load_task  # noqa: E402


class VariableEliminationModel:
    """The model's protocol with P(goal) from pgmpy's VariableElimination at every call."""

    def __init__(self, m: CausalModel):
        self.m = m
        self.spec, self.outcome, self.nodes, self.intervals = m.spec, m.outcome, m.nodes, m.intervals
        self.bn = m.bn
        self.goal = m.goal_states

    def parents(self, node):
        return self.m.parents(node)

    def states(self, var):
        return self.m.states(var)

    def to_states(self, values):
        return self.m.to_states(values)

    def support(self, var, config):
        return self.m.support(var, config)

    def p_goal(self, evidence, do={}):
        dist = bnlib.mutilated_query(self.bn, self.outcome, evidence, do)
        return sum(dist[g] for g in self.goal) / sum(dist.values())


def failure_values(m: CausalModel, df: pd.DataFrame, n: int) -> list[dict]:
    """The model-variable values of the first n failures (cycled if there are fewer)."""
    failed = failed_trials(df, m.outcome, m.spec.outcome.goal)
    names = [v.name for v in m.spec.model_variables if v.name in failed.columns]
    rows = failed[names].to_dict("records")
    if not rows:
        raise SystemExit("no failures in the table")
    return [rows[i % len(rows)] for i in range(n)]


def run(ex: Explainer, values: list[dict]) -> tuple[np.ndarray, np.ndarray, float, list[dict]]:
    """Wall and CPU time (ms) per explanation record (tree included), total wall time (s)."""
    lat = np.empty(len(values))
    cpu = np.empty(len(values))
    recs = []
    t0 = time.perf_counter()
    for i, v in enumerate(values):
        t, c = time.perf_counter(), time.process_time()
        recs.append(explanation_record(ex, v))
        lat[i], cpu[i] = time.perf_counter() - t, time.process_time() - c
    return lat * 1000.0, cpu * 1000.0, time.perf_counter() - t0, recs


def show(name: str, lat: np.ndarray, cpu: np.ndarray, total: float) -> float:
    rate = len(lat) / total
    print(
        f"{name:<14} {len(lat):>6} failures  wall median {np.median(lat):8.3f} ms  p99 {np.percentile(lat, 99):8.3f} ms"
        f"  (cpu p99 {np.percentile(cpu, 99):8.3f} ms)  {rate:8.0f} failures/s  ({total:.2f} s wall, "
        f"{cpu.sum() / 1000:.2f} s cpu)"
    )
    return rate


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", help="a model folder (default: fit the planted sphere table)")
    ap.add_argument("--trials", help="the trials table whose failures are explained (with --model)")
    ap.add_argument("--planted-rows", type=int, default=60000, help="rows of the planted table (without --model)")
    ap.add_argument("--failures", type=int, default=10000, help="failures explained by our search")
    ap.add_argument("--baseline-failures", type=int, default=200, help="failures explained by the baseline")
    args = ap.parse_args()

    spec = load_task("sphere_dropping")
    if args.model:
        m = CausalModel.load(args.model)
        df = pd.read_parquet(args.trials)
        source = f"{args.model} on {args.trials}"
    else:
        from planted import sphere_frame

        df = sphere_frame(args.planted_rows, seed=0)
        m = fit_model(df, spec)
        source = f"planted sphere table, {args.planted_rows} rows"
    params = Params()
    settings = search_settings(params, m.spec)
    values = failure_values(m, df, args.failures)
    n_distinct = len({tuple(sorted(m.to_states(v)[0].items())) for v in values})
    print(f"model: {source}; outcome parents {m.parents(m.outcome)}; {len(values)} failures ({n_distinct} distinct states)")
    print(f"settings: epsilon {settings.epsilon}, min_support {settings.min_support}, priority {list(settings.priority)}")

    ours = Explainer(m, settings, remember=False)
    lat, cpu, total, recs = run(ours, values)
    rate_ours = show("ours", lat, cpu, total)
    reuse = Explainer(m, settings)
    lat_r, cpu_r, total_r, _ = run(reuse, values)
    show("ours + reuse", lat_r, cpu_r, total_r)

    nb = min(args.baseline_failures, len(values))
    base = Explainer(VariableEliminationModel(m), settings, cache=False)
    lat_b, cpu_b, total_b, recs_b = run(base, values[:nb])
    rate_base = show("baseline (VE)", lat_b, cpu_b, total_b)

    same = all(
        a["found"] == b["found"] and a["solution_intervals"] == b["solution_intervals"] and a["tree"] == b["tree"]
        and abs(a["p_now"] - b["p_now"]) < 1e-9 and (a["p_solution"] is None or abs(a["p_solution"] - b["p_solution"]) < 1e-9)
        for a, b in zip(recs[:nb], recs_b)
    )
    print(f"same explanations on the {nb} shared failures: {same}")
    print(
        f"ratio (baseline / ours): median latency {np.median(lat_b) / np.median(lat[:nb]):.0f}x, "
        f"p99 latency {np.percentile(lat_b, 99) / np.percentile(lat, 99):.0f}x, throughput {rate_ours / rate_base:.0f}x"
    )
    print(f"10,000 failures, ours: {10000 / rate_ours:.2f} s wall, {cpu.sum() / 1000 * 10000 / len(cpu):.2f} s cpu "
          f"in one process (goal < 10 s); "
          f"p99 {np.percentile(lat, 99):.3f} ms wall, {np.percentile(cpu, 99):.3f} ms cpu (goal < 5 ms)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
