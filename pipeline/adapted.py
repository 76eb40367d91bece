"""The adapted model (pipeline/adapt.py), scored only on real trials it never saw: leave one
point out, split by iteration, and the learning curve, beside the simulation model's
sim2real figures (pipeline/sim2real.py) on the same points."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
import pandas as pd

from pipeline import adapt
from pipeline.sim2real import (
    _point_interval_states, agreement, bootstrap_agreement, noise_ceiling, point_ids, point_keys, sim2real_accuracy,
    stream_rng, success_of,
)
from pipeline.sim2real_actions import ACTION
from pipeline.tasks import TaskSpec


# --- the adapted model, scored only on real trials it never saw ---------------------------------
#
# For each robot the simulation model is adapted (pipeline/adapt.py) with some of the robot's
# real trials and scored on the others, with ess and the recalibration's penalty chosen by
# cross-validation inside the adapting trials alone (nested):
# - leave one point out: for each evaluation point, adapt on every other point's trials and
#   predict the held-out point (its P_model is the adapted model's P(goal | point's states));
# - split by iteration: adapt on the first k trials of every point (by timestamp, then trial
#   id), score the rest;
# - the learning curve: adapt on m points drawn at random (seeded, several repeats), score the
#   other points, for m = 1, 2, 4, ... and all but one.


@dataclass(frozen=True)
class Fold:
    """One adapt-then-score split: which trials adapted the model, which were scored."""

    scheme: str  # "leave_one_point_out" | "split_by_iteration" | "learning_curve"
    held_out: str  # the held-out point id, or a description of the split
    # The trial ids the fitted adaptation used (read from the fit itself), and those scored.
    adapt_trial_ids: tuple[str, ...]
    scored_trial_ids: tuple[str, ...]
    ess: float | None
    l2: float | None


@dataclass
class AdaptedScores:
    """The adapted model's held-out figures of one task (per robot), folds and curve."""

    task: str
    summary: dict[str, Any]
    folds: list[Fold]
    # Per robot and held-out point of leave-one-point-out: p_adapted (the CSV's column).
    lopo: pd.DataFrame
    # One row per (robot, points adapted, repeat): held-out accuracy, adapted and sim-only.
    curve: pd.DataFrame


CURVE_COLUMNS = ["task", "robot", "points_adapted", "repeat", "held_out_points", "held_out_trials",
                 "accuracy_adapted", "accuracy_sim"]


def real_rows_with_points(trials: pd.DataFrame, spec: TaskSpec, point_vars: Sequence[str]) -> pd.DataFrame:
    """The real rows with their point id (the same ids as `evaluation_points`), in the order
    the trials were run: by timestamp, then trial id."""
    real = trials[trials["source"] == "real"].copy()
    real["robot"] = real["robot"].astype(object).where(real["robot"].notna(), "unknown").astype(str)
    keys = point_keys(real, point_vars)
    ids = point_ids(keys)
    real["point"] = [ids[k] for k in keys]
    ts = pd.to_datetime(real["timestamp"], errors="coerce", utc=True) if "timestamp" in real else None
    real["_order_t"] = ts if ts is not None else pd.NaT
    real = real.sort_values(["_order_t", "trial_id"], kind="stable", na_position="last").drop(columns="_order_t")
    return real.reset_index(drop=True)


def _fit_on(counts, prior, rows: pd.DataFrame, settings):
    """Adapt on the trials of `rows` (a subset of the rows `counts` was made from, same index)."""
    mask = np.isin(np.asarray(counts.trial_ids, dtype=object), rows["trial_id"].astype(str).to_numpy(dtype=object))
    return adapt.fit_adaptation(prior, counts.subset(mask), settings)


def _point_states(model, pts: pd.DataFrame, point_vars: Sequence[str]) -> dict[str, dict[str, str]]:
    return {r["point"]: _point_interval_states(r, point_vars) for _, r in pts.iterrows()}


def _predict(model, fit, states: dict[str, str]) -> float:
    return adapt.predict_with(model, fit, states)


def leave_one_point_out(model, rows: pd.DataFrame, pts: pd.DataFrame, point_vars, settings) -> tuple[pd.DataFrame, list[Fold]]:
    """Per point of one robot: P from a model adapted on every other point's trials."""
    prior = adapt.prior_of(model)
    counts = adapt.real_counts(model, rows)
    states = _point_states(model, pts, point_vars)
    out, folds = [], []
    for pid in pts["point"]:
        train = rows[rows["point"] != pid]
        fit = _fit_on(counts, prior, train, settings)
        scored = tuple(rows.loc[rows["point"] == pid, "trial_id"].astype(str))
        folds.append(Fold("leave_one_point_out", pid, fit.counts.trial_ids, scored, fit.choice["ess"], fit.choice["l2"]))
        out.append({"point": pid, "p_adapted": _predict(model, fit, states[pid])})
    return pd.DataFrame(out, columns=["point", "p_adapted"]), folds


def split_by_iteration(model, rows: pd.DataFrame, pts: pd.DataFrame, point_vars, settings, first: int) -> tuple[pd.DataFrame, Fold]:
    """Adapt on the first `first` trials of every point (rows in run order), score the rest:
    per point, the scored trials, successes and the adapted and simulation-only P."""
    rank = rows.groupby("point", sort=False).cumcount()
    train, test = rows[rank < first], rows[rank >= first]
    fit = _fit_on(adapt.real_counts(model, rows), adapt.prior_of(model), train, settings)
    states = _point_states(model, pts, point_vars)
    ok = success_of(test[model.outcome], model.spec)
    table = []
    for pid, g in test.groupby("point", sort=True):
        mask = (test["point"] == pid).to_numpy()
        sim_p = float(pts.loc[pts["point"] == pid, "p_model"].iloc[0])
        table.append({"point": pid, "trials": int(mask.sum()), "successes": int(ok[mask].sum()),
                      "p_adapted": _predict(model, fit, states[pid]), "p_model": sim_p})
    fold = Fold("split_by_iteration", f"first {first} trials of each point adapt", fit.counts.trial_ids,
                tuple(test["trial_id"].astype(str)), fit.choice["ess"], fit.choice["l2"])
    return pd.DataFrame(table, columns=["point", "trials", "successes", "p_adapted", "p_model"]), fold


def curve_sizes(n_points: int) -> list[int]:
    """1, 2, 4, 8, ... below n_points - 1, then n_points - 1."""
    sizes, m = [], 1
    while m < n_points - 1:
        sizes.append(m)
        m *= 2
    if n_points >= 2:
        sizes.append(n_points - 1)
    return sizes


def learning_curve(model, rows: pd.DataFrame, pts: pd.DataFrame, point_vars, settings, repeats: int, seed: int,
                   robot: str) -> tuple[pd.DataFrame, list[Fold]]:
    """Held-out accuracy of the adapted model against the number of real points adapted on."""
    prior = adapt.prior_of(model)
    counts = adapt.real_counts(model, rows)
    states = _point_states(model, pts, point_vars)
    all_points = sorted(pts["point"])
    p_sim = dict(zip(pts["point"], pts["p_model"]))
    rates = dict(zip(pts["point"], pts["p_real"]))
    task = model.spec.name
    out, folds = [], []
    for m in curve_sizes(len(all_points)):
        for r in range(repeats):
            rng = stream_rng(seed, task, robot, "curve", str(m), str(r))
            chosen = set(rng.choice(all_points, size=m, replace=False).tolist())
            held = [p for p in all_points if p not in chosen]
            fit = _fit_on(counts, prior, rows[rows["point"].isin(chosen)], settings)
            pa_ = [_predict(model, fit, states[p]) for p in held]
            real_p = [rates[p] for p in held]
            scored = rows[rows["point"].isin(held)]
            folds.append(Fold("learning_curve", f"{m} points, repeat {r}", fit.counts.trial_ids,
                              tuple(scored["trial_id"].astype(str)), fit.choice["ess"], fit.choice["l2"]))
            out.append({"task": task, "robot": robot, "points_adapted": m, "repeat": r,
                        "held_out_points": len(held), "held_out_trials": len(scored),
                        "accuracy_adapted": agreement(pa_, real_p),
                        "accuracy_sim": agreement([p_sim[p] for p in held], real_p)})
    return pd.DataFrame(out, columns=CURVE_COLUMNS), folds


def _choices(folds: Sequence[Fold]) -> dict[str, int]:
    from collections import Counter

    lab = lambda v: "off" if v is None else f"{v:g}"  # noqa: E731
    c = Counter(f"ess {lab(f.ess)}, l2 {lab(f.l2)}" for f in folds)
    return dict(sorted(c.items(), key=lambda kv: (-kv[1], kv[0])))


def evaluate_adapted(
    model,
    trials: pd.DataFrame,
    points: pd.DataFrame,
    point_vars: Sequence[str],
    settings,
    seed: int = 0,
    resamples: int = 2000,
    level: float = 0.95,
    split_trials: int = 3,
    curve_repeats: int = 10,
) -> AdaptedScores:
    """The adapted model's held-out figures per robot, next to the simulation model's
    (`points`: evaluate_task's per-point table, with p_model of the simulation model)."""
    spec = model.spec
    if ACTION in points:
        # A sequence task's points score its actions one by one; the adaptation refits the
        # task's network on whole trials and is not scored per action (docs/tower.md).
        note = "not scored: the points of a sequence task score its actions one by one"
        return AdaptedScores(spec.name, {r: {"skipped": note} for r in sorted(points["robot"].unique())}, [],
                             pd.DataFrame(columns=["task", "robot", "point", "p_adapted"]),
                             pd.DataFrame(columns=CURVE_COLUMNS))
    rows_all = real_rows_with_points(trials, spec, point_vars)
    summary: dict[str, Any] = {}
    folds: list[Fold] = []
    lopo_tables, curves = [], []
    for robot in sorted(points["robot"].unique()):
        pts = points[points["robot"] == robot].sort_values("point", ignore_index=True)
        rows = rows_all[rows_all["robot"] == robot]
        entry: dict[str, Any] = {}
        if len(pts) >= 2:
            lopo, f1 = leave_one_point_out(model, rows, pts, point_vars, settings)
            folds += f1
            merged = pts.merge(lopo, on="point")
            fig = bootstrap_agreement(stream_rng(seed, spec.name, robot, "lopo"), merged["p_adapted"].to_numpy(),
                                      (merged["successes"], merged["trials"]), resamples, level)
            e = fig.as_dict()
            e["noise_ceiling"] = round(noise_ceiling(merged["p_adapted"], merged["trials"]), 6)
            e["sim_only"] = round(sim2real_accuracy(merged["p_model"], merged["p_real"]), 6)
            e["chosen"] = _choices(f1)
            entry["leave_one_point_out"] = e
            lopo_tables.append(merged[["task", "robot", "point", "p_adapted"]])
        split, f2 = split_by_iteration(model, rows, pts, point_vars, settings, split_trials)
        folds.append(f2)
        if len(split):
            fig = bootstrap_agreement(stream_rng(seed, spec.name, robot, "split"), split["p_adapted"].to_numpy(),
                                      (split["successes"], split["trials"]), resamples, level)
            sim_fig = bootstrap_agreement(stream_rng(seed, spec.name, robot, "split", "sim"), split["p_model"].to_numpy(),
                                          (split["successes"], split["trials"]), resamples, level)
            e = fig.as_dict()
            e["noise_ceiling"] = round(noise_ceiling(split["p_adapted"], split["trials"]), 6)
            e["sim_only"] = sim_fig.as_dict()
            e["adapt_trials_per_point"] = split_trials
            e["chosen"] = _choices([f2])
            entry["split_by_iteration"] = e
        if curve_repeats and len(pts) >= 2:
            curve, f3 = learning_curve(model, rows, pts, point_vars, settings, curve_repeats, seed, robot)
            folds += f3
            curves.append(curve)
            means = curve.groupby("points_adapted")[["accuracy_adapted", "accuracy_sim"]].mean()
            entry["learning_curve"] = {str(int(m)): {"adapted": round(float(r.accuracy_adapted), 6),
                                                     "sim_only": round(float(r.accuracy_sim), 6)}
                                       for m, r in means.iterrows()}
        summary[robot] = entry
    lopo_all = pd.concat(lopo_tables, ignore_index=True) if lopo_tables else pd.DataFrame(columns=["task", "robot", "point", "p_adapted"])
    curve_all = pd.concat(curves, ignore_index=True) if curves else pd.DataFrame(columns=CURVE_COLUMNS)
    return AdaptedScores(spec.name, summary, folds, lopo_all, curve_all)
