"""The paper run, timed: 20,000 cubes and 800,000 spheres through every stage, as documented.

    .venv/bin/python benchmarks/paper_run.py                 # the full run (20+ min on 2 cores)
    .venv/bin/python benchmarks/paper_run.py --scale 0.005   # 100 cubes, 4,000 spheres: a check

In a temporary copy of the repository (the files git tracks, a fresh git repository, no DVC
cache) it runs the README's command,

    dvc exp run -S simulate.trials.cube_stacking=20000 -S simulate.trials.sphere_dropping=800000 \
        -S simulate.chunk_size.sphere_dropping=10000

with the counts multiplied by --scale, and times each stage from DVC's "Running stage" lines
(wall time from one stage's start to the next's; the last stage ends when the command
exits), the whole command (wall, and the CPU time of all its child processes), and reports
the simulate rates (trials per second of wall time) and the disk size of the recordings and
tables. Every other parameter is params.yaml's. Ends with one JSON line of the figures and
the goals (20,000 cubes simulated in < 1 min, 800,000 spheres in < 45 min; judged only at
--scale 1).

    .venv/bin/python benchmarks/paper_run.py --phases 3000   # where a sphere trial's steps go

`--phases N` does not run the pipeline: it simulates N sphere trials (params.yaml's defaults,
one process) three times, side by side: the stage's simulator as it runs in the stage, the
same simulator with every check also asking the scene's final outcome (to find when each
trial's outcome stopped changing), and the bare loop (reset + the same steps). It prints the
steps per trial by phase (free fall before the first rest check, until the outcome last
changed, from then to rest), the CPU per trial of the stage and of the bare loop, and the
paper run's sphere time extrapolated from them: 800,000 x stage CPU per trial / 2 cores
(the pool's scaling on 2 cores was measured at 1.8-2x: this is the optimistic end). Ends
with one JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PAPER = {"cube_stacking": 20_000, "sphere_dropping": 800_000}
# The paper run's chunks (README): a worker builds each sphere container body once per chunk
# (~0.3 ms a body), so 1000-trial chunks build one for 60 % of the trials, 10,000-trial ones
# for 9 %.
PAPER_CHUNKS = {"sphere_dropping": 10_000}
STAGE = re.compile(r"Running stage '([^']+)'")


def copy_repo(dest: Path) -> None:
    """The files git tracks, into a fresh git repository at `dest` (one commit)."""
    files = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout
    for rel in filter(None, files.decode().split("\0")):
        src = ROOT / rel
        if src.is_file():
            (dest / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / rel)
    env = git_env()
    for cmd in (["git", "init", "-q"], ["git", "add", "-A"], ["git", "commit", "-qm", "paper run"]):
        subprocess.run(cmd, cwd=dest, check=True, env=env, capture_output=True)


def git_env() -> dict[str, str]:
    env = dict(os.environ)
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    env.update(DVC_NO_ANALYTICS="1", RERUN_ANALYTICS="0", MPLBACKEND="Agg", CI="true",
               GIT_AUTHOR_NAME="whyfail", GIT_AUTHOR_EMAIL="bench@whyfail.invalid",
               GIT_COMMITTER_NAME="whyfail", GIT_COMMITTER_EMAIL="bench@whyfail.invalid")
    return env


def size_mb(path: Path) -> float:
    return round(sum(f.stat().st_size for f in path.rglob("*") if f.is_file()) / 1e6, 2) if path.exists() else 0.0


def phases(n: int) -> int:
    """Steps of n sphere trials by phase, the stage's and the bare loop's CPU per trial, and the
    paper run's sphere time extrapolated from them (see the module docstring)."""
    import math

    import numpy as np

    sys.path.insert(0, str(ROOT))
    from benchmarks.simulate import plan_for  # the params defaults, as the stage uses them
    from pipeline.sim import Simulator
    from pipeline.simulate import _records
    from pipeline.tasks import sample_values, trial_rng

    plan = plan_for("sphere_dropping", n, chunk_size=n)
    sim = Simulator(plan.spec, plan.physics, record_hz=plan.record_hz)
    scene, dt = sim.scene, plan.physics.time_step
    draws = []
    for k in range(n):
        rng = trial_rng(plan.seed, k)
        draws.append((k, sample_values(plan.spec, rng)))
    draws.sort(key=lambda d: sim.order_key(d[1]))  # the stage's order (by container mesh)

    def stage() -> tuple[float, list]:
        # as the stage's chunk does: the scene prepares the whole batch (the free fall), then
        # each trial runs
        t0 = time.process_time()
        batch = [(k, v, trial_rng(plan.seed, k), _records(plan, k)) for k, v in draws]
        sim.prepare([(v, rng, rec) for _, v, rng, rec in batch])
        out = [sim.run_trial(v, rng, record=rec) for _, v, rng, rec in batch]
        return time.process_time() - t0, out

    def bare(steps: list[int]) -> float:
        step = sim.world.step_function()
        t0 = time.process_time()
        for (k, v), s in zip(draws, steps):
            scene.reset(v, trial_rng(plan.seed, k))
            for _ in range(s):
                step()
        return time.process_time() - t0

    stage_s, results = stage()
    bare_s = bare([r.steps for r in results])
    stage_s2, _ = stage()
    bare_s2 = bare([r.steps for r in results])
    stage_s, bare_s = min(stage_s, stage_s2), min(bare_s, bare_s2)

    # The instrumented run: at every check, also the outcome the scene would measure now.
    early, final, reset = scene.early_outcome, scene.final_outcome, scene.reset
    seen: list = []
    settle: list = []
    hit = [False]  # the trial ended by the scene's early decision

    def reset_spy(values, rng):
        setup = reset(values, rng)
        settle.append(math.ceil(setup.settle_after_s / dt))
        seen.clear()
        hit[-1] = False
        return setup

    def early_spy():
        e = early()
        seen.append(e if e is not None else final())
        hit[-1] = e is not None
        return e

    scene.reset, scene.early_outcome = reset_spy, early_spy
    check_every = sim._check_every
    fall, decided, rest, ended_early = [], [], [], 0
    for (k, v), r0 in zip(draws, results):
        r = sim.run_trial(v, trial_rng(plan.seed, k), record=False)
        assert (r.steps, r.outcome) == (r0.steps, r0.outcome)  # the spies change nothing
        last = next((i for i in range(len(seen) - 1, 0, -1) if seen[i - 1] != seen[-1]), 0)
        at = (last + 1) * check_every  # the step of the check from which the outcome held
        fall.append(min(settle[-1], r.steps))
        decided.append(max(0, min(at, r.steps) - fall[-1]))
        rest.append(r.steps - fall[-1] - decided[-1])
        ended_early += int(hit[-1])
    scene.reset, scene.early_outcome = reset, early
    steps = np.array([r.steps for r in results])
    per_trial_cpu, bare_cpu = stage_s / n, bare_s / n
    paper_min = 800_000 * per_trial_cpu / 2 / 60
    paper_bare_min = 800_000 * bare_cpu / 2 / 60
    rest_share = float(np.sum(rest) / steps.sum())
    figures = {
        "trials": n, "steps_per_trial": round(float(steps.mean()), 1),
        "steps_fall": round(float(np.mean(fall)), 1), "steps_until_outcome_held": round(float(np.mean(decided)), 1),
        "steps_outcome_held_to_rest": round(float(np.mean(rest)), 1), "share_after_outcome_held": round(rest_share, 3),
        "share_ended_by_early_decision": round(ended_early / n, 3),
        "stage_cpu_ms_per_trial": round(per_trial_cpu * 1e3, 3), "bare_cpu_ms_per_trial": round(bare_cpu * 1e3, 3),
        "stage_over_bare": round(bare_s / stage_s, 3),
        "paper_spheres_min_2_cores": round(paper_min, 1), "paper_spheres_bare_min_2_cores": round(paper_bare_min, 1),
        "paper_spheres_if_stopped_when_held_min": round(paper_min * (1 - rest_share), 1),
    }
    print(f"{n} sphere trials, {figures['steps_per_trial']} steps a trial: free fall {figures['steps_fall']}, "
          f"until the outcome held {figures['steps_until_outcome_held']}, then to rest "
          f"{figures['steps_outcome_held_to_rest']} ({rest_share:.1%} of all steps)")
    print(f"CPU per trial: stage {per_trial_cpu * 1e3:.3f} ms, bare loop {bare_cpu * 1e3:.3f} ms "
          f"(ratio {bare_s / stage_s:.2f}); 800,000 spheres on 2 cores: {paper_min:.1f} min "
          f"(bare loop {paper_bare_min:.1f} min; stopped once the outcome held, an oracle: "
          f"{figures['paper_spheres_if_stopped_when_held_min']} min)")
    print(json.dumps({"benchmark": "paper_run_phases", "figures": figures,
                      "method": "800000 x best-of-2 stage CPU per trial / 2 cores",
                      "goal": {"paper_run_min": 15.0}}))
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scale", type=float, default=1.0, help="fraction of the paper's trial counts (1 = the paper run)")
    ap.add_argument("--keep", metavar="DIR", help="run in DIR (kept) instead of a temporary folder")
    ap.add_argument("--phases", type=int, metavar="N", help="only the sphere step analysis on N trials (no pipeline run)")
    args = ap.parse_args()
    if args.phases:
        return phases(args.phases)
    trials = {t: max(1, int(round(n * args.scale))) for t, n in PAPER.items()}
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="whyfail-paper-run-"))
    work.mkdir(parents=True, exist_ok=True)
    copy_repo(work)
    cmd = ["dvc", "exp", "run", *[x for t, n in trials.items() for x in ("-S", f"simulate.trials.{t}={n}")],
           *[x for t, n in PAPER_CHUNKS.items() for x in ("-S", f"simulate.chunk_size.{t}={n}")]]
    print(f"{' '.join(cmd)}   (in {work})", flush=True)
    marks: list[tuple[str, float]] = []
    t0 = time.perf_counter()
    # The copy's own code, whatever whyfail the environment has installed (an editable install
    # of another checkout would otherwise be what is timed).
    env = git_env()
    env["PYTHONPATH"] = os.pathsep.join(filter(None, (str(work), env.get("PYTHONPATH", ""))))
    p = subprocess.Popen(cmd, cwd=work, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    tail: list[str] = []
    for line in p.stdout:
        tail = (tail + [line])[-40:]
        m = STAGE.search(line)
        if m:
            marks.append((m.group(1), time.perf_counter() - t0))
            print(f"{marks[-1][1]:8.1f} s  {m.group(1)}", flush=True)
    _, status, ru = os.wait4(p.pid, 0)
    total = time.perf_counter() - t0
    if os.waitstatus_to_exitcode(status) != 0:
        print("".join(tail), file=sys.stderr)
        raise SystemExit(f"dvc exp run failed (exit {os.waitstatus_to_exitcode(status)})")
    ends = [t for _, t in marks[1:]] + [total]
    stages = {name: round(end - start, 2) for (name, start), end in zip(marks, ends)}
    sim = {t: stages.get(f"simulate@{t}") for t in trials}
    rates = {t: round(trials[t] / s, 1) if s else None for t, s in sim.items()}
    for name, s in stages.items():
        print(f"{name:<28} {s:9.1f} s")
    print(f"total {total:.1f} s wall ({total / 60:.1f} min), {ru.ru_utime + ru.ru_stime:.1f} s CPU of its processes; "
          f"simulate rates {rates} trials/s")
    full = args.scale == 1.0
    goals = {
        "cube_20000_simulate_s": {"goal": 60.0, "value": sim["cube_stacking"] if full else None,
                                  "met": bool(full and sim["cube_stacking"] and sim["cube_stacking"] < 60.0)},
        "sphere_800000_simulate_s": {"goal": 2700.0, "value": sim["sphere_dropping"] if full else None,
                                     "met": bool(full and sim["sphere_dropping"] and sim["sphere_dropping"] < 2700.0)},
        "paper_run_total_min": {"goal": 15.0, "value": round(total / 60, 2) if full else None,
                                "met": bool(full and total / 60 <= 15.0)},
    }
    print(json.dumps({
        "benchmark": "paper_run", "scale": args.scale, "trials": trials, "command": " ".join(cmd),
        "stages_s": stages, "total_wall_s": round(total, 1), "total_cpu_s": round(ru.ru_utime + ru.ru_stime, 1),
        "simulate_trials_per_s": rates,
        "disk_mb": {"recordings_sim": size_mb(work / "recordings" / "sim"), "data": size_mb(work / "data")},
        "goals": goals,
    }))
    if not args.keep:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
