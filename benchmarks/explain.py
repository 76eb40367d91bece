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

The whole stage command, old code against new (`--stage`):

    .venv/bin/python benchmarks/explain.py --stage RUN_DIR --baseline-commit REV [--workers 0]
                                          [--rows N] [--rounds 1] [--tasks cube_stacking ...]

RUN_DIR holds models/<task>/, data/<task>/trials.parquet and params.yaml (e.g. a finished
paper run). Both sides run `whyfail explain TASK ... --params params.yaml --metrics metrics`
(process start to every output written) in their own scratch folder on the same inputs
(with --rows, the first N rows of each trials table): the baseline from `git archive REV`
(PYTHONPATH on that tree, default --workers), this tree with `--workers W`. Wall and CPU
(user + sys of the command and its workers) per side, rounds alternating, the ratio of the
medians, and whether every output (explanations/*.parquet, *.jsonl, metrics/explain_*.json)
is the same bytes. Goal: the new command >= 2x faster (wall) on 2 cores; the wall ratio
means it only when the two cores are free (CPU is printed too: on a loaded host it is the
figure that compares).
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


STAGE_GOAL = 2.0


def _stage_inputs(run_dir: Path, tasks: list[str], rows: int | None, into: Path) -> None:
    """models/, data/<task>/trials.parquet (the first `rows` rows) and params.yaml of
    `run_dir`, linked or written into `into`."""
    import shutil

    import pyarrow.parquet as pq

    into.mkdir(parents=True)
    shutil.copy(run_dir / "params.yaml", into / "params.yaml")
    for task in tasks:
        (into / "models").mkdir(exist_ok=True)
        (into / "models" / task).symlink_to((run_dir / "models" / task).resolve())
        d = into / "data" / task
        d.mkdir(parents=True)
        src = run_dir / "data" / task / "trials.parquet"
        if rows is None:
            (d / "trials.parquet").symlink_to(src.resolve())
        else:
            pq.write_table(pq.read_table(src).slice(0, rows), d / "trials.parquet")


def _run_command(src: Path, cwd: Path, args: list[str]) -> tuple[float, float]:
    """(wall s, CPU s of it and its children) of `whyfail explain ARGS` on the code in `src`."""
    import os
    import resource
    import shutil
    import subprocess

    for out in ("explanations", "metrics"):
        shutil.rmtree(cwd / out, ignore_errors=True)
    env = {**os.environ, "PYTHONPATH": str(src), "CI": "true"}
    env.pop("WHYFAIL_PROGRESS", None)
    cmd = [sys.executable, "-c", "import sys; from pipeline.cli import main; sys.exit(main(sys.argv[1:]))",
           "explain", *args]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=cwd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode:
        raise SystemExit(f"{src}: whyfail explain failed ({proc.returncode}):\n{proc.stderr[-2000:]}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu


def _outputs(cwd: Path) -> dict[str, Path]:
    files = sorted((cwd / "explanations").glob("*.parquet")) + sorted((cwd / "explanations").glob("*.jsonl"))
    files += sorted((cwd / "metrics").glob("explain_*.json"))
    return {str(p.relative_to(cwd)): p for p in files}


def _same_files(a: dict[str, Path], b: dict[str, Path]) -> bool:
    import filecmp

    return sorted(a) == sorted(b) and all(filecmp.cmp(a[k], b[k], shallow=False) for k in a)


def stage_main(args) -> int:
    """The whole stage command at a given scale: the code of --baseline-commit vs this tree."""
    import subprocess
    import tempfile

    run_dir = Path(args.stage)
    tasks = args.tasks or ["cube_stacking", "sphere_dropping", "cube_tower"]
    scratch = Path(tempfile.mkdtemp(prefix="explain-stage-", dir=args.scratch))
    try:
        base_src = scratch / "baseline-src"
        base_src.mkdir()
        rev = subprocess.run(["git", "-C", str(ROOT), "rev-parse", args.baseline_commit], check=True,
                             capture_output=True, text=True).stdout.strip()
        tar = subprocess.run(["git", "-C", str(ROOT), "archive", rev], check=True, capture_output=True).stdout
        subprocess.run(["tar", "-x", "-C", str(base_src)], input=tar, check=True)
        sides = {"baseline": (base_src, scratch / "baseline"), "new": (ROOT, scratch / "new")}
        for _, cwd in sides.values():
            _stage_inputs(run_dir, tasks, args.rows, cwd)
        common = [*tasks, "--params", "params.yaml", "--metrics", "metrics"]
        argv = {"baseline": common, "new": [*common, "--workers", str(args.workers)]}
        times: dict[str, list[tuple[float, float]]] = {"baseline": [], "new": []}
        same = True
        for r in range(args.rounds):
            for name in ("baseline", "new") if r % 2 == 0 else ("new", "baseline"):
                src, cwd = sides[name]
                wall, cpu = _run_command(src, cwd, argv[name])
                times[name].append((wall, cpu))
                print(f"round {r + 1} {name:<9} wall {wall:8.2f} s  CPU {cpu:8.2f} s", flush=True)
            outs = {name: _outputs(cwd) for name, (_, cwd) in sides.items()}
            same = same and bool(outs["new"]) and _same_files(outs["baseline"], outs["new"])
        med = {k: (float(np.median([w for w, _ in v])), float(np.median([c for _, c in v]))) for k, v in times.items()}
        ratio = med["baseline"][0] / med["new"][0]
        ratio_cpu = med["baseline"][1] / med["new"][1]
        n_out = len(outs["new"])
        print(f"baseline {rev[:10]}: wall {med['baseline'][0]:.2f} s, CPU {med['baseline'][1]:.2f} s; "
              f"new (--workers {args.workers}): wall {med['new'][0]:.2f} s, CPU {med['new'][1]:.2f} s")
        print(f"ratio (baseline / new): wall {ratio:.2f}x, CPU {ratio_cpu:.2f}x; the {n_out} outputs the same bytes: {same}")
        print(json.dumps({
            "benchmark": "explain_stage", "run_dir": str(run_dir), "tasks": tasks, "rows": args.rows,
            "baseline_commit": rev, "workers": args.workers, "rounds": args.rounds,
            "baseline": {"wall_s": round(med["baseline"][0], 2), "cpu_s": round(med["baseline"][1], 2)},
            "new": {"wall_s": round(med["new"][0], 2), "cpu_s": round(med["new"][1], 2)},
            "ratio_wall": round(ratio, 3), "ratio_cpu": round(ratio_cpu, 3), "same_bytes": same,
            "goals": {"ratio_wall": {"goal": STAGE_GOAL, "value": round(ratio, 3), "met": ratio >= STAGE_GOAL}},
        }))
        return 0 if same else 1
    finally:
        import shutil

        shutil.rmtree(scratch, ignore_errors=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--stage", metavar="RUN_DIR", help="time the whole stage command on RUN_DIR's models and data "
                    "(with --baseline-commit)")
    ap.add_argument("--baseline-commit", default="HEAD", help="the old code's commit (with --stage)")
    ap.add_argument("--workers", type=int, default=0, help="--workers of the new side (with --stage; 0: all cores)")
    ap.add_argument("--rows", type=int, help="the first N rows of each trials table (with --stage; default: all)")
    ap.add_argument("--rounds", type=int, default=1, help="runs of each side, alternating (with --stage)")
    ap.add_argument("--tasks", nargs="+", help="tasks (with --stage; default: cube_stacking sphere_dropping cube_tower)")
    ap.add_argument("--scratch", help="folder for the two sides' outputs (with --stage; default: the system's temp)")
    ap.add_argument("--model", help="a model folder (default: fit the planted sphere table, paper's DAG)")
    ap.add_argument("--trials", help="the trials table whose failures are explained (with --model)")
    ap.add_argument("--planted-rows", type=int, default=60000, help="rows of the planted table (without --model)")
    ap.add_argument("--failures", type=int, default=10000, help="failures explained by our search")
    ap.add_argument("--baseline-cached", type=int, default=1000, help="failures explained by the cached baseline")
    ap.add_argument("--baseline-cold", type=int, default=10, help="failures explained by both sides without a cache")
    args = ap.parse_args()
    if args.stage:
        return stage_main(args)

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
