"""The next real trials worth running: evaluation points whose trials are expected to improve
the robot's adapted model most.

Candidates lie on a grid a robot can reproduce: for each parent of the outcome, a continuous
variable takes the multiples of its step (i * step, in metres) inside its range (the task's sampling range; for a
measured variable, the model's trained range), a categorical one its
categories. Each interval of the model is represented by the grid value nearest its
midpoint, so a candidate is one parent configuration c of the outcome, at that grid point.

Score: the expected reduction, from m more trials, of the posterior variance of P_real
weighted by how often plans land on each configuration (w(c) = P(parents = c) under the
model's joint distribution, the simulation's distribution of plans). Two parts:

- where the trials are run (the Dirichlet update): w(c) P(c)(1 - P(c)) (1/(a_c + 1) -
  1/(a_c + m + 1)), with P(c) the model's P(goal | c) and a_c = ess + n_c the Beta
  posterior's strength (n_c real trials already at c);
- everywhere else, through the recalibration (pipeline/adapt.py): its Laplace posterior
  has precision H = l2 I + sum_c n_c g_c x_c x_c^T (x_c the recalibration's design row,
  g_c = P(c)(1 - P(c))), and the delta method gives Var P(c') ~ g_c'^2 x_c'^T H^-1 x_c'.
  m trials at c add m g_c x_c x_c^T to H; the plan-weighted reduction is
  m g_c sum_c' w(c') g_c'^2 (x_c'^T H^-1 x_c)^2 / (1 + m g_c x_c^T H^-1 x_c).

Points are chosen greedily: the best configuration, then H and n_c are updated as if its
trials were run, and so on, N times (ties: configuration order). So the points spread over
the plans' range instead of piling up where P is nearest 0.5.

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


def prior_penalty(model, l2_grid) -> float:
    """The recalibration's penalty behind the score: the adaptation's chosen l2; "off" (no
    recalibration) counts as the largest finite grid value; a simulation model: the median
    of the finite grid values."""
    finite = sorted(float(v) for v in l2_grid if v is not None) or [3.0]
    ad = (model.adaptation or {}).get("adaptation")
    if not ad:
        return finite[len(finite) // 2]
    return finite[-1] if ad.get("l2") is None else float(ad["l2"])


def suggest_points(model, budget: int, steps: Mapping[str, float], trials_per_point: int, ess: float,
                   l2: float = 3.0) -> pd.DataFrame:
    """The `budget` points chosen greedily (see the module docstring): one row each with the
    config's states, grid values, P, real trials, posterior strength, plan weight and the
    score when it was chosen, in the order chosen."""
    from pipeline.adapt import prior_of

    if budget < 1:
        raise ParamsError(f"suggest: budget must be at least 1, got {budget}")
    parents, p_goal = model.outcome_cpt()
    p = np.asarray(p_goal, np.float64).reshape(-1)
    w = plan_weights(model)
    n = real_trials_per_config(model)
    X = prior_of(model).design()
    g = p * (1.0 - p)
    H = l2 * np.eye(X.shape[1]) + (X * (n * g)[:, None]).T @ X
    cands = candidates(model, steps)
    if not cands:
        raise ParamsError("suggest: no grid point falls inside the model's intervals; use a finer --grid")
    idx = np.array([c.config for c in cands])
    m = float(trials_per_point)
    taken = np.zeros(len(cands), bool)
    rows = []
    for _ in range(min(budget, len(cands))):
        Hinv = np.linalg.inv(H)
        B = X @ Hinv @ X[idx].T  # (q, candidates): x_c'^T H^-1 x_c
        s_c = m * g[idx]
        spread = (w * g ** 2) @ (B ** 2)
        global_gain = s_c * spread / (1.0 + s_c * B[idx, np.arange(idx.size)])
        a = ess + n[idx]
        local_gain = w[idx] * g[idx] * (1.0 / (a + 1.0) - 1.0 / (a + m + 1.0))
        score = np.where(taken, -np.inf, global_gain + local_gain)
        j = int(np.argmax(score))  # first maximum: configuration order
        c = cands[j]
        rows.append({"config": c.config, **{f"{k}_interval": st for k, st in c.states.items()}, **c.values,
                     "p": p[c.config], "real_trials": int(n[c.config]), "posterior_strength": float(a[j]),
                     "plan_weight": w[c.config], "score": float(score[j])})
        taken[j] = True
        H = H + s_c[j] * np.outer(X[c.config], X[c.config])
        n[c.config] += m
    return pd.DataFrame(rows)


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
    # Every model variable has a column (ingest refuses a sheet without one); the ones that are
    # not parents of the outcome stay empty: not recorded, stored as missing.
    others = [v.name for v in model.spec.model_variables if v.name not in parents]
    return pd.DataFrame(rows, columns=[*SHEET_HEAD, *parents, *others, model.outcome, *SHEET_TAIL])
