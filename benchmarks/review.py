"""Benchmark: the review of N failures, as a kernel and as a command.

1. Kernel: `pipeline.review.log.save_review` of a built review to .rrd with send_columns (the
   stage's way) against one log call per pose (the baseline), side by side in one run.
2. Command: `whyfail review MODEL --data DIR --explanations FILE.parquet --failures N --save
   FILE.rrd` as a child process, from process start to the .rrd written (start-up, model load,
   reading the Parquet tables and the explanations, re-simulating the trials and their fixes at
   240 Hz, building, saving), wall and CPU time, against the goal of 1.5 s; side by side in the
   same run, the floor no review can go under: a Python process that only imports rerun
   (`python -c "import rerun"`, which brings NumPy and pyarrow), and one that imports what a
   review must (rerun and rerun.blueprint, pyarrow.parquet, pydantic, pybullet).

Real inputs: cube trials simulated in pybullet with trajectories at --record-hz, written by
TrialWriter and tabulated by `whyfail tabulate`, a model learned from them, and every
failure's explanation record from the search, written as the explain stage writes them.

    .venv/bin/python benchmarks/review.py [--failures 100] [--record-hz 30] [--repeat 3] [--command-failures 5]

3. Browser (`--browser`): `whyfail review --serve` of --browser-failures failures opened in
   headless Chromium (tests/review/cdp.py), from the page's navigation to the viewer ready
   (the review's recording active, nothing loading, every trial's views there) and to the time
   cursor at the failure (since_failure 0), against the goal of 20 s; side by side,
   interleaved, the same served by another checkout (`--baseline-root DIR`, e.g. the release
   before: `git archive <commit> | tar -x -C DIR`), and their ratio. The inputs are made by the
   pipeline's commands (simulate, tabulate, learn, explain), so every trial is re-simulated at
   240 Hz as in the pipeline's own review.

    .venv/bin/python benchmarks/review.py --browser --browser-failures 20 --baseline-root OLD_CHECKOUT [--repeat 2]

Ends with one JSON line of the figures and goals.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import statistics
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("RERUN_ANALYTICS", "0")

import pandas as pd  # noqa: E402

from pipeline.review.content import build_review, select_trials  # noqa: E402
from pipeline.review.cpt import outcome_cpt  # noqa: E402
from pipeline.review.log import save_review  # noqa: E402
from pipeline.causal.model import fit_model  # noqa: E402
from pipeline.explain.records import explanation_record  # noqa: E402
from pipeline.explain.search import Explainer, SearchSettings  # noqa: E402
from pipeline.sim.physics import resolve_profile  # noqa: E402
from pipeline.sim.simulator import Simulator  # noqa: E402
from pipeline.tasks import load_task, sample_values, trial_rng  # noqa: E402


def simulate_failures(n_failures: int, record_hz: float, seed: int = 0):
    """Simulate cube trials until `n_failures` failed; returns (trials frame, trajectories)."""
    spec = load_task("cube_stacking")
    rows, trajs = [], {}
    with Simulator(spec, resolve_profile("default", spec.name), record_hz=record_hz) as sim:
        k = 0
        while sum(not r["onTop"] for r in rows) < n_failures:
            values = sample_values(spec, trial_rng(seed, k))
            res = sim.run_trial(values, trial_rng(seed, k), record=True)
            tid = f"bench-{k:06d}"
            rows.append({"trial_id": tid, "source": "sim", "has_trajectory": not res.outcome, **res.values, "onTop": res.outcome})
            if not res.outcome:
                trajs[tid] = res.trajectory
            k += 1
    return spec, pd.DataFrame(rows), trajs


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--failures", type=int, default=100)
    ap.add_argument("--record-hz", type=float, default=30.0)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--command-failures", type=int, default=5, help="failures the timed command reviews (the goal's 5)")
    ap.add_argument("--browser", action="store_true", help="time the review served to headless Chromium instead")
    ap.add_argument("--browser-failures", type=int, default=20)
    ap.add_argument("--baseline-root", type=Path, help="another checkout served side by side (--browser)")
    args = ap.parse_args()
    if args.browser:
        return browser_main(args)

    t0 = time.perf_counter()
    spec, trials, trajs = simulate_failures(args.failures, args.record_hz)
    model = fit_model(trials, spec)
    ex = Explainer(model, SearchSettings(epsilon=0.8, min_support=5))
    failed = trials[~trials["onTop"]]
    names = [v.name for v in spec.model_variables]
    records = [
        explanation_record(ex, {v: r[v] for v in names}, trial_id=r["trial_id"], source="sim")
        for r in failed.to_dict("records")
    ]
    ids = select_trials(records, failures=args.failures)
    review = build_review(spec, ids, trials, trajs, records, intervals=model.intervals, cpt=outcome_cpt(model))
    poses = sum(len(t.trajectory) * len(t.trajectory.bodies) for t in review.trials if t.trajectory is not None)
    print(
        f"inputs: {len(trials)} simulated trials, {len(review.trials)} failures, {poses} poses "
        f"({args.record_hz:g} Hz), {sum(r['found'] for r in records)} with a solution; "
        f"prepared in {time.perf_counter() - t0:.1f} s"
    )

    command = time_command(spec, trials, trajs, records, model, args.command_failures, args.repeat)
    times: dict[str, list[float]] = {"send_columns": [], "per-pose log": []}
    sizes: dict[str, int] = {}
    with tempfile.TemporaryDirectory() as d:
        for _ in range(args.repeat):
            for name, per_pose in (("send_columns", False), ("per-pose log", True)):
                path = Path(d) / f"{per_pose}.rrd"
                t = time.perf_counter()
                save_review(path, review, per_pose=per_pose)
                times[name].append(time.perf_counter() - t)
                sizes[name] = path.stat().st_size
    med = {k: statistics.median(v) for k, v in times.items()}
    print(f"{'way':<14}{'median s':>10}{'poses/s':>12}{'rrd MB':>9}")
    for k in times:
        print(f"{k:<14}{med[k]:>10.3f}{poses / med[k]:>12.0f}{sizes[k] / 1e6:>9.2f}")
    ratio = med['per-pose log'] / med['send_columns']
    print(f"ratio per-pose / send_columns: {ratio:.1f}x "
          f"(medians of {args.repeat}; review of {len(review.trials)} failures)")
    print(f"whyfail review as a command ({args.command_failures} failures): median {command['wall_s']:.2f} s wall, "
          f"{command['cpu_s']:.2f} s CPU (of {args.repeat}; goal <= 1.5 s: {'met' if command['wall_s'] <= 1.5 else 'missed'})")
    for name, f in command["floors"].items():
        print(f"  floor {name}: median {f['wall_s']:.2f} s wall, {f['cpu_s']:.2f} s CPU; "
              f"command / floor CPU: {command['cpu_s'] / f['cpu_s']:.2f}x")
    print(json.dumps({
        "benchmark": "review", "failures": len(review.trials), "poses": poses, "record_hz": args.record_hz,
        "save_review_send_columns_s": round(med["send_columns"], 4), "save_review_per_pose_s": round(med["per-pose log"], 4),
        "ratio_per_pose_vs_send_columns": round(ratio, 2), "command_failures": args.command_failures, "command": command,
        "goals": {"command_wall_s": {"goal": 1.5, "value": command["wall_s"], "met": command["wall_s"] <= 1.5},
                  "command_cpu_s": {"goal": 1.5, "value": command["cpu_s"], "met": command["cpu_s"] <= 1.5}},
    }))
    return 0


CLI = [sys.executable, "-c", "import sys; from pipeline.cli import main; sys.exit(main())"]


def write_inputs(d: Path, spec, trials, trajs, records, model) -> None:
    """The review's inputs in `d` as the pipeline writes them: MCAP -> tabulate (d/data), the
    model (d/model), the explanations (d/e.parquet, d/e.jsonl)."""
    from pipeline.explain.records import write_explanations
    from pipeline.recording.writer import TrialWriter

    with open(d / "bench.mcap", "wb") as f:
        w = TrialWriter(f, spec, {"benchmark": True})
        for r in trials.to_dict("records"):
            trial = {k: v for k, v in r.items() if k != "has_trajectory"}
            w.write_trial({**trial, "task": spec.name}, trajs.get(r["trial_id"]))
        w.finish()
    subprocess.run([*CLI, "tabulate", str(d / "bench.mcap"), "--out", str(d / "data")], check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    model.save(d / "model")
    write_explanations(spec, iter(records), d / "e.parquet", d / "e.jsonl")


def time_command(spec, trials, trajs, records, model, failures: int, repeat: int) -> dict:
    """Median wall and CPU seconds of `whyfail review ... --save` over `repeat` runs, on the
    inputs written as the pipeline writes them (MCAP -> tabulate; explanations .jsonl)."""
    from pipeline import schema

    py = sys.executable
    cli = CLI
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        write_inputs(d, spec, trials, trajs, records, model)
        floors = {
            "import rerun": [py, "-c", "import rerun"],
            "imports a review needs": [py, "-c", "import rerun, rerun.blueprint, pyarrow.parquet, pydantic, pybullet"],
        }
        runs: dict[str, tuple[list[float], list[float]]] = {k: ([], []) for k in ("review", *floors)}
        for i in range(repeat):  # interleaved, so that the machine's load weighs on each alike
            out = d / f"r{i}.rrd"
            cmd = [*cli, "review", str(d / "model"), "--data", str(d / "data"), "--explanations", str(d / "e.parquet"),
                   "--failures", str(failures), "--save", str(out)]
            for name, argv in (("review", cmd), *floors.items()):
                t0 = time.perf_counter()
                p = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env={**os.environ, "RERUN_ANALYTICS": "0"})
                err = p.stderr.read()
                _, status, ru = os.wait4(p.pid, 0)
                runs[name][0].append(time.perf_counter() - t0)
                runs[name][1].append(ru.ru_utime + ru.ru_stime)
                if os.waitstatus_to_exitcode(status) != 0 or (name == "review" and not out.exists()):
                    raise SystemExit(f"{name} failed: {err.decode()[-2000:]}")
        assert (d / "data" / schema.TRIALS_FILE).exists()

    def med(name: str) -> dict:
        walls, cpus = runs[name]
        return {"wall_s": round(statistics.median(walls), 3), "cpu_s": round(statistics.median(cpus), 3)}

    return {**med("review"), "runs": repeat, "floors": {k: med(k) for k in floors}}


def pipeline_inputs(d: Path, trials: int = 300) -> None:
    """A review's inputs made as the pipeline makes them, in `d`: `whyfail simulate
    cube_stacking` (trajectories of the failures), `tabulate` (d/data), `learn` (d/model),
    `explain` with every tree kept (d/e.parquet). The trials' ids and seeds are the simulate
    stage's, so the review re-simulates each at 240 Hz, as it does the pipeline's own."""
    run = lambda *a: subprocess.run([*CLI, *a], check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # noqa: E731
    run("simulate", "cube_stacking", "--trials", str(trials), "--out", str(d / "rec"), "--workers", "1",
        "--chunk-size", "150", "--trajectories", "failures")
    run("tabulate", str(d / "rec"), "--out", str(d / "data"))
    run("learn", str(d / "data" / "trials.parquet"), "--out", str(d / "model"))
    (d / "params.yaml").write_text("explain:\n  epsilon: 0.5\n  min_support: 1\n  trees: all\n")
    run("explain", str(d / "model"), "--trials", str(d / "data" / "trials.parquet"), "--out", str(d / "e.parquet"),
        "--no-closed-loop", "--params", str(d / "params.yaml"))


def browser_ready_s(root: Path, d: Path, failures: int, timeout_s: float = 900.0) -> dict:
    """Seconds from the page's navigation to the viewer ready (`loaded_s`: the review's
    recording active, nothing loading, every trial's views there) and, for a review with the
    since_failure timeline, to the time cursor at 0 on it (`at_failure_s`, None otherwise),
    for the review served by the checkout at `root` (its `pipeline` first on the path) of the
    inputs in `d`."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "review"))
    from cdp import SOFTWARE_WEBGPU_ARGS, Browser, ViewerControl, find_chromium, one

    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        web = sock.getsockname()[1]
    env = {**os.environ, "PYTHONPATH": str(root), "RERUN_ANALYTICS": "0"}
    cmd = [*CLI, "review", str(d / "model"), "--data", str(d / "data"), "--explanations", str(d / "e.parquet"),
           "--failures", str(failures), "--serve", "--web-port", str(web)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=env, cwd=root,
                            start_new_session=True)
    try:
        line = proc.stdout.readline()
        if not line.startswith("serving"):
            raise SystemExit(f"{root}: the review did not serve: {line!r}")
        url = line.split(" at ", 1)[1].strip()
        with Browser(find_chromium(), extra_args=list(SOFTWARE_WEBGPU_ARGS)) as b:
            vc = ViewerControl(b)
            t0 = time.monotonic()
            b.call("Page.navigate", url=url)
            loaded = None
            while True:
                try:
                    if vc.ready():
                        st = vc.state()
                        series = sum(one(v, "class") == "TimeSeries" for v in st["views"])
                        rec = next((r for r in st["recordings"] if one(r, "store_id", "").startswith("Recording:")), None)
                        if loaded is None and rec is not None and not st["loading"] and series >= 2 * failures:
                            loaded = time.monotonic() - t0
                        if loaded is not None:
                            names = {one(one(t, "timeline"), "name") for t in rec["timelines"]}
                            if "since_failure" not in names:
                                return {"loaded_s": loaded, "at_failure_s": None}
                            cur = one(rec, "current_time")
                            if cur is not None and one(one(cur, "timeline", {}), "name") == "since_failure" \
                                    and one(one(cur, "time", {}) or {}, "time", 0) == 0:
                                return {"loaded_s": loaded, "at_failure_s": time.monotonic() - t0}
                except Exception:  # a busy page answers late: ask again
                    pass
                if time.monotonic() - t0 > timeout_s:
                    raise SystemExit(f"{root}: not ready within {timeout_s:g} s")
                b.pump(0.25)
    finally:
        proc.terminate()
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def browser_main(args) -> int:
    """--browser: the review served to Chromium, this checkout against --baseline-root, on
    inputs made by the pipeline's own commands (`pipeline_inputs`)."""
    here = Path(__file__).resolve().parents[1]
    roots = {"new": here, **({"old": args.baseline_root.resolve()} if args.baseline_root else {})}
    times: dict[str, list[dict]] = {k: [] for k in roots}
    loads: list[float] = []
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        pipeline_inputs(d)
        for _ in range(args.repeat):  # interleaved, so that the machine's load weighs on each alike
            for name, root in roots.items():
                loads.append(os.getloadavg()[0])
                times[name].append(browser_ready_s(root, d, args.browser_failures))
                r = times[name][-1]
                print(f"{name}: loaded in {r['loaded_s']:.1f} s"
                      + (f", cursor at the failure at {r['at_failure_s']:.1f} s" if r["at_failure_s"] is not None else "")
                      + f" (load average {loads[-1]:.1f})", flush=True)
    med = {k: statistics.median(x["loaded_s"] for x in v) for k, v in times.items()}
    at = [x["at_failure_s"] for x in times["new"] if x["at_failure_s"] is not None]
    ready = statistics.median(at) if at else med["new"]
    ratio = med["old"] / med["new"] if "old" in med else None
    load = max(loads) if loads else os.getloadavg()[0]
    print(f"review of {args.browser_failures} failures in Chromium: new loaded {med['new']:.1f} s, ready at the failure "
          f"{ready:.1f} s" + (f"; old loaded {med['old']:.1f} s, old / new {ratio:.2f}x" if ratio else "")
          + f" (medians of {args.repeat}; load average up to {load:.1f}; goal <= 20 s on an idle 2-core host)")
    print(json.dumps({
        "benchmark": "review_browser", "failures": args.browser_failures, "repeat": args.repeat,
        "runs": {k: [{kk: None if vv is None else round(vv, 2) for kk, vv in x.items()} for x in v] for k, v in times.items()},
        "median_loaded_s": {k: round(v, 2) for k, v in med.items()}, "median_ready_at_failure_s": round(ready, 2),
        "ratio_old_vs_new": None if ratio is None else round(ratio, 3),
        "load_average": {"min": round(min(loads), 2), "max": round(load, 2)} if loads else None,
        "goals": {"ready_s": {"goal": 20.0, "value": round(ready, 2), "met": ready <= 20.0}},
    }))
    return 0


if __name__ == "__main__":
    sys.exit(main())
