"""Advice measured on physics the model never saw: leave one physics variant out.

A physics family (pipeline/sim/physics.py) is a mixture of named variants. For each variant
v, a model is learned on the family's trials of every other variant, and the prevention
experiment (pipeline/prevent.py: each episode as planned and as advised, the same random
numbers) runs in v. So each figure below is of physics left out of training: the stand-in
for a lab's own robot.

Figures per variant (`heldout_metrics`), beside prevent's own:
  harm_share        successes as planned that failed as advised, over all episodes;
  changed_needless  plans changed that would have succeeded as planned;
  promised / realized over the corrected plans: the mean promised P (the Advisor's promise,
                    `Advice.promise["p"]` when the model gives one, else its P) against the
                    share of them that succeeded; `calibration_gap` = |promised - realized|;
  reliability       promised P in bins (`RELIABILITY_BINS`) against the share that succeeded,
                    over every executed plan (left alone: the plan's P; changed: the promise).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

# Upper edges of the promised-P bins of the reliability table (the last bin holds P = 1).
RELIABILITY_BINS = (0.5, 0.8, 0.9, 0.95, 0.99, 1.0)


@dataclass(frozen=True)
class Scored:
    """One episode's planned and advised outcomes with the promise of what was executed."""

    success_planned: bool
    success_advised: bool
    # Whether the executed plan differs from the planned one.
    changed: bool
    # P promised for the executed plan (None: no estimate, e.g. no support).
    promised: float | None


def bin_of(p: float, edges: Sequence[float] = RELIABILITY_BINS) -> int:
    """Index of the reliability bin of promised P `p`: the first edge it lies below, the last
    bin for P = 1 (bins are [0, e0), [e0, e1), ..., [e_{k-2}, 1])."""
    for i, e in enumerate(edges[:-1]):
        if p < e:
            return i
    return len(edges) - 1


def reliability(scored: Sequence[Scored], edges: Sequence[float] = RELIABILITY_BINS) -> list[dict[str, Any]]:
    """Per bin of promised P: its range, the plans in it, their mean promise and the share that
    succeeded (as executed); plans without a promise are left out."""
    rows = []
    lo = 0.0
    groups: list[list[Scored]] = [[] for _ in edges]
    for s in scored:
        if s.promised is not None:
            groups[bin_of(s.promised, edges)].append(s)
    for e, g in zip(edges, groups):
        rows.append({
            "low": lo, "high": e, "plans": len(g),
            "mean_promised": float(np.mean([s.promised for s in g])) if g else None,
            "realized": (sum(s.success_advised for s in g) / len(g)) if g else None,
        })
        lo = e
    return rows


def heldout_metrics(scored: Sequence[Scored]) -> dict[str, Any]:
    """Harm, needless changes and the calibration of the corrected plans (module docstring)."""
    n = len(scored)
    changed = [s for s in scored if s.changed]
    promised = [s for s in changed if s.promised is not None]
    mean_promised = float(np.mean([s.promised for s in promised])) if promised else None
    realized = (sum(s.success_advised for s in promised) / len(promised)) if promised else None
    harm = sum(s.success_planned and not s.success_advised for s in scored)
    return {
        "episodes": n,
        "harm": harm,
        "harm_share": harm / n if n else None,
        "changed": len(changed),
        "changed_needless": sum(s.success_planned for s in changed),
        "corrected_promised": mean_promised,
        "corrected_realized": realized,
        "calibration_gap": abs(mean_promised - realized) if promised else None,
        "reliability": reliability(scored),
    }


class Recorder:
    """An Advisor that remembers its answers: prevent's episode loop sees the Advisor, and the
    answers give each episode's promise."""

    def __init__(self, advisor):
        self._advisor = advisor
        self.answers: list = []

    def __getattr__(self, name):
        return getattr(self._advisor, name)

    def advise(self, plan, history=None):
        a = self._advisor.advise(plan, history)
        self.answers.append(a)
        return a


def promise_of(advice) -> float | None:
    """The P an answer promises for the plan it says to execute: its `promise` (a robust
    model's interval) when it has one, else P of the advised plan."""
    pr = getattr(advice, "promise", None)
    if isinstance(pr, dict) and pr.get("p") is not None:
        return float(pr["p"])
    return float(advice.p_advised)


def plan_promise_of(advice) -> float | None:
    """The P an answer gives the plan as it is: its `plan_promise` when it has one, else its P
    (None without support)."""
    pr = getattr(advice, "plan_promise", None)
    if isinstance(pr, dict) and pr.get("p") is not None:
        return float(pr["p"])
    return None if advice.p_success is None else float(advice.p_success)


def episode_promise(answers: Sequence, changed: bool) -> float | None:
    """The promise of an episode's executed plan: of its last answer that changed the plan
    when the episode ran changed, else what its first answer gave the plan."""
    if not answers:
        return None
    moved = [a for a in answers if a.changed]
    if changed and moved:
        return promise_of(moved[-1])
    return plan_promise_of(answers[0])


def run_scored(spec, advisor, physics, episodes: Sequence[int], seed: int, progress=None) -> tuple[list, list[Scored]]:
    """prevent's episodes `episodes` run in `physics` (a PhysicsProfile, or a family that
    `pipeline.prevent.episode_physics` draws each episode's physics from), each with its
    promise: (Episode list, Scored list)."""
    from pipeline.prevent import run_episode
    from pipeline.sim import Simulator
    from pipeline.sim.simulator import load_scene_module

    scene_module = load_scene_module(spec.scene)
    rec = Recorder(advisor)
    eps, scored = [], []
    draw = getattr(physics, "draw", None)
    first = draw(seed, episodes[0]).physics if draw and len(episodes) else physics
    with Simulator(spec, first) as sim:
        for k in episodes:
            if draw:
                sim.set_physics(draw(seed, k).physics)
            rec.answers = []
            e = run_episode(sim, rec, k, seed, scene_module)
            eps.append(e)
            moved = bool(e.changed and e.realizable)
            scored.append(Scored(e.success_planned, e.success_advised, moved, episode_promise(rec.answers, moved)))
            if progress:
                progress(1)
    return eps, scored


def cell_accuracy(model, trials, min_trials: int = 5) -> dict[str, Any]:
    """sim2real accuracy of `model` on trials of physics it did not learn from, with the
    model's outcome-parent cells as the evaluation points: 1 - mean over cells holding at
    least `min_trials` trials of |P_model(cell) - share of those trials that succeeded|
    (pipeline/sim2real.py's figure, the points being cells because every planned trial is
    its own point), and the Brier score over every trial."""
    from pipeline.sim2real import sim2real_accuracy, success_of

    parents, table = model.outcome_cpt()
    idx = []
    for p in parents:
        col = model.column_states(p, trials[p].tolist())
        names = model.states(p)
        idx.append([names.index(c[0]) if c is not None else -1 for c in col])
    codes = np.array(idx, dtype=np.int64).T if parents else np.zeros((len(trials), 0), dtype=np.int64)
    ok = (codes >= 0).all(axis=1)
    y = success_of(trials[model.spec.outcome.name], model.spec).astype(np.float64)
    p = np.array([table[tuple(c)] for c in codes[ok]]) if parents else np.full(int(ok.sum()), float(table))
    y = y[ok]
    cells: dict[tuple, list[int]] = {}
    for i, c in enumerate(map(tuple, codes[ok])):
        cells.setdefault(c, []).append(i)
    big = [v for v in cells.values() if len(v) >= min_trials]
    acc = sim2real_accuracy([p[v[0]] for v in big], [float(y[v].mean()) for v in big]) if big else None
    return {"trials": int(ok.sum()), "cells": len(big), "accuracy": acc,
            "brier": float(np.mean((p - y) ** 2)) if len(y) else None}


def lab_trials(spec, physics, points: int, iterations: int, seed: int, robot: str):
    """Trials a lab would run before asking for advice, in `physics` (a stand-in robot):
    `points` plans drawn from the task's ranges (point k: `prevent.plan_of(spec, seed, k)`),
    each executed `iterations` times, trial (k, i) with its own release stream and physics
    draw, index k * iterations + i of seed + 1. A frame in the form of ingested real trials
    (source "real", robot `robot`), in trial order, for `pipeline.adapt.adapt`."""
    import pandas as pd

    from pipeline.prevent import plan_of
    from pipeline.seeding import trial_rng
    from pipeline.sim import Simulator

    draw = getattr(physics, "draw", None)
    rows = []
    first = draw(seed + 1, 0).physics if draw else physics
    with Simulator(spec, first) as sim:
        for k in range(points):
            plan, _ = plan_of(spec, seed, k)
            for i in range(iterations):
                e = k * iterations + i
                if draw:
                    sim.set_physics(draw(seed + 1, e).physics)
                res = sim.run_trial(plan, trial_rng(seed + 1, e), record=False)
                rows.append({"trial_id": f"{robot}-{k:04d}-{i}", "task": spec.name, "source": "real", "robot": robot,
                             "point": k, "iteration": i, **res.values, spec.outcome.name: bool(res.outcome)})
    return pd.DataFrame(rows)


def leave_one_out(trials, spec, learn_params, advise_params, episodes: int, seed: int, resamples: int = 2000,
                  bootstrap_seed: int = 0, level: float = 0.95, variants: Sequence[str] | None = None,
                  progress=None) -> dict[str, Any]:
    """Leave one physics variant out of a family run's trials table (`trials`, with its
    `physics_variant` column): per variant v, the model learned without v's trials is scored
    in v: the prevention figures of `episodes` episodes (seed `seed`; each episode's physics
    drawn from v alone) with harm, needless changes, promises and reliability
    (`heldout_metrics`), and the sim2real accuracy over the model's cells on v's own trials
    (`cell_accuracy`). TableError when the table holds fewer than two variants."""
    from pipeline.advise import Advisor
    from pipeline.causal.model import fit_model
    from pipeline.errors import TableError
    from pipeline.explain.robust import VARIANT_COLUMN, variant_counts
    from pipeline.prevent import prevention_metrics
    from pipeline.sim.physics import resolve_family

    if VARIANT_COLUMN not in trials.columns:
        raise TableError(f"trials of {spec.name}: no {VARIANT_COLUMN!r} column: not a physics family run "
                         f"(simulate with --profile family)")
    sim = trials[trials["source"] == "sim"] if "source" in trials.columns else trials
    names = sorted(str(v) for v in sim[VARIANT_COLUMN].dropna().unique())
    if len(names) < 2:
        raise TableError(f"trials of {spec.name}: {len(names)} physics variant(s) ({', '.join(names)}); leaving "
                         f"one out needs at least two")
    if variants:
        unknown = [v for v in variants if v not in names]
        if unknown:
            raise TableError(f"trials of {spec.name}: no trials of variant(s) {', '.join(unknown)}; "
                             f"the table holds {', '.join(names)}")
        names = list(variants)
    out: dict[str, Any] = {}
    for v in names:
        rest = sim[sim[VARIANT_COLUMN].astype(str) != v]
        held = sim[sim[VARIANT_COLUMN].astype(str) == v]
        model = fit_model(rest, spec, learn_params)
        model.variant_counts = variant_counts(rest, model, learn_params)
        advisor = Advisor(model, advise_params)
        eps, scored = run_scored(spec, advisor, resolve_family(v, spec.name), list(range(episodes)), seed, progress)
        fig = prevention_metrics(eps, 100, resamples, bootstrap_seed, level)
        fig.update(heldout_metrics(scored))
        fig["trained_on"] = {"trials": len(rest), "variants": sorted(set(names) - {v}) if not variants
                             else sorted(str(x) for x in rest[VARIANT_COLUMN].unique())}
        fig["sim2real"] = cell_accuracy(model, held)
        out[v] = fig
    return out
