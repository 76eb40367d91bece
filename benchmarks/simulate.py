"""Speed of the simulate stage against the physics-only limit.

Side by side in one run, per task, on one core:
  stage: `run_simulation(..., workers=1)`: sampling, rest detection, early exit, outcome,
         trajectories (the params.yaml default: failures; a share of them for spheres),
         MCAP encoding, atomic chunk files, the folder check;
  bare:  the same scenes (same trials, same reset) stepped the same number of steps per
         trial as the stage took, with nothing else (no rest checks, no recording, no files).
Rounds alternate stage and bare so both see the same load on a shared machine; the best
round of each is compared. Then the stage on every core (trials/s, the paper profile's
time estimate: 20,000 cubes, 800,000 spheres) and peak RSS at growing trial counts.

    .venv/bin/python benchmarks/simulate.py --executor ray [...]   (Ray against the pool:
        benchmarks/simulate_ray.py)
    .venv/bin/python benchmarks/simulate.py [--cube 2000] [--sphere 1000] [--rounds 3]
        [--trajectories all|failures|fraction|none]
        [--parallel-cube 8000] [--parallel-sphere 4000] [--rss 10000,100000] [--tower 300]

The tower (`--tower`, a multi-action task) has its own bare loop: the same trials, each
stepped as many steps as the stage took, split evenly over the actions the stage attempted,
with the scene's own next_action releasing the next cube between them.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from pipeline import schema
from pipeline.cli.simulate import Params, provenance
from pipeline.recording.reader import read_recording
from pipeline.sim import Simulator
from pipeline.simulate import default_workers, make_plan, run_simulation
from pipeline.tasks import sample_values, trial_rng

PAPER = {"cube_stacking": 20_000, "sphere_dropping": 800_000}


def plan_for(task: str, trials: int, chunk_size: int = 1000, trajectories: str | None = None):
    """The plan the params defaults give this task (optionally another trajectory mode)."""
    p = Params()
    fraction = p.trajectory_fraction
    if isinstance(fraction, dict):
        fraction = fraction.get(task, 1.0)
    return make_plan(
        task, trials, seed=p.seed, profile=p.profile, chunk_size=chunk_size, record_hz=p.record_hz,
        trajectories=trajectories or p.trajectories, trajectory_fraction=fraction,
    )


def stage_round(plan, prov, workers: int = 1) -> tuple[float, list[int]]:
    """Seconds the stage takes for `plan`, and the steps of each trial."""
    with tempfile.TemporaryDirectory(prefix="whyfail-bench-") as d:
        t0 = time.process_time()
        run_simulation(plan, d, prov, workers=workers)
        seconds = time.process_time() - t0
        steps: dict[str, int] = {}
        for path in sorted(Path(d).glob(schema.CHUNK_GLOB)):
            for t in read_recording(path, trajectories=False).trials:
                steps[t["trial_id"]] = t["steps"]
    return seconds, [steps[plan.trial_id(k)] for k in range(plan.trials)]


def bare_round(plan, steps: list[int], blocked: bool = False) -> float:
    """Seconds to reset each trial's scene and step it steps[k] times, nothing else: one
    stepSimulation call a step (the bare pybullet loop), or (`blocked`) as many steps a call
    as the stage's simulator takes (World.use_block: the same physics, fewer calls)."""
    sim = Simulator(plan.spec, plan.physics, record_hz=plan.record_hz)
    block = sim._block if blocked else 1
    try:
        scene, world = sim.scene, sim.world
        t0 = time.process_time()
        # the same per-chunk order as the stage (by container mesh for spheres): the limit
        # gets the same body reuse
        for ks in (plan.chunk_trials(i) for i in range(plan.n_chunks)):
            draws = {}
            for k in ks:
                rng = trial_rng(plan.seed, k)
                draws[k] = (rng, sample_values(plan.spec, rng))
            order = list(ks)
            if sim.order_key(draws[ks.start][1]) is not None:
                order.sort(key=lambda k: sim.order_key(draws[k][1]))
            for k in order:
                rng, values = draws[k]
                scene.reset(values, rng)
                step = world.step_function(block)
                for _ in range(steps[k] // block):
                    step()
                step = world.step_function(1)
                for _ in range(steps[k] % block):
                    step()
        return time.process_time() - t0
    finally:
        sim.close()


def per_core(task: str, trials: int, rounds: int, prov, trajectories: str | None = None) -> dict:
    plan = plan_for(task, trials, trajectories=trajectories)
    stage_s, bare_s, blocked_s = [], [], []
    steps: list[int] = []
    for _ in range(rounds):
        s, steps = stage_round(plan, prov)
        stage_s.append(s)
        bare_s.append(bare_round(plan, steps))
        blocked_s.append(bare_round(plan, steps, blocked=True))
    stage, bare, blocked = trials / min(stage_s), trials / min(bare_s), trials / min(blocked_s)
    # Each round's stage and bare loop run back to back (the same load): their ratio, and the
    # median over rounds, is steadier on a shared host than the best of each side.
    paired = sorted(b / s for s, b in zip(stage_s, bare_s))
    return {
        "task": task,
        "trials": trials,
        "mean_steps": sum(steps) / len(steps),
        "stage_per_s": stage,
        "bare_per_s": bare,
        "ratio": stage / bare,
        "paired_ratios": [round(x, 3) for x in paired],
        "median_paired_ratio": paired[len(paired) // 2] if len(paired) % 2 else (paired[len(paired) // 2 - 1] + paired[len(paired) // 2]) / 2,
        "stage_rounds_s": [round(x, 3) for x in stage_s],
        "bare_rounds_s": [round(x, 3) for x in bare_s],
        # the same physics stepped as the stage steps it (several steps a call): the limit
        # of the stage's own stepping, for the share of its overhead above physics
        "bare_blocked_per_s": blocked,
        "ratio_to_blocked": stage / blocked,
        "median_paired_ratio_to_blocked": float(np.median([b / s for s, b in zip(stage_s, blocked_s)])),
    }


_RSS_CODE = """
import json, resource, sys, tempfile
from pipeline.cli.simulate import provenance
from pipeline.simulate import run_simulation
sys.path.insert(0, sys.argv[3])
from simulate import plan_for
with tempfile.TemporaryDirectory(prefix="whyfail-bench-") as d:
    s = run_simulation(plan_for(sys.argv[1], int(sys.argv[2])), d, provenance(), workers=0)
me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
print(json.dumps({
    "trials_per_s": s.trials_per_second,
    "cpu_s": me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime,
    # VmHWM: this process's own peak (ru_maxrss would carry the launching process's peak
    # across fork and exec). Workers: the largest ru_maxrss among them (at least this
    # driver's size when it spawned them).
    "driver_mb": int(next(l for l in open("/proc/self/status") if l.startswith("VmHWM")).split()[1]) / 1024,
    "worker_mb": kids.ru_maxrss / 1024,
}))
"""


def all_cores(task: str, trials: int) -> dict:
    """The stage on every core, in a fresh process: trials/s and peak RSS (MB)."""
    out = subprocess.run(
        [sys.executable, "-c", _RSS_CODE, task, str(trials), str(Path(__file__).resolve().parent)],
        capture_output=True, text=True, check=True,
    )
    return {"task": task, "trials": trials, **json.loads(out.stdout.strip().splitlines()[-1])}


TOWER = "cube_tower"


def tower_bare_round(plan, steps: list[int], actions: list[int]) -> float:
    """Seconds to reset each tower trial and step it steps[k] times in all, releasing the next
    cube (the scene's next_action) after each of actions[k] equal shares of the steps."""
    sim = Simulator(plan.spec, plan.physics, record_hz=plan.record_hz)
    try:
        scene, step = sim.scene, sim.world.step_function()
        t0 = time.process_time()
        for k in range(plan.trials):
            rng = trial_rng(plan.seed, k)
            scene.reset(sample_values(plan.spec, rng), rng)
            share = max(1, steps[k] // actions[k])
            for n in range(1, steps[k] + 1):
                step()
                if n % share == 0 and n < steps[k]:
                    scene.next_action(None)
        return time.process_time() - t0
    finally:
        sim.close()


def tower_per_core(trials: int, rounds: int, prov) -> dict:
    """The stage and the tower's bare loop on one core, best of `rounds` alternating rounds."""
    plan = plan_for(TOWER, trials)
    stage_s, bare_s = [], []
    for _ in range(rounds):
        with tempfile.TemporaryDirectory(prefix="whyfail-bench-") as d:
            t0 = time.process_time()
            run_simulation(plan, d, prov, workers=1)
            stage_s.append(time.process_time() - t0)
            rows = {t["trial_id"]: t for path in sorted(Path(d).glob(schema.CHUNK_GLOB))
                    for t in read_recording(path, trajectories=False).trials}
        ts = [rows[plan.trial_id(k)] for k in range(trials)]
        steps = [t["steps"] for t in ts]
        actions = [sum(t[f"onTop_{i}"] != "not_attempted" for i in (1, 2, 3)) for t in ts]
        bare_s.append(tower_bare_round(plan, steps, actions))
    stage, bare = trials / min(stage_s), trials / min(bare_s)
    return {"task": TOWER, "trials": trials, "mean_steps": sum(steps) / trials, "stage_per_s": stage,
            "bare_per_s": bare, "ratio": stage / bare, "stage_rounds_s": [round(x, 3) for x in stage_s],
            "bare_rounds_s": [round(x, 3) for x in bare_s]}


def main() -> None:
    if "--executor" in sys.argv[1:]:  # Ray against the pool, whole commands (benchmarks/simulate_ray.py)
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        from simulate_ray import main as executors

        sys.exit(executors(sys.argv[1:]))
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cube", type=int, default=2000, help="cube trials per round (one core)")
    ap.add_argument("--sphere", type=int, default=1000, help="sphere trials per round (one core)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--trajectories", choices=["all", "failures", "fraction", "none"],
                    help="trajectory mode of the one-core rounds (default: the params default)")
    ap.add_argument("--parallel-cube", type=int, default=8000, help="cube trials on all cores (0: skip)")
    ap.add_argument("--parallel-sphere", type=int, default=4000, help="sphere trials on all cores (0: skip)")
    ap.add_argument("--rss", default="10000,100000", help="cube trial counts for peak RSS ('' to skip)")
    ap.add_argument("--tower", type=int, default=300, help="tower trials per round (one core; 0: skip)")
    args = ap.parse_args()
    prov = provenance()
    cores = default_workers()

    print(f"load average {os.getloadavg()[0]:.1f} on {cores} cores; rates below use CPU time")
    print(f"one core, best of {args.rounds} alternating rounds, trajectories: {args.trajectories or 'params default'}")
    print(f"{'task':16} {'trials':>7} {'steps':>6} {'stage/s':>8} {'bare/s':>8} {'ratio':>6}")
    figures: dict = {"load_average": round(os.getloadavg()[0], 2)}
    for task, n in (("cube_stacking", args.cube), ("sphere_dropping", args.sphere)):
        if n <= 0:
            continue
        r = per_core(task, n, args.rounds, prov, args.trajectories)
        figures[task] = r
        print(f"{task:16} {n:7d} {r['mean_steps']:6.0f} {r['stage_per_s']:8.0f} {r['bare_per_s']:8.0f} "
              f"{r['ratio']:6.2f}   rounds stage {r['stage_rounds_s']} s, bare {r['bare_rounds_s']} s; "
              f"per-round ratios {r['paired_ratios']}, median {r['median_paired_ratio']:.2f}")
        print(f"{'':16} bare loop in the stage's blocks of steps: {r['bare_blocked_per_s']:.0f}/s, "
              f"stage/that {r['ratio_to_blocked']:.2f} (median of rounds {r['median_paired_ratio_to_blocked']:.2f})")

    if args.tower > 0:
        r = tower_per_core(args.tower, args.rounds, prov)
        print(f"{TOWER:16} {args.tower:7d} {r['mean_steps']:6.0f} {r['stage_per_s']:8.0f} {r['bare_per_s']:8.0f} "
              f"{r['ratio']:6.2f}   rounds stage {r['stage_rounds_s']} s, bare {r['bare_rounds_s']} s")
        figures[TOWER] = r

    print(f"\nall {cores} cores (fresh process, pool of {cores})")
    for task, n in (("cube_stacking", args.parallel_cube), ("sphere_dropping", args.parallel_sphere)):
        if n <= 0:
            continue
        r = all_cores(task, n)
        figures[f"{task}_all_cores"] = r
        est = PAPER[task] / r["trials_per_s"]
        # CPU time of the driver and every worker: what the run costs whatever else loads the host.
        cpu_rate = n / r["cpu_s"]
        print(f"{task:16} {n:7d} trials: {r['trials_per_s']:6.0f} trials/s wall -> paper's {PAPER[task]} "
              f"in {est / 60:.1f} min; {cpu_rate:.0f} trials per CPU-second -> {PAPER[task] / (cores * cpu_rate) / 60:.1f} "
              f"min on {cores} idle cores; peak RSS driver {r['driver_mb']:.0f} MB, worker {r['worker_mb']:.0f} MB")

    counts = [int(x) for x in args.rss.split(",") if x.strip()]
    if counts:
        print("\npeak RSS against trial count (cube_stacking, all cores)")
    for n in counts:
        r = all_cores("cube_stacking", n)
        figures.setdefault("rss", []).append(r)
        print(f"{n:7d} trials: {r['trials_per_s']:6.0f} trials/s wall, {n / r['cpu_s']:.0f} per CPU-second, peak RSS driver {r['driver_mb']:.0f} MB, "
              f"worker {r['worker_mb']:.0f} MB")
    print(json.dumps({"benchmark": "simulate", "figures": figures,
                      "goal": {"cube_stage_over_bare_loop_per_core": 0.85, "sphere_stage_over_bare_loop_per_core": 0.85}}))


if __name__ == "__main__":
    main()
