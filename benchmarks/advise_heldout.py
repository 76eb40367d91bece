"""Advice on physics left out of training: leave one physics variant out (pipeline/heldout.py).

For each task and each variant v of its physics family, four advisors face the same
episodes in v (the same plans, the same random numbers, the same physics draws):
  before   the model learned on the single default profile (the paper's), rated by its
           point estimate, no fallback: the advisor as it was before the physics family;
  paper    the same model with the Advisor's defaults (rated by the lower bound of P,
           pipeline/explain/robust.py; the best rated correction when none reaches epsilon);
  family   the model learned on every other variant's trials, point estimate, fallback;
  robust   that model with the Advisor's defaults: what whyfail ships.
Every model has the same number of training trials. Also scored: the default physics, with
the model learned on the whole family.

Per variant and advisor: error reduction with its paired bootstrap interval, harm (successes
turned into failures, share of episodes), plans changed and changed without need, promised P
against realized success over the corrected plans, and the reliability table. The ratio
printed is the CPU time per episode (simulation and advice), robust over before. Ends with
one JSON line.

    python benchmarks/advise_heldout.py [--tasks cube_stacking sphere_dropping]
        [--trials 3000] [--episodes 600] [--variants grippy slippery ...] [--cache DIR]
        [--physics design.yaml]

`--physics FILE`: another design of the family, a YAML file with params.yaml's
`simulate.physics` overrides (variant -> task -> {spread: ..., or a new variant with
`extends`}, docs/physics.md); its variants are simulated and scored with it (the cache keys
carry the file's name for the variants it names). benchmarks/physics_wide.yaml is the wider
family of docs/heldout.md; benchmarks/physics_worn.yaml adds the variant `worn` alone.

Trials are simulated once per (task, variant, count, seed) into the cache folder.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# Advisor -> (model: the paper's single-profile one or the family's, its settings).
ARMS = {
    "before": ("paper", {"rating": "estimate", "fallback_gain": None}),
    "paper": ("paper", {}),
    "family": ("family", {"rating": "estimate"}),
    "robust": ("family", {}),
}


def physics_overrides(path: Path | None) -> dict | None:
    """The `simulate.physics` overrides of a design file (None without one)."""
    if path is None:
        return None
    import yaml

    raw = yaml.safe_load(Path(path).read_text()) or {}
    return (raw.get("simulate") or {}).get("physics") or {}


def family_variants(task: str, design: Path | None = None) -> list[str]:
    """The variants of the task's physics family (its folder's VARIANTS, and a design's)."""
    from pipeline.sim.physics import resolve_family

    return list(resolve_family("family", task, physics_overrides(design)).variants)


def simulate(task: str, profile: str, trials: int, seed: int, cache: Path, design: Path | None = None) -> Path:
    """trials.parquet of `trials` trials of `task` in `profile` (simulated once, cached);
    `design`: a file of physics overrides (simulate --params)."""
    # Only the variants the design names are its own; the others are the task folder's.
    tag = f"-{Path(design).stem}" if design is not None and profile in physics_overrides(design) else ""
    out = cache / f"{task}-{profile}{tag}-n{trials}-s{seed}"
    table = out / "data" / "trials.parquet"
    if table.exists():
        return table
    env = {**os.environ, "DVC_NO_ANALYTICS": "1", "RERUN_ANALYTICS": "0"}
    run = [sys.executable, "-m", "pipeline.cli"]
    extra = ["--params", str(Path(design).resolve())] if tag else []
    subprocess.run([*run, "simulate", task, "--profile", profile, "--trials", str(trials), "--seed", str(seed),
                    "--trajectories", "none", "--out", str(out / "rec"), "--overwrite", *extra],
                   check=True, env=env, cwd=ROOT)
    subprocess.run([*run, "tabulate", str(out / "rec"), "--task", task, "--out", str(out / "data")],
                   check=True, env=env, cwd=ROOT)
    return table


def learn(task: str, frame, out: Path) -> Path:
    """A model folder learned from `frame` with the params.yaml learn settings of `task`
    (variants.json written when the frame holds several physics variants)."""
    import yaml
    from pipeline.causal.model import fit_model
    from pipeline.causal.params import LearnParams
    from pipeline.explain.robust import variant_counts
    from pipeline.tasks import load_task

    spec = load_task(task)
    raw = yaml.safe_load((ROOT / "params.yaml").read_text())["learn"]["tasks"].get(task, {})
    p = LearnParams(**{**raw, "cv": {"folds": 0}})
    m = fit_model(frame, spec, p)
    m.variant_counts = variant_counts(frame, m, p)
    m.save(out)
    return out


def adapted(task: str, model_dir: Path, variant: str, args, out: Path) -> Path:
    """`model_dir` adapted (pipeline/adapt.py, default settings) on lab trials run in
    `variant`: `--lab-points` plans, `--lab-iterations` trials each (a seed of their own)."""
    from pipeline.adapt import AdaptSettings, adapt
    from pipeline.causal.model import CausalModel
    from pipeline.heldout import lab_trials
    from pipeline.sim.physics import resolve_family

    model = CausalModel.load(model_dir)
    physics = resolve_family(variant, task, physics_overrides(args.physics))
    lab = lab_trials(model.spec, physics, args.lab_points, args.lab_iterations, 5000, variant)
    res = adapt(model, lab, variant, AdaptSettings(), f"lab trials in {variant}", source=str(model_dir))
    res.model.save(out)  # with the simulation's variants.json (a field of the model)
    return out


def score(job: tuple) -> dict:
    """One advisor's episodes in one physics: prevent's and the held-out figures."""
    task, arm, model_dir, physics_name, episodes, seed, epsilon, design = job
    from pipeline.cli.predict import Params, make_advisor
    from pipeline.causal.model import CausalModel
    from pipeline.heldout import heldout_metrics, run_scored
    from pipeline.prevent import prevention_metrics
    from pipeline.sim.physics import resolve_family

    model = CausalModel.load(model_dir)
    settings = dict(ARMS.get(arm, ("", {}))[1])
    if epsilon is not None:
        settings["epsilon"] = epsilon
    advisor = make_advisor(model, Params(**settings))
    t0 = time.process_time()
    eps, scored = run_scored(model.spec, advisor, resolve_family(physics_name, task, physics_overrides(design)),
                             list(range(episodes)), seed)
    cpu = time.process_time() - t0
    out = prevention_metrics(eps, thin_support=100, resamples=2000, seed=0)
    out.update(heldout_metrics(scored))
    out.update(task=task, arm=arm, physics=physics_name, cpu_s=cpu, epsilon=advisor.epsilon)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", nargs="+", default=["cube_stacking", "sphere_dropping"])
    ap.add_argument("--trials", type=int, default=3000, help="training trials per variant")
    ap.add_argument("--episodes", type=int, default=600, help="episodes per variant and advisor")
    ap.add_argument("--variants", nargs="*", help="variants left out (default: all of the family)")
    ap.add_argument("--new", nargs="*", default=[],
                    help="variants (of --physics) never trained on: scored once with the model of the whole family, "
                         "like the default physics (an untuned check of a design)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--episode-seed", type=int, default=1000)
    ap.add_argument("--adapted", action="store_true",
                    help="also adapt each left-out model on lab trials of the variant and compare its advice")
    ap.add_argument("--adapted-only", action="store_true",
                    help="with --adapted: only the adapted comparison (not the four advisors)")
    ap.add_argument("--lab-points", type=int, default=36, help="points of the lab's adaptation trials")
    ap.add_argument("--lab-iterations", type=int, default=2, help="trials per point adapted on")
    ap.add_argument("--epsilons", type=float, nargs="+", default=[0.8, 0.9, 0.95])
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--physics", type=Path, default=None,
                    help="a design of the family: YAML with simulate.physics overrides (module docstring)")
    ap.add_argument("--cache", type=Path, default=ROOT / "benchmarks" / ".cache" / "heldout")
    args = ap.parse_args()
    import pandas as pd

    t_start = time.perf_counter()
    jobs = []
    accuracy = []
    adapted_jobs = []
    for task in args.tasks:
        variants = [v for v in args.variants or family_variants(task, args.physics) if v not in args.new]
        frames = {}
        for i, v in enumerate(variants):
            f = pd.read_parquet(simulate(task, v, args.trials, args.seed + 1 + i, args.cache, args.physics))
            f["physics_variant"] = v
            frames[v] = f
        k = len(variants) - 1
        paper = pd.read_parquet(simulate(task, "default", args.trials * k, args.seed, args.cache))
        tag = f"-{args.physics.stem}" if args.physics is not None else ""
        mdir = args.cache / "models" / f"{task}{tag}-n{args.trials}-s{args.seed}"
        paper_dir = learn(task, paper, mdir / "paper")
        whole = pd.concat(list(frames.values()), ignore_index=True)
        # The whole family with k variants' worth of trials (the same count as every other model).
        whole_dir = learn(task, whole.sample(n=args.trials * k, random_state=0).sort_index(), mdir / "family")
        from pipeline.causal.model import CausalModel
        from pipeline.heldout import cell_accuracy

        paper_model = CausalModel.load(paper_dir)
        for v in variants:
            rest = pd.concat([frames[w] for w in variants if w != v], ignore_index=True)
            d = learn(task, rest, mdir / f"without-{v}")
            held = frames[v][frames[v]["source"] == "sim"]
            accuracy.append({"task": task, "physics": v, "paper": cell_accuracy(paper_model, held),
                             "family": cell_accuracy(CausalModel.load(d), held)})
            for arm, (which, _) in ARMS.items():
                jobs.append((task, arm, paper_dir if which == "paper" else d, v, args.episodes, args.episode_seed, None,
                             args.physics))
            if args.adapted:
                a = adapted(task, d, v, args, mdir / f"without-{v}@{v}")
                for eps in args.epsilons:
                    for arm, where in (("robust", d), ("adapted", a)):
                        adapted_jobs.append((task, arm, where, v, args.episodes, args.episode_seed, eps, args.physics))
        for physics in ["default", *args.new]:
            for arm, (which, _) in ARMS.items():
                jobs.append((task, arm, paper_dir if which == "paper" else whole_dir, physics, args.episodes,
                             args.episode_seed, None, None if physics == "default" else args.physics))
    if args.adapted and args.adapted_only:
        jobs = []
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        results = list(pool.map(score, jobs))
        adapted_results = list(pool.map(score, adapted_jobs))
    wall = time.perf_counter() - t_start

    print(f"{'task':16} {'physics':10} {'advisor':7} {'F_p':>4} {'F_a':>4} {'reduction [95 %]':>20} "
          f"{'harm':>6} {'changed':>7} {'needless':>8} {'promised':>8} {'realized':>8}")
    for r in results:
        lo, hi = r["error_reduction_interval"]
        red = r["error_reduction"]
        iv = f"{red:.3f} [{lo:.2f}, {hi:.2f}]" if red is not None and lo is not None else "-"
        pr, re_ = r["corrected_promised"], r["corrected_realized"]
        print(f"{r['task']:16} {r['physics']:10} {r['arm']:7} {r['failures_planned']:4d} {r['failures_advised']:4d} "
              f"{iv:>20} {r['harm_share']:6.3f} {r['changed']:7d} {r['changed_needless']:8d} "
              f"{pr if pr is None else round(pr, 3)!s:>8} {re_ if re_ is None else round(re_, 3)!s:>8}")
    print("\nsim2real accuracy over the model's cells on the left-out variant's trials (Brier score):")
    for a in accuracy:
        print(f"  {a['task']:16} {a['physics']:10} paper {a['paper']['accuracy']:.3f} ({a['paper']['brier']:.3f})"
              f"  family {a['family']['accuracy']:.3f} ({a['family']['brier']:.3f})")
    if adapted_results:
        print("\nadapted on lab trials of the left-out variant, against simulation only (robust both):")
        for r in adapted_results:
            lo, hi = r["error_reduction_interval"]
            print(f"  {r['task']:16} {r['physics']:10} eps {r['epsilon']:.2f} {r['arm']:8} "
                  f"{r['failures_planned']:4d} -> {r['failures_advised']:4d}  "
                  f"{r['error_reduction'] if r['error_reduction'] is None else round(r['error_reduction'], 3)} "
                  f"[{lo}, {hi}] harm {r['harm_share']:.3f}")
    cpu = {arm: sum(r["cpu_s"] for r in results if r["arm"] == arm) for arm in ARMS}
    ratio = cpu["robust"] / cpu["before"] if cpu["before"] else None
    print(f"episode CPU (simulation and advice), robust / before: {ratio if ratio is None else round(ratio, 2)}; "
          f"wall {wall:.0f} s")
    print(json.dumps({"bench": "advise_heldout", "trials_per_variant": args.trials, "episodes": args.episodes,
                      "wall_s": round(wall, 1), "cpu_ratio_robust_before": ratio, "accuracy": accuracy,
                      "results": [{k: r[k] for k in ("task", "physics", "arm", "failures_planned", "failures_advised",
                                                     "error_reduction", "error_reduction_interval", "harm_share",
                                                     "changed", "changed_needless", "corrected_promised",
                                                     "corrected_realized", "calibration_gap", "reliability",
                                                     "remaining_failures")}
                                  for r in results],
                      "adapted": [{k: r[k] for k in ("task", "physics", "arm", "epsilon", "failures_planned",
                                                     "failures_advised", "error_reduction", "error_reduction_interval",
                                                     "harm_share")} for r in adapted_results]}))


if __name__ == "__main__":
    main()
