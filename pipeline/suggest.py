"""The next real trials worth running: evaluation points whose trials are expected to improve
the robot's adapted model most.

Candidates lie on a grid a robot can reproduce: for each parent of the outcome, a continuous
variable takes the multiples of its step (i * step, in metres) inside its range (the task's sampling range; for a
measured variable, the model's trained range), a categorical one its
categories. Each interval of the model is represented by the grid value nearest its
midpoint, so a candidate is one parent configuration c of the outcome, at that grid point.

Score of c (the expected reduction of the posterior variance of P_real(c), weighted by how
often plans land there):

    score(c) = w(c) * P(c)(1 - P(c)) * (1 / (a_c + 1) - 1 / (a_c + m + 1))

with P(c) the adapted model's P(goal | c), a_c = ess + n_c the Beta posterior's strength
(ess the adaptation's prior strength, n_c the real trials already at c), m the trials that
will be run there, and w(c) = P(parents = c) under the model's joint distribution (the
simulation's distribution of plans). The N highest-scoring configurations are suggested
(ties: configuration order).

Pure logic: a model in, a DataFrame of points and an operator sheet's rows out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np
import pandas as pd

from pipeline.errors import ParamsError

# Columns of the pre-filled sheet besides the point's variables and the outcome.
SHEET_HEAD = ["trial_id", "task", "robot", "operator", "timestamp"]
SHEET_TAIL = ["recording", "notes"]


@dataclass(frozen=True)
class Candidate:
    config: int
    states: dict[str, str]
    values: dict[str, Any]


def grid_values(model, var: str, step: float | None) -> list[Any]:
    """The grid of one parent variable (see the module docstring)."""
    v = model.spec.variable(var)
    if var not in model.intervals:
        return list(model.states(var))
    if step is None or not step > 0:
        raise ParamsError(f"suggest grid: step of {var} must be a positive number, got {step!r}")
    rng = v.sample_range
    iv = model.intervals[var]
    lo, hi = rng if rng is not None else (iv.edges[0], iv.edges[-1])
    first, last = int(math.ceil(lo / step - 1e-9)), int(math.floor(hi / step + 1e-9))
    return [round(i * step, 9) for i in range(first, last + 1)]


def candidates(model, steps: Mapping[str, float]) -> list[Candidate]:
    """One candidate per outcome-parent configuration that has a grid value in each interval."""
    parents, p_goal = model.outcome_cpt()
    shape = p_goal.shape
    per_var: list[dict[int, Any]] = []
    for p in parents:
        vals = grid_values(model, p, steps.get(p))
        if p not in model.intervals:
            per_var.append({i: s for i, s in enumerate(model.states(p))})
            continue
        iv = model.intervals[p]
        best: dict[int, tuple[float, float]] = {}
        for x in vals:
            i, off = iv.index(x)
            if off:
                continue
            d = abs(x - iv.midpoint(i))
            if i not in best or d < best[i][0] - 1e-12:
                best[i] = (d, x)
        per_var.append({i: x for i, (_, x) in best.items()})
    out = []
    for idx in np.ndindex(*shape):
        if any(i not in per_var[j] for j, i in enumerate(idx)):
            continue
        states = {p: model.states(p)[i] for p, i in zip(parents, idx)}
        values = {p: per_var[j][i] for j, (p, i) in enumerate(zip(parents, idx))}
        out.append(Candidate(int(np.ravel_multi_index(idx, shape)) if shape else 0, states, values))
    return out


def plan_weights(model) -> np.ndarray:
    """P(outcome's parents = c) under the model's joint (flat, C order over the parents)."""
    parents, p_goal = model.outcome_cpt()
    joint = model.joint()
    axes = [model.nodes.index(p) for p in parents]
    rest = tuple(i for i in range(joint.ndim) if i not in axes)
    marg = joint.sum(axis=rest)
    # sum keeps the remaining axes in node order; put them in the parents' order
    order = np.argsort(axes)
    inv = np.argsort(order)
    marg = np.transpose(marg, inv) if marg.ndim > 1 else marg
    return np.asarray(marg, np.float64).reshape(-1)


def real_trials_per_config(model) -> np.ndarray:
    """Real trials per configuration already in an adapted model (zeros for a sim model)."""
    parents, p_goal = model.outcome_cpt()
    n = np.zeros(p_goal.size)
    for row in (model.adaptation.get("adaptation") or {}).get("configurations", []):
        idx = tuple(model.states(p).index(row["config"][p]) for p in parents)
        n[np.ravel_multi_index(idx, p_goal.shape)] = row["trials"]
    return n


def prior_strength(model, default_ess: float, ess_grid) -> float:
    """The adaptation's chosen ess; for a simulation model `default_ess`; "off" (infinite)
    counts as the largest finite value of the grid."""
    ad = (model.adaptation or {}).get("adaptation")
    if not ad:
        return float(default_ess)
    if ad.get("ess") is None:
        finite = [float(v) for v in ess_grid if v is not None]
        return max(finite) if finite else float(default_ess)
    return float(ad["ess"])


def suggest_points(model, budget: int, steps: Mapping[str, float], trials_per_point: int, ess: float) -> pd.DataFrame:
    """The `budget` best points: one row each with the config's states, grid values, P,
    the posterior strength, plan weight and score, best first."""
    if budget < 1:
        raise ParamsError(f"suggest: budget must be at least 1, got {budget}")
    parents, p_goal = model.outcome_cpt()
    p = np.asarray(p_goal, np.float64).reshape(-1)
    w = plan_weights(model)
    n = real_trials_per_config(model)
    rows = []
    for c in candidates(model, steps):
        a = ess + n[c.config]
        gain = p[c.config] * (1 - p[c.config]) * (1.0 / (a + 1.0) - 1.0 / (a + trials_per_point + 1.0))
        rows.append({"config": c.config, **{f"{k}_interval": s for k, s in c.states.items()}, **c.values,
                     "p": p[c.config], "real_trials": int(n[c.config]), "posterior_strength": a,
                     "plan_weight": w[c.config], "score": w[c.config] * gain})
    if not rows:
        raise ParamsError("suggest: no grid point falls inside the model's intervals; use a finer --grid")
    table = pd.DataFrame(rows).sort_values(["score", "config"], ascending=[False, True], kind="stable")
    return table.head(budget).reset_index(drop=True)


def sheet_rows(model, points: pd.DataFrame, robot: str, trials_per_point: int, operator: str,
               start, spacing_s: float, id_prefix: str) -> pd.DataFrame:
    """The pre-filled operator sheet: one row per planned trial, outcome empty."""
    from datetime import timedelta

    parents = model.parents(model.outcome)
    rows = []
    k = 0
    for i, pt in points.iterrows():
        for j in range(trials_per_point):
            row = {"trial_id": f"{id_prefix}-{k:03d}", "task": model.spec.name, "robot": robot, "operator": operator,
                   "timestamp": (start + timedelta(seconds=spacing_s * k)).strftime("%Y-%m-%dT%H:%M:%SZ")}
            for p in parents:
                x = pt[p]
                row[p] = f"{x:.4f}" if isinstance(x, float) else str(x)
            row[model.outcome] = ""
            row["recording"] = ""
            measured = [p for p in parents if model.spec.variable(p).is_measured]
            note = f"suggested point {i + 1} of {len(points)}, trial {j + 1} of {trials_per_point}: fill in {model.outcome}"
            if measured:
                note += f"; {', '.join(measured)}: write the value measured on the setup used"
            row["notes"] = note
            rows.append(row)
            k += 1
    return pd.DataFrame(rows, columns=[*SHEET_HEAD, *parents, model.outcome, *SHEET_TAIL])
