"""The prevention experiment (Diehl & Ramirez-Amaro, RAS 2023): how many failures does
consulting the Advisor before acting prevent?

Episode k of a run seeded `seed` draws its plan from the task's sampling ranges and its
release perturbation from `trial_rng(seed, k)`, exactly as the simulate stage draws trial k.
It is executed twice with the same random numbers (common random numbers): as planned, and
as advised (the Advisor consulted with the plan's values, the measured ones read from the
planned episode's setup). An unchanged plan is not simulated a second time: with the same
values and the same stream the physics reproduces the planned outcome bit for bit
(tests/test_prevent.py checks that replay). Changed values reach the scene through
`closed_loop.realize(..., "nearest")`, which also turns measured targets (a container's
measured size) into the knob the scene samples (its scale, and its type if no knob value of
the planned type fits).

Figures per task and physics profile (`prevention_metrics`):
  failures_planned F_p, failures_advised F_a, error_reduction 1 - F_a / F_p with a paired
  bootstrap percentile interval (episodes resampled), changed_share (episodes whose plan
  was changed), success_rate_left_alone (episodes left as planned), mean_change (mean
  |advised - planned| per variable over the episodes that changed it, SI units), and why
  failures remain: rated above epsilon (left alone), no correction found, not realizable in
  the scene, corrected but failed (and how many of those landed in a cell with fewer than
  `thin_support` training rows).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Iterable, Sequence

import numpy as np

from pipeline.tasks import TaskSpec, sample_values, trial_rng


@dataclass(frozen=True)
class Episode:
    """One episode, as planned and as advised."""

    k: int
    success_planned: bool
    success_advised: bool
    p_planned: float
    # Whether the Advisor asked for a correction (P not above epsilon), found one, and the
    # scene could realize it; the variables it changed.
    correct: bool
    found: bool
    realizable: bool
    changed: tuple[str, ...]
    p_advised: float
    support_advised: int | None
    # |advised - planned| per changed continuous variable (SI units).
    change: dict[str, float] = field(default_factory=dict)
    # The changed continuous variables' values in the advised run (measured ones as the
    # scene measured them), SI units.
    realized: dict[str, float] = field(default_factory=dict)


def plan_of(spec: TaskSpec, seed: int, k: int) -> tuple[dict[str, Any], np.random.Generator]:
    """Episode k's planned (sampled) values and its stream, positioned at the perturbation."""
    rng = trial_rng(seed, k)
    return sample_values(spec, rng), rng


def episode_physics(sim, family, k: int, seed: int) -> None:
    """Put `sim` in episode k's physics: `family.draw(seed, k).physics` (a physics family,
    pipeline.sim.Family); nothing for None (the simulator's own profile) or a plain family
    (its one profile, set once)."""
    if family is None:
        return
    sim.set_physics(family.draw(seed, k).physics)


def as_family(physics, task: str):
    """`physics` (a PhysicsProfile, a pipeline.sim.Family or a profile name) as a Family."""
    from pipeline.sim import Family, PhysicsProfile, Variant, resolve_family

    if isinstance(physics, Family):
        return physics
    if isinstance(physics, PhysicsProfile):
        return Family("profile", {"profile": Variant(physics)})
    if isinstance(physics, str):
        return resolve_family(physics, task)
    raise TypeError(f"physics must be a PhysicsProfile, a Family or a profile name, got {physics!r}")


def run_planned(sim, k: int, seed: int, family=None):
    """Episode k executed as planned: (TrialResult, success); with a physics `family`, in
    its draw for episode k (`episode_physics`)."""
    episode_physics(sim, family, k, seed)
    plan, rng = plan_of(sim.spec, seed, k)
    res = sim.run_trial(plan, rng, record=False)
    return res, bool(res.outcome) in set(sim.spec.outcome.goal)


def run_advised(sim, advisor, k: int, seed: int, planned, ok_plan: bool, scene_module: Any, family=None) -> Episode:
    """Episode k with the advisor consulted before each action, in action order.

    Before action a the history is the values of the earlier actions' variables and the plan
    the values of action a's, both read from the latest run of the episode (measured ones
    included); a change is realized in the scene and the episode re-run with its own stream,
    so what precedes action a is the same in every run (time orders the causes). A
    single-action task is consulted once. Episode fields: P and decision of the first
    action, the variables changed over all actions, P and support of the last change.
    With a physics `family`, every run of the episode is in its draw for episode k (the
    same physics as planned: common random numbers)."""
    from pipeline.advise import change_size
    from pipeline.explain.closed_loop import realize

    spec = sim.spec
    goal = set(spec.outcome.goal)
    names = [v.name for v in spec.model_variables]
    res, ok = planned, ok_plan
    first = None
    changed: list[str] = []
    change: dict[str, float] = {}
    realized: dict[str, float] = {}
    realizable = True
    last = None
    for action in sorted(set(advisor.actions_.values())):
        hist = {v: res.values[v] for v in names if advisor.actions_[v] < action and v in res.values}
        # What action `action` produces (the tower state measured after it) is not known yet.
        plan = {v: res.values[v] for v in names
                if advisor.actions_[v] == action and res.values.get(v) is not None and v not in advisor.results_}
        if not plan:
            continue
        a = advisor.advise(plan, hist)
        first = first or a
        if not a.changed:
            continue
        changed += [v for v in a.changed if v not in changed]
        last = a
        # The sampled values of the actions the latest run did not attempt (null there) are
        # the episode's own draws: a changed earlier action may let them happen now.
        drawn, _ = plan_of(spec, seed, k)
        base = {**drawn, **{v: x for v, x in res.values.items() if x is not None}}
        # A lab's object (an inventory's container) is realized at its own size, not the cell's.
        # (realize reads the measured continuous ones)
        exact = {v: a.advised[v] for v in a.changed} if a.lab_object is not None else None
        new = realize(spec, advisor.model_.intervals, base, a.advised_intervals, a.changed, "nearest", None,
                      scene_module, margin=advisor.margin, exact=exact)
        if new is None:  # the action is executed as planned
            realizable = False
            continue
        _, rng = plan_of(spec, seed, k)
        episode_physics(sim, family, k, seed)
        res = sim.run_trial(new, rng, record=False)
        ok = bool(res.outcome) in goal
        change.update(change_size(a))
        realized.update({v: res.values[v] for v in a.changed if isinstance(res.values.get(v), float)})
    return Episode(
        k=k, success_planned=ok_plan, success_advised=ok, p_planned=first.p_success, correct=first.correct,
        found=first.found, realizable=realizable, changed=tuple(changed), p_advised=(last or first).p_advised,
        support_advised=(last or first).support_advised, change=change, realized=realized,
    )


def run_episode(sim, advisor, k: int, seed: int, scene_module: Any, family=None) -> Episode:
    """Episode k: simulate the plan, consult the advisor, simulate the advice if it changed
    (with a physics `family`, both in its draw for episode k)."""
    res, ok = run_planned(sim, k, seed, family)
    return run_advised(sim, advisor, k, seed, res, ok, scene_module, family)


def run_episodes(spec: TaskSpec, advisor, physics, episodes: Iterable[int], seed: int, progress=None) -> list[Episode]:
    """The episodes `episodes` (indices) of a run seeded `seed`, in one pybullet process;
    `progress(1)` is called as each one is done. `physics`: a PhysicsProfile, a physics
    family (pipeline.sim.Family) or a profile name (`resolve_family`: "default", "suction",
    "family", "family-without-suction"); episode k runs in `Family.draw(seed, k).physics`,
    as planned and as advised."""
    from pipeline.sim import Simulator
    from pipeline.sim.simulator import load_scene_module

    family = as_family(physics, spec.name)
    scene_module = load_scene_module(spec.scene)
    out = []
    per_episode = None if family.plain else family
    with Simulator(spec, family.base) as sim:
        for k in episodes:
            out.append(run_episode(sim, advisor, k, seed, scene_module, per_episode))
            if progress:
                progress(1)
    return out


def bootstrap_reduction(fail_planned: np.ndarray, fail_advised: np.ndarray, resamples: int, seed: int,
                        level: float) -> tuple[float | None, float | None]:
    """Percentile interval of 1 - F_a / F_p over episodes resampled with replacement (paired);
    resamples with no planned failure are dropped."""
    n = len(fail_planned)
    if n == 0 or resamples <= 0:
        return None, None
    rng = np.random.default_rng(seed)
    fp = np.empty(resamples)
    fa = np.empty(resamples)
    step = max(1, 2_000_000 // n)
    for s in range(0, resamples, step):
        idx = rng.integers(0, n, size=(min(step, resamples - s), n))
        fp[s : s + len(idx)] = fail_planned[idx].sum(axis=1)
        fa[s : s + len(idx)] = fail_advised[idx].sum(axis=1)
    keep = fp > 0
    if not keep.any():
        return None, None
    red = 1.0 - fa[keep] / fp[keep]
    alpha = (1.0 - level) / 2.0
    lo, hi = np.quantile(red, [alpha, 1.0 - alpha])
    return float(lo), float(hi)


def prevention_metrics(episodes: Sequence[Episode], thin_support: int, resamples: int, seed: int,
                       level: float = 0.95) -> dict[str, Any]:
    """The figures of one task and physics profile (module docstring)."""
    n = len(episodes)
    fp = np.array([not e.success_planned for e in episodes], dtype=bool)
    fa = np.array([not e.success_advised for e in episodes], dtype=bool)
    Fp, Fa = int(fp.sum()), int(fa.sum())
    changed = [e for e in episodes if e.changed and e.realizable]
    alone = [e for e in episodes if not (e.changed and e.realizable)]
    lo, hi = bootstrap_reduction(fp, fa, resamples, seed, level)
    sums: dict[str, list[float]] = {}
    for e in changed:
        for v, d in e.change.items():
            sums.setdefault(v, []).append(d)
    failed = [e for e in episodes if not e.success_advised]
    corrected_failed = [e for e in failed if e.changed and e.realizable]
    return {
        "episodes": n,
        "failures_planned": Fp,
        "failures_advised": Fa,
        "failure_rate_planned": Fp / n if n else None,
        "failure_rate_advised": Fa / n if n else None,
        "error_reduction": (1.0 - Fa / Fp) if Fp else None,
        "error_reduction_interval": [lo, hi],
        "prevented": int(np.sum(fp & ~fa)),
        "caused": int(np.sum(~fp & fa)),
        "changed_share": len(changed) / n if n else None,
        "success_rate_left_alone": (sum(e.success_advised for e in alone) / len(alone)) if alone else None,
        "mean_change": {v: float(np.mean(d)) for v, d in sorted(sums.items())},
        "mean_variables_changed": float(np.mean([len(e.changed) for e in changed])) if changed else 0.0,
        "remaining_failures": {
            "rated_above_epsilon": sum(not e.correct for e in failed),
            "no_correction_found": sum(e.correct and not e.found for e in failed),
            "not_realizable": sum(bool(e.changed) and not e.realizable for e in failed),
            "corrected_still_failed": len(corrected_failed),
            "corrected_still_failed_thin_support": sum(
                e.support_advised is not None and e.support_advised < thin_support for e in corrected_failed
            ),
        },
        # Calibration of the corrections: the model's mean P there, and how often they succeeded.
        "mean_p_advised_of_changed": float(np.mean([e.p_advised for e in changed])) if changed else None,
        "success_rate_changed": (sum(e.success_advised for e in changed) / len(changed)) if changed else None,
    }
