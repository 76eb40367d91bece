"""Benchmark: drawing the sim2real figures with the fixed layout against constrained layout,
and the whole `whyfail sim2real` command before and after.

1. Drawing: the figures of the default run (`cpt_<task>.png`, `sim2real_<task>_<robot>.png`,
   `adapt_curve_<task>.png`: the same inputs as the stage, built from the run's models,
   trials tables and learning-curve tables) drawn to PNG by this tree's `pipeline.plots`
   (the fixed layout) and by `pipeline/plots.py` of BASELINE, the last commit drawing with
   matplotlib's constrained layout, loaded from git into the same process. The two
   alternate figure by figure in each round; CPU time of this process (other work on the
   machine inflates wall time more than CPU time), the median round of each.
2. Command (`--command`): `whyfail sim2real` on the run's three tasks as the stage runs it
   (`stages/sim2real.py` with the run's params.yaml), a child process from start to its
   metrics written: this tree against a copy of BASELINE's tree (`git archive`), PYTHONPATH
   set to each, alternating; wall time and the child's CPU time. `--workers 1` by default,
   so the CPU time is the whole stage's and the two never run at once.

    python benchmarks/plots.py [--run DIR] [--rounds 3] [--command] [--command-rounds 2]

DIR holds the default run's outputs (models/, data/, metrics/adapt_curve_*.csv, params.yaml;
default: this repository). Ends with one JSON line of the figures and goals.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MPLBACKEND", "Agg")

import pandas as pd  # noqa: E402
import yaml  # noqa: E402

from pipeline import plots, sim2real  # noqa: E402
from pipeline.causal.model import CausalModel  # noqa: E402
from pipeline.cli.sim2real import Params, axes_of  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
BASELINE = "b62899a"  # pipeline/plots.py with Figure(..., layout="constrained")
TASKS = ("cube_stacking", "sphere_dropping", "cube_tower")
GOAL_DRAW = 2.0  # constrained / fixed CPU time of drawing the figures


def load_baseline_plots(commit: str):
    """`pipeline/plots.py` as it was at `commit`, imported as a module of its own."""
    src = subprocess.check_output(["git", "-C", str(REPO), "show", f"{commit}:pipeline/plots.py"], text=True)
    name = "whyfail_plots_baseline"
    spec = importlib.util.spec_from_loader(name, loader=None)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod  # dataclasses look their module up
    exec(compile(src, f"{commit}:pipeline/plots.py", "exec"), mod.__dict__)
    return mod


def figure_calls(run: Path) -> list[tuple[str, str, tuple, dict]]:
    """The plot calls the sim2real stage makes on the run (name, file, args, kwargs): the
    figure inputs built by this tree's `write_task_figures` (the DAG, drawn by Pillow, left
    out), the learning curve from the run's table."""
    params = Params(**yaml.safe_load((run / "params.yaml").read_text())["sim2real"])
    calls: list = []
    real = {n: getattr(plots, n) for n in ("plot_cpt", "plot_sim_vs_real", "_write_dag")}
    plots.plot_cpt = lambda path, *a, **k: calls.append(("plot_cpt", Path(path).name, a, k)) or Path(path)
    plots.plot_sim_vs_real = lambda path, *a, **k: calls.append(("plot_sim_vs_real", Path(path).name, a, k)) or Path(path)
    plots._write_dag = lambda model, out_dir, task: Path(out_dir) / f"dag_{task}.png"
    try:
        for task in TASKS:
            model = CausalModel.load(run / "models" / task)
            trials = pd.read_parquet(run / "data" / task / "trials.parquet")
            real_rows = trials[trials["source"] == "real"]
            pv = params.point_variables.get(task) or sim2real.default_point_variables(model.spec, real_rows)
            result = sim2real.evaluate_task(model, trials, pv, params.seed, params.resamples, params.level, "none")
            plots.write_task_figures(model, result, run, axes_of(params, model.spec), params.cpt_panels.get(task))
            curve = pd.read_csv(run / "metrics" / f"adapt_curve_{task}.csv")
            calls.append(("plot_learning_curve", f"adapt_curve_{task}.png", (curve, task), {}))
    finally:
        for n, f in real.items():
            setattr(plots, n, f)
    return calls


def draw(mod, call, out: Path) -> float:
    """CPU seconds to draw one figure to a PNG in `out` with module `mod`."""
    name, fname, a, k = call
    t0 = time.process_time()
    if name == "plot_learning_curve":
        mod.plot_learning_curve(*a, out / fname)
    else:
        getattr(mod, name)(out / fname, *a, **k)
    return time.process_time() - t0


def bench_drawing(run: Path, rounds: int) -> dict:
    old = load_baseline_plots(BASELINE)
    calls = figure_calls(run)
    with tempfile.TemporaryDirectory() as tmp:
        out_old, out_new = Path(tmp, "constrained"), Path(tmp, "fixed")
        out_old.mkdir()
        out_new.mkdir()
        for c in calls:  # warm-up: fonts, mathtext, caches
            draw(old, c, out_old)
            draw(plots, c, out_new)
        per = {c[1]: {"constrained": [], "fixed": []} for c in calls}
        t_old, t_new = [], []
        for r in range(rounds):
            a = b = 0.0
            for c in calls:  # alternate figure by figure, the order flipped every round
                for label, mod, out in (("constrained", old, out_old), ("fixed", plots, out_new))[:: 1 if r % 2 == 0 else -1]:
                    dt = draw(mod, c, out)
                    per[c[1]][label].append(dt)
                    if label == "constrained":
                        a += dt
                    else:
                        b += dt
            t_old.append(a)
            t_new.append(b)
            print(f"round {r + 1}: constrained {a:.2f} CPU-s, fixed {b:.2f} CPU-s, ratio {a / b:.2f}")
        size_old = sum(p.stat().st_size for p in out_old.iterdir())
        size_new = sum(p.stat().st_size for p in out_new.iterdir())
    print(f"{'figure':<36} {'constrained':>11} {'fixed':>7} {'ratio':>6}")
    figures = {}
    for name, d in per.items():
        mo, mn = statistics.median(d["constrained"]), statistics.median(d["fixed"])
        figures[name] = {"constrained_s": round(mo, 4), "fixed_s": round(mn, 4), "ratio": round(mo / mn, 2)}
        print(f"{name:<36} {mo:>11.3f} {mn:>7.3f} {mo / mn:>6.2f}")
    mo, mn = statistics.median(t_old), statistics.median(t_new)
    print(f"all {len(calls)} figures: constrained {mo:.2f} CPU-s, fixed {mn:.2f} CPU-s: {mo / mn:.2f}x less CPU; "
          f"PNG bytes {size_old} -> {size_new}")
    return {"figures": len(calls), "rounds": rounds, "constrained_cpu_s": round(mo, 3), "fixed_cpu_s": round(mn, 3),
            "ratio": round(mo / mn, 2), "png_bytes": {"constrained": size_old, "fixed": size_new}, "per_figure": figures}


def bench_command(run: Path, rounds: int, workers: int) -> dict:
    """`whyfail sim2real` of the run's tasks, this tree against a copy of BASELINE's tree."""
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp, "baseline")  # a copy of the baseline's tree (git archive)
        base.mkdir()
        archive = subprocess.run(["git", "-C", str(REPO), "archive", BASELINE, "pipeline", "stages"],
                                 check=True, capture_output=True).stdout
        subprocess.run(["tar", "-x", "-C", str(base)], input=archive, check=True)
        results: dict[str, list[tuple[float, float]]] = {"constrained": [], "fixed": []}
        for r in range(rounds):
            for label, tree in (("constrained", base), ("fixed", REPO))[:: 1 if r % 2 == 0 else -1]:
                out = Path(tmp, f"{label}-{r}")
                # The stage's own entry point (as `dvc repro` runs it: the run's params.yaml).
                args = [sys.executable, str(tree / "stages" / "sim2real.py")]
                for task in TASKS:
                    args += [str(run / "models" / task), str(run / "data" / task / "trials.parquet")]
                args += ["--out", str(out / "metrics"), "--plots", str(out / "plots"), "--workers", str(workers)]
                env = dict(os.environ, PYTHONPATH=str(tree), MPLBACKEND="Agg", CI="1")
                before = resource.getrusage(resource.RUSAGE_CHILDREN)
                t0 = time.perf_counter()
                subprocess.run(args, cwd=run, env=env, check=True, stdout=subprocess.DEVNULL)
                wall = time.perf_counter() - t0
                after = resource.getrusage(resource.RUSAGE_CHILDREN)
                cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
                results[label].append((wall, cpu))
                print(f"command round {r + 1}, {label}: {wall:.1f} s wall, {cpu:.1f} CPU-s")
    med = {k: (statistics.median(w for w, _ in v), statistics.median(c for _, c in v)) for k, v in results.items()}
    ratio_wall, ratio_cpu = med["constrained"][0] / med["fixed"][0], med["constrained"][1] / med["fixed"][1]
    print(f"whyfail sim2real (--workers {workers}): constrained {med['constrained'][0]:.1f} s / "
          f"{med['constrained'][1]:.1f} CPU-s, fixed {med['fixed'][0]:.1f} s / {med['fixed'][1]:.1f} CPU-s: "
          f"{ratio_wall:.2f}x wall, {ratio_cpu:.2f}x CPU")
    return {"rounds": rounds, "workers": workers,
            "constrained": {"wall_s": round(med["constrained"][0], 2), "cpu_s": round(med["constrained"][1], 2)},
            "fixed": {"wall_s": round(med["fixed"][0], 2), "cpu_s": round(med["fixed"][1], 2)},
            "ratio_wall": round(ratio_wall, 2), "ratio_cpu": round(ratio_cpu, 2)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", type=Path, default=REPO, help="folder of the default run's outputs")
    ap.add_argument("--rounds", type=int, default=3, help="rounds of drawing every figure both ways")
    ap.add_argument("--command", action="store_true", help="also time the whole whyfail sim2real command")
    ap.add_argument("--command-rounds", type=int, default=2)
    ap.add_argument("--workers", type=int, default=1, help="--workers of the timed command")
    args = ap.parse_args()
    run = args.run.resolve()
    out = {"benchmark": "plots", "baseline": BASELINE, "drawing": bench_drawing(run, args.rounds)}
    if args.command:
        out["command"] = bench_command(run, args.command_rounds, args.workers)
    out["goals"] = {"drawing_ratio_min": {"goal": GOAL_DRAW, "value": out["drawing"]["ratio"],
                                          "met": out["drawing"]["ratio"] >= GOAL_DRAW}}
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
