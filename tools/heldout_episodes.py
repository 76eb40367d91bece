"""Every episode of one left-out physics variant, for diagnosis (docs/heldout.md, "Why the
sphere and the tower fail on slippery and coarse").

The model is benchmarks/advise_heldout.py's: learned on the other variants' trials of its
cache (simulated there if missing), and the episodes are its episodes (seed 1000). Per
episode: the plan, the advice (values and cells), whether the answer was a fallback, the
promise (pooled P and its low end) and both outcomes, written to a Parquet file; a summary
line is printed.

    python tools/heldout_episodes.py sphere_dropping slippery --episodes 300 [--neighbours 0]
        [--out episodes.parquet]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))


def rounded(values: dict) -> str:
    """A plan's values as JSON, lengths rounded to the millimetre."""
    return json.dumps({k: round(v, 3) if isinstance(v, float) else v for k, v in values.items()})


def main() -> None:
    import advise_heldout as bench
    import pandas as pd

    from pipeline.causal.model import CausalModel
    from pipeline.cli.predict import Params, make_advisor
    from pipeline.heldout import Recorder, episode_promise
    from pipeline.prevent import run_episode
    from pipeline.sim import Simulator
    from pipeline.sim.physics import resolve_family
    from pipeline.sim.simulator import load_scene_module

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("task")
    ap.add_argument("variant", help="the variant left out of training and run in")
    ap.add_argument("--episodes", type=int, default=300)
    ap.add_argument("--trials", type=int, default=3000, help="training trials per variant (the cache's)")
    ap.add_argument("--episode-seed", type=int, default=1000)
    ap.add_argument("--neighbours", type=int, choices=(0, 1), default=None, help="the Advisor's (default: its own)")
    ap.add_argument("--cache", type=Path, default=ROOT / "benchmarks" / ".cache" / "heldout")
    ap.add_argument("--out", type=Path, default=None, help="Parquet file of the episodes")
    args = ap.parse_args()

    variants = bench.family_variants(args.task)
    if args.variant not in variants:
        ap.error(f"{args.variant!r} is not a variant of {args.task}; valid: {', '.join(variants)}")
    frames = []
    for i, v in enumerate(variants):
        if v != args.variant:
            f = pd.read_parquet(bench.simulate(args.task, v, args.trials, 1 + i, args.cache))
            f["physics_variant"] = v
            frames.append(f)
    folder = args.cache / "models" / f"{args.task}-n{args.trials}-s0" / f"without-{args.variant}"
    model = CausalModel.load(bench.learn(args.task, pd.concat(frames, ignore_index=True), folder))
    settings = {} if args.neighbours is None else {"neighbours": args.neighbours}
    advisor = Recorder(make_advisor(model, Params(**settings)))
    physics = resolve_family(args.variant, args.task)
    rows = []
    with Simulator(model.spec, physics.draw(args.episode_seed, 0).physics) as sim:
        scene = load_scene_module(model.spec.scene)
        for k in range(args.episodes):
            sim.set_physics(physics.draw(args.episode_seed, k).physics)
            advisor.answers = []
            e = run_episode(sim, advisor, k, args.episode_seed, scene)
            last = advisor.answers[-1]
            moved = bool(e.changed and e.realizable)
            rows.append({"k": k, "success_planned": e.success_planned, "success_advised": e.success_advised,
                         "changed": moved, "variables": ",".join(e.changed), "fallback": bool(last.fallback),
                         "promised": episode_promise(advisor.answers, moved),
                         "low": (last.promise or {}).get("low"), "support": last.support_advised,
                         "plan": rounded(last.plan), "advised": rounded(last.advised),
                         "cell": json.dumps(last.advised_intervals)})
    df = pd.DataFrame(rows)
    if args.out is not None:
        tmp = args.out.with_name(args.out.name + ".tmp")
        df.to_parquet(tmp)
        tmp.replace(args.out)
    fp, fa = int((~df.success_planned).sum()), int((~df.success_advised).sum())
    moved = df[df.changed]
    print(f"{args.task} without {args.variant}: parents {model.parents(model.outcome)}; failures {fp} -> {fa} "
          f"({1 - fa / fp:.3f}), harm {int((df.success_planned & ~df.success_advised).sum())}, changed {len(moved)} "
          f"(fallback {int(moved.fallback.sum())}), promised {moved.promised.mean():.3f}, "
          f"realized {moved.success_advised.mean():.3f}")


if __name__ == "__main__":
    main()
