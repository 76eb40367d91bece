"""Calibrate and measure the physics: seeded success tables and trials/s per task.

    .venv/bin/python benchmarks/calibrate.py [--task cube_stacking|sphere_dropping|all]
        [--trials 4000] [--seed 0] [--profile default] [--set field=value ...] [--probes 200]

Runs `--trials` random trials (sampled as the simulate stage samples them) in one process
without recording, then prints the success tables against the paper's figures, and
trials/s with and without trajectory recording at 30 Hz (the bare physics-with-rest-detection
loop vs the same loop recording poses: the ratio is printed). `--probes` repeats fixed
set-ups (the paper's table I points) with fresh release perturbations.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import pandas as pd
import yaml

from pipeline.sim import Simulator, resolve_profile
from pipeline.tasks import load_task, sample_values, trial_rng

# Paper intervals (cm), section V.
CUBE_OFF_EDGES = [-3, -1.8, -0.6, 0.6, 1.8, 3]
CUBE_ABS_OFF_EDGES = [0, 0.6, 1.2, 1.8, 2.4, 3.0]
CUBE_DROP_EDGES = [0.4, 1.8, 3.2, 4.5, 5.9, 7.3, 8.6, 10.0]
SPHERE_SIZE_EDGES = [0, 11.2, 14, 17, 22, 40]
SPHERE_OFF_EDGES = [0, 1.2, 3.6, 6.0, 8.5]


def run_random(
    spec, physics, n: int, seed: int, record: bool = False, early_exit: bool = True
) -> tuple[pd.DataFrame, float]:
    """n random trials of the stage's sampling; (one row a trial, trials per CPU-second).

    The rate is per second of this process's CPU time, i.e. per core, so that other load on
    a shared machine does not count against it.
    """
    sim = Simulator(spec, physics, early_exit=early_exit)
    rows = []
    t0 = time.process_time()
    for k in range(n):
        rng = trial_rng(seed, k)
        r = sim.run_trial(sample_values(spec, rng), rng, record=record)
        rows.append({**r.values, "outcome": r.outcome, "steps": r.steps, "capped": r.capped})
    rate = n / (time.process_time() - t0)
    sim.close()
    return pd.DataFrame(rows), rate


def run_points(spec, physics, points: list[dict], reps: int, seed: int) -> list[float]:
    """P(success) at fixed values, `reps` release perturbations each."""
    sim = Simulator(spec, physics)
    base = sample_values(spec, trial_rng(seed, 0))
    out = []
    for i, pt in enumerate(points):
        wins = 0
        for k in range(reps):
            rng = trial_rng(seed + 1 + i, k)
            sample_values(spec, rng)  # same rng use as a stage trial
            wins += sim.run_trial({**base, **pt}, rng, record=False).outcome
        out.append(wins / reps)
    sim.close()
    return out


def cube_tables(df: pd.DataFrame) -> None:
    cm = df[["xOff", "yOff", "dropOff"]] * 100
    ax, ay = cm.xOff.abs(), cm.yOff.abs()
    df = df.assign(
        absoff=pd.cut(np.maximum(ax, ay), CUBE_ABS_OFF_EDGES),
        drop=pd.cut(cm.dropOff, CUBE_DROP_EDGES),
        xbin=pd.cut(cm.xOff, CUBE_OFF_EDGES),
        ybin=pd.cut(cm.yOff, CUBE_OFF_EDGES),
    )
    print(f"\ncube: overall P(onTop) = {df.outcome.mean():.3f}")
    print("\nP(onTop) by max(|xOff|,|yOff|) bin (cm, rows) x dropOff bin (cm, columns):")
    print(df.pivot_table("outcome", "absoff", "drop", aggfunc="mean", observed=False).round(2).to_string())
    sel = df[df.ybin == pd.Interval(-0.6, 0.6)]
    print("\nP(onTop | y3 = yOff in (-0.6, 0.6]) by xOff interval (rows) x dropOff interval:")
    print(sel.pivot_table("outcome", "xbin", "drop", aggfunc="mean", observed=False).round(2).to_string())
    print("\nP(onTop) by colorUp / colorDown:")
    print(df.groupby("colorUp").outcome.mean().round(3).to_string())
    print(df.groupby("colorDown").outcome.mean().round(3).to_string())


def sphere_tables(df: pd.DataFrame) -> None:
    off = np.hypot(df.xOff, df.yOff) * 100
    df = df.assign(size=pd.cut(df.contSize * 100, SPHERE_SIZE_EDGES), off=pd.cut(off, SPHERE_OFF_EDGES))
    print(f"\nsphere: overall P(inCont) = {df.outcome.mean():.3f}")
    print("\nP(inCont) by contType (paper: Bowl 0.69, Plate 0.59, Glass 0.25):")
    print(df.groupby("contType").outcome.mean().round(3).to_string())
    print("\nP(inCont) by contSize bin (cm, rows) x radial offset bin (cm, columns):")
    print(df.pivot_table("outcome", "size", "off", aggfunc="mean", observed=False).round(2).to_string())
    for t in ("Glass", "Plate", "Bowl"):
        print(f"\n{t}: P(inCont) by contSize bin x radial offset bin:")
        print(df[df.contType == t].pivot_table("outcome", "size", "off", aggfunc="mean", observed=False).round(2).to_string())
    print("\ncontSize / contHeight ranges (cm) by type:")
    print((df.groupby("contType")[["contSize", "contHeight"]].agg(["min", "max"]) * 100).round(1).to_string())
    print("\nP(inCont) by contColor:")
    print(df.groupby("contColor").outcome.mean().round(3).to_string())


CUBE_PROBES = [
    ({"xOff": 0.0, "yOff": 0.0, "dropOff": 0.01}, "centre, drop 1 cm (expect ~1)"),
    ({"xOff": 0.0, "yOff": 0.0, "dropOff": 0.09}, "centre, drop 9 cm"),
    ({"xOff": 0.015, "yOff": 0.0, "dropOff": 0.05}, "paper ex.2: x 1.5, drop 5 (paper 0.58)"),
    ({"xOff": 0.015, "yOff": 0.0, "dropOff": 0.038}, "x 1.5, drop 3.8 (z3; paper 0.91)"),
    ({"xOff": 0.0, "yOff": 0.02, "dropOff": 0.08}, "paper ex.1: y 2, drop 8 (paper 0.0)"),
    ({"xOff": -0.015, "yOff": 0.015, "dropOff": 0.02}, "paper ex.3: x -1.5, y 1.5, drop 2 (paper 0.017)"),
    ({"xOff": 0.02, "yOff": 0.0, "dropOff": 0.005}, "x 2, drop 0.5"),
    ({"xOff": 0.04, "yOff": 0.0, "dropOff": 0.01}, "x 4, drop 1 (expect 0)"),
]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="all", choices=["all", "cube_stacking", "sphere_dropping"])
    ap.add_argument("--trials", type=int, default=4000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--profile", default="default")
    ap.add_argument("--set", nargs="*", default=[], metavar="FIELD=VALUE", help="override profile fields")
    ap.add_argument("--probes", type=int, default=200, help="repetitions per probe point (0: none)")
    ap.add_argument("--speed-trials", type=int, default=1000, help="trials for the recording-cost ratio")
    ap.add_argument("--check-rest", type=int, default=0, metavar="N",
                    help="compare N trials' outcomes with a run of 8 s without rest detection or early exit")
    args = ap.parse_args()
    tasks = ["cube_stacking", "sphere_dropping"] if args.task == "all" else [args.task]
    overrides = {k: yaml.safe_load(v) for k, v in (s.split("=", 1) for s in args.set)}
    for task in tasks:
        spec = load_task(task)
        base = resolve_profile(args.profile, task)
        physics = base.model_validate({**base.model_dump(), **overrides})
        print(f"\n===== {task}, profile {args.profile}, overrides {overrides or 'none'} =====")
        df, rate = run_random(spec, physics, args.trials, args.seed)
        print(f"{args.trials} trials, seed {args.seed}: {rate:.0f} trials per CPU-second (no recording), "
              f"mean steps {df.steps.mean():.0f}, capped {int(df.capped.sum())}")
        if task == "cube_stacking":
            cube_tables(df)
            if args.probes:
                print(f"\nprobes ({args.probes} release perturbations each):")
                ps = run_points(spec, physics, [p for p, _ in CUBE_PROBES], args.probes, args.seed + 100)
                for (_, label), pr in zip(CUBE_PROBES, ps):
                    print(f"  {pr:5.2f}  {label}")
        else:
            sphere_tables(df)
        if args.check_rest:
            n = args.check_rest
            quick, _ = run_random(spec, physics, n, args.seed)
            full_physics = physics.model_copy(update={"rest_checks": 10**9, "time_cap_s": 8.0})
            full, _ = run_random(spec, full_physics, n, args.seed, early_exit=False)
            agree = (quick.outcome == full.outcome).mean()
            print(f"\nrest detection + early exit vs 8 s full runs, {n} trials: outcomes agree on {agree:.3f}; "
                  f"mean steps {quick.steps.mean():.0f} vs {full.steps.mean():.0f}")
        if args.speed_trials:
            # Alternate bare and recording runs three times; medians (the host is shared).
            n, rates = args.speed_trials, {False: [], True: []}
            for _ in range(3):
                for rec in (False, True):
                    rates[rec].append(run_random(spec, physics, n, args.seed + 7, record=rec)[1])
            bare, rec = float(np.median(rates[False])), float(np.median(rates[True]))
            print(f"\nspeed, {n} trials x 3, one process, per CPU-second: no recording {bare:.0f} trials/s, "
                  f"recording 30 Hz {rec:.0f} trials/s, ratio {rec / bare:.2f}")


if __name__ == "__main__":
    main()
