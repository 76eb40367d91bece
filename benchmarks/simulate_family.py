"""Speed of a physics-family run against the default profile's, per trial.

Side by side in one run, on one core (in this process, `run_simulation(..., workers=1)`):
  default: `whyfail simulate TASK --profile default`, every trial in one physics;
  family:  `whyfail simulate TASK --profile family`, each trial's physics drawn from its own
           stream (`Family.draw`) and set in the simulator before it runs (`set_physics`).
The same trial count and seed (so the same plans), rounds alternating default and family so
both see the same load on a shared machine; CPU seconds of this process (the host's other
load does not count); the best round of each is compared. Prints the ratio
family / default of trials per CPU-second, and of physics steps per CPU-second (the family's
`coarse` variant takes half the steps per simulated second), then one JSON line.

    .venv/bin/python benchmarks/simulate_family.py [--task cube_stacking] [--trials 2000] [--rounds 3]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time

from pipeline.cli.simulate import provenance
from pipeline.simulate import close_simulator, make_plan, run_simulation


def one_round(task: str, profile: str, trials: int, seed: int) -> tuple[float, int, int]:
    """(CPU seconds, trials, physics steps) of one in-process run of `profile`."""
    plan = make_plan(task, trials, seed=seed, profile=profile, chunk_size=1000)
    with tempfile.TemporaryDirectory() as d:
        t0 = time.process_time()
        summary = run_simulation(plan, d, provenance(), workers=1)
        cpu = time.process_time() - t0
    close_simulator()
    return cpu, summary.simulated, summary.steps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="cube_stacking")
    ap.add_argument("--trials", type=int, default=2000)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    best: dict[str, tuple[float, int, int]] = {}
    for r in range(args.rounds):
        for profile in ("default", "family"):
            cpu, n, steps = one_round(args.task, profile, args.trials, args.seed)
            print(f"round {r + 1} {profile:8s}: {n} trials in {cpu:.2f} CPU-s = {n / cpu:.0f} trials/s, "
                  f"{steps / n:.0f} steps a trial")
            if profile not in best or cpu < best[profile][0]:
                best[profile] = (cpu, n, steps)
    rate = {p: best[p][1] / best[p][0] for p in best}
    step_rate = {p: best[p][2] / best[p][0] for p in best}
    ratio = rate["family"] / rate["default"]
    step_ratio = step_rate["family"] / step_rate["default"]
    print(f"family / default: {ratio:.2f} of the trials per CPU-second, {step_ratio:.2f} of the steps per CPU-second")
    print(json.dumps({
        "task": args.task, "trials": args.trials, "rounds": args.rounds,
        "default_trials_per_cpu_s": round(rate["default"], 1), "family_trials_per_cpu_s": round(rate["family"], 1),
        "ratio_trials": round(ratio, 3), "ratio_steps": round(step_ratio, 3),
        "default_steps_per_trial": round(best["default"][2] / best["default"][1], 1),
        "family_steps_per_trial": round(best["family"][2] / best["family"][1], 1),
    }))


if __name__ == "__main__":
    main()
