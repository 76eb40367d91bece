"""Explaining failures: our search vs the same search asking pgmpy's variable elimination.

    .venv/bin/python benchmarks/explain.py [--model models/sphere_dropping --trials data/sphere_dropping/trials.parquet]
                                          [--failures 10000] [--baseline-cached 1000] [--baseline-cold 10]

Both sides run the same breadth-first search (pipeline.explain.search, the same settings,
the same failures, searched afresh one after another) and must produce identical explanation
records (tree included); they differ only in how P(goal) of a node is obtained:
- ours: the outcome's CPT entry when every parent of the outcome is given or set (exact: the
  parents block every other path), otherwise CausalModel.p_goal on the precomputed joint;
- baseline: pgmpy's VariableElimination on the mutilated network
  (pipeline.causal.bn.mutilated_query).
Compared like with like, twice:
- cached: both with the explainer's P and support cache across failures (what the stage
  does), from an empty cache at the first failure;
- cold: both with cache=False, the model asked at every node of every search.
The goal figures (p99 <= 5 ms a failure, 10,000 failures < 10 s) are ours, cached, for the
full record with its search tree (what the stage writes for reviewable trials); the record
without the tree (every other trial) and the stage's reuse of a search across failures
with the same states are reported too. Times are per explanation record, CPU time of the
process (a shared machine inflates wall time; wall is printed beside it).
Without --model, a sphere model with the paper's DAG (xOff, yOff, contSize, contHeight ->
inCont, held by `required` arcs) is fitted on the planted sphere table of the tests
(tests/planted.py). Ends with one JSON line of the figures and goals.
"""

from __future__ import annotations

import argparse
import json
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


def run(ex: Explainer, values: list[dict], with_tree: bool = True, reuse: bool = False) -> tuple[np.ndarray, np.ndarray, float, list[dict]]:
    """Wall and CPU time (ms) per explanation record, total wall time (s), the records."""
    lat = np.empty(len(values))
    cpu = np.empty(len(values))
    recs = []
    t0 = time.perf_counter()
    for i, v in enumerate(values):
        t, c = time.perf_counter(), time.process_time()
        recs.append(explanation_record(ex, v, with_tree=with_tree))
        lat[i], cpu[i] = time.perf_counter() - t, time.process_time() - c
    return lat * 1000.0, cpu * 1000.0, time.perf_counter() - t0, recs


def show(name: str, lat: np.ndarray, cpu: np.ndarray, total: float) -> dict:
    """Print one side's figures; return them."""
    fig = {
        "failures": len(lat),
        "cpu_median_ms": round(float(np.median(cpu)), 4),
        "cpu_p99_ms": round(float(np.percentile(cpu, 99)), 4),
        "cpu_s": round(float(cpu.sum() / 1000), 3),
        "wall_median_ms": round(float(np.median(lat)), 4),
        "wall_p99_ms": round(float(np.percentile(lat, 99)), 4),
        "wall_s": round(total, 3),
    }
    print(
        f"{name:<32} {len(lat):>6} failures  cpu median {fig['cpu_median_ms']:9.3f} ms  p99 {fig['cpu_p99_ms']:9.3f} ms"
        f"  total {fig['cpu_s']:8.2f} s   (wall median {fig['wall_median_ms']:9.3f} ms, p99 {fig['wall_p99_ms']:9.3f} ms,"
        f" total {total:.2f} s)"
    )
    return fig


def same(a: list[dict], b: list[dict]) -> bool:
    """Identical explanations (search_ms aside; P within 1e-9: two inference routines)."""
    def close(x, y):
        return (x is None and y is None) or (x is not None and y is not None and abs(x - y) < 1e-9)

    return len(a) == len(b) and all(
        x["found"] == y["found"] and x["solution_intervals"] == y["solution_intervals"] and x["changed"] == y["changed"]
        and close(x["p_now"], y["p_now"]) and close(x["p_solution"], y["p_solution"])
        and [dict(n, p=0) for n in x["tree"]] == [dict(n, p=0) for n in y["tree"]]
        and all(close(n["p"], k["p"]) for n, k in zip(x["tree"], y["tree"]))
        for x, y in zip(a, b)
    )


PAPER_PARENTS = ["xOff", "yOff", "contSize", "contHeight"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", help="a model folder (default: fit the planted sphere table, paper's DAG)")
    ap.add_argument("--trials", help="the trials table whose failures are explained (with --model)")
    ap.add_argument("--planted-rows", type=int, default=60000, help="rows of the planted table (without --model)")
    ap.add_argument("--failures", type=int, default=10000, help="failures explained by our search")
    ap.add_argument("--baseline-cached", type=int, default=1000, help="failures explained by the cached baseline")
    ap.add_argument("--baseline-cold", type=int, default=10, help="failures explained by both sides without a cache")
    args = ap.parse_args()

    spec = load_task("sphere_dropping")
    if args.model:
        m = CausalModel.load(args.model)
        df = pd.read_parquet(args.trials)
        source = f"{args.model} on {args.trials}"
    else:
        from planted import sphere_frame

        from pipeline.causal.params import LearnParams

        df = sphere_frame(args.planted_rows, seed=0)
        orient = [["contType", "contHeight"], ["contType", "contSize"], ["contType", "contCurvature"], ["contSize", "contHeight"]]
        params = LearnParams(required=[[p, "inCont"] for p in PAPER_PARENTS], orient=orient, cv={"folds": 0})
        m = fit_model(df, spec, params)
        if sorted(m.parents(m.outcome)) != sorted(PAPER_PARENTS):
            raise SystemExit(f"the planted model's outcome parents are {m.parents(m.outcome)}, not the paper's")
        source = f"planted sphere table, {args.planted_rows} rows, paper's DAG"
    settings = search_settings(Params(), m.spec)
    values = failure_values(m, df, args.failures)
    n_distinct = len({tuple(sorted(m.to_states(v)[0].items())) for v in values})
    print(f"model: {source}; outcome parents {m.parents(m.outcome)}; {len(values)} failures ({n_distinct} distinct states)")
    print(f"settings: epsilon {settings.epsilon}, min_support {settings.min_support}, priority {list(settings.priority)}")
    ve = VariableEliminationModel(m)
    out: dict = {"benchmark": "explain", "model": source, "outcome_parents": m.parents(m.outcome)}

    print("-- cached (P and support cached across failures, each failure searched afresh)")
    lat, cpu, total, recs = run(Explainer(m, settings, remember=False), values)
    ours = show("ours, record with tree", lat, cpu, total)
    lat_n, cpu_n, total_n, _ = run(Explainer(m, settings, remember=False), values, with_tree=False)
    ours_nt = show("ours, record without tree", lat_n, cpu_n, total_n)
    lat_s, cpu_s, total_s, _ = run(Explainer(m, settings), values, with_tree=False)
    stage = show("ours, stage (reuse, no tree)", lat_s, cpu_s, total_s)
    nb = min(args.baseline_cached, len(values))
    lat_b, cpu_b, total_b, recs_b = run(Explainer(ve, settings, remember=False), values[:nb])
    base = show("baseline VE, record with tree", lat_b, cpu_b, total_b)
    ok_cached = same(recs[:nb], recs_b)
    # Like with like: ours on the same first nb failures, from its own empty cache above.
    ours_nb = show("ours, the same failures", lat[:nb], cpu[:nb], float(lat[:nb].sum() / 1000))
    r_cached = ours_nb["cpu_s"] and base["cpu_s"] / ours_nb["cpu_s"]
    print(f"same explanations: {ok_cached}; ratio (baseline / ours, CPU, {nb} failures): {r_cached:.1f}x")
    out["cached"] = {"ours_with_tree": ours, "ours_without_tree": ours_nt, "ours_stage_reuse": stage,
                     "baseline": base, "ours_same_failures": ours_nb, "ratio_cpu": round(r_cached, 2), "same": ok_cached}

    print("-- cold (no cache: the model is asked at every node)")
    nc = min(args.baseline_cold, len(values))
    lat_c, cpu_c, total_c, recs_c = run(Explainer(m, settings, cache=False), values[:nc])
    ours_c = show("ours", lat_c, cpu_c, total_c)
    lat_v, cpu_v, total_v, recs_v = run(Explainer(ve, settings, cache=False), values[:nc])
    base_c = show("baseline VE", lat_v, cpu_v, total_v)
    ok_cold = same(recs_c, recs_v) and same(recs_c, recs[:nc])
    r_cold = base_c["cpu_s"] / ours_c["cpu_s"] if ours_c["cpu_s"] else float("nan")
    print(f"same explanations: {ok_cold}; ratio (baseline / ours, CPU, {nc} failures): {r_cold:.1f}x")
    out["cold"] = {"ours": ours_c, "baseline": base_c, "ratio_cpu": round(r_cold, 2), "same": ok_cold}

    per_10k = ours["cpu_s"] * 10000 / len(values)
    goals = {
        "p99_cpu_ms": {"goal": 5.0, "value": ours["cpu_p99_ms"], "met": ours["cpu_p99_ms"] <= 5.0},
        "cpu_s_per_10000_failures": {"goal": 10.0, "value": round(per_10k, 2), "met": per_10k < 10.0},
    }
    print(f"goals (ours, cached, record with tree): p99 {ours['cpu_p99_ms']:.2f} ms CPU (goal <= 5: "
          f"{'met' if goals['p99_cpu_ms']['met'] else 'missed'}); 10,000 failures {per_10k:.1f} CPU-s (goal < 10: "
          f"{'met' if goals['cpu_s_per_10000_failures']['met'] else 'missed'})")
    out["goals"] = goals
    print(json.dumps(out))
    return 0 if ok_cached and ok_cold else 1


if __name__ == "__main__":
    sys.exit(main())
