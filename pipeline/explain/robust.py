"""Robust promises: rate a plan by what the model does not know, not by its point estimate.

A learned model gives P(success | outcome-parent cell) as the share of training trials in that
cell that succeeded. Two things make that share too sure on a robot the model never saw:
  * thin cells: 20 of 20 successes reads P = 1.000, yet 20 trials cannot tell 1.00 from 0.93;
  * physics: trials learned over a physics family pool every variant; a cell where one kind
    of physics fails (a cube released from 4 cm tilts more under a sloppier release) reads
    5/6 of the variants' success as if it held everywhere.

`robust(model, counts, settings)` returns a `RobustModel`: the same network whose outcome
CPTs (the task's outcome and each action's own outcome node) hold, per parent cell, the
smaller of
  1. the `quantile` (default 0.1) of the cell's Jeffreys posterior Beta(s + 1/2, n - s + 1/2)
     from the pooled counts (s successes of n), and
  2. over the physics variants the training trials came from (`counts`, written by learn as
     variants.json when the table has a `physics_variant` column), the smallest variant's
     rate shrunk towards the pooled one: (s_v + k p) / (n_v + k), k = `shrink` pseudo-trials
     (for an adapted model, also the simulation's own bound: `lower_bounds`);
  3. with `neighbours` = 1 (the Advisor's default), the same bound of each neighbouring cell
     along every continuous variable the robot acts on (the interval just below and just
     above, where it has trials): a cell is rated by the worst of itself and its neighbours,
     so a plan or a correction is rated high only deep inside the region that succeeds, where
     a shift of the success boundary (other physics) by one interval still leaves it inside.
Every search and every decision then runs on this lower bound: the Advisor leaves a plan
alone only when its bound is above epsilon, and a correction lands where the bound is.
`RobustModel.p_interval(states)` gives the promise of a cell: the point estimate (the pooled
share), the bound, and the upper end of the same Beta interval.

A cell without training trials keeps the model's placeholder (its support is 0 and the
Advisor says so). Without variant counts only the Beta bound applies.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Mapping

import numpy as np


from pipeline.causal.model import VARIANTS_FILE  # noqa: E402,F401 - written by CausalModel.save

# The trials table's column naming each trial's physics variant (a family run).
VARIANT_COLUMN = "physics_variant"


@dataclass(frozen=True)
class RobustSettings:
    """How the lower bound of a cell's P is made (module docstring)."""

    # Posterior quantile of the pooled Beta bound (0.1: the lower end of an 80 % interval).
    quantile: float = 0.1
    # Pseudo-trials of the pooled rate added to each variant's counts.
    shrink: float = 10.0
    # 1: a cell's bound is the worst of its own and its neighbours' along each actionable
    # continuous variable (module docstring, 3); 0: the cell alone.
    neighbours: int = 0

    def __post_init__(self) -> None:
        if not 0.0 < self.quantile < 0.5:
            raise ValueError(f"robust quantile must be in (0, 0.5), got {self.quantile}")
        if not self.shrink >= 0.0:
            raise ValueError(f"robust shrink must be >= 0, got {self.shrink}")
        if self.neighbours not in (0, 1):
            raise ValueError(f"robust neighbours must be 0 or 1, got {self.neighbours!r}")


def outcome_nodes(model) -> dict[str, tuple[str, ...]]:
    """Node -> goal states of every node a search or the Advisor rates: the task's outcome and
    each action's own outcome node."""
    from pipeline.explain.actions import action_target

    out = {model.spec.outcome.name: tuple(model.goal_states)}
    for a in model.spec.actions:
        node, goal = action_target(model, a.index)
        out.setdefault(node, goal)
    return out


def beta_quantile(s: np.ndarray, n: np.ndarray, q: float) -> np.ndarray:
    """The q-quantile of Beta(s + 1/2, n - s + 1/2) elementwise (Jeffreys prior)."""
    from scipy.special import betaincinv

    s = np.asarray(s, dtype=np.float64)
    n = np.asarray(n, dtype=np.float64)
    return betaincinv(s + 0.5, n - s + 0.5, q)


def cell_counts(model, node: str, goal: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(successes, trials, P(goal)) per parent cell of `node` from its CPT and support (MLE:
    the CPT is the share; a cell without trials has 0 of 0)."""
    c = model.cpt(node)
    gi = [model.state_names[node].index(g) for g in goal]
    n = c.support.astype(np.float64)
    p = c.table[gi].sum(axis=0)
    return np.rint(p * n), n, p


def lower_bounds(model, counts: Mapping[str, Mapping[str, Any]] | None, settings: RobustSettings) -> dict[str, np.ndarray]:
    """Node -> the lower bound of P(goal | parent cell), shape of the node's parent cells (NaN
    where the cell has no trials); never above the cell's P.

    With the variants' counts, the simulation's own bound is taken too (its pooled counts are
    the variants' sum): for a model adapted to a robot (pipeline/adapt.py), whose P mixes in
    real trials, the bound is the smaller of the adapted one and the simulation's, so real
    trials can make the advice more careful but not bolder than the simulation allows (a
    cell only real trials reached keeps its own bound). For a model learned on the
    simulation alone both are the same."""
    out = {}
    q, k = settings.quantile, settings.shrink
    for node, goal in outcome_nodes(model).items():
        s, n, p = cell_counts(model, node, goal)
        low = beta_quantile(s, n, q)
        per = (counts or {}).get(node)
        if per:
            parts = [(np.asarray(vc["s"], dtype=np.float64).reshape(n.shape),
                      np.asarray(vc["n"], dtype=np.float64).reshape(n.shape))
                     for _, vc in sorted(per["variants"].items())]
            s_sim = sum(sv for sv, _ in parts)
            n_sim = sum(nv for _, nv in parts)
            with np.errstate(invalid="ignore", divide="ignore"):
                pooled = s_sim / n_sim  # NaN where no variant has a trial (never read there)
                low = np.where(n_sim > 0, np.minimum(low, beta_quantile(s_sim, n_sim, q)), low)
                for sv, nv in parts:
                    low = np.where(nv > 0, np.minimum(low, (sv + k * pooled) / (nv + k)), low)
        # A cell without a success reads 0, not its Beta quantile.
        out[node] = np.where(n > 0, np.minimum(low, p), np.nan)
        if settings.neighbours:
            out[node] = worst_of_neighbours(out[node], neighbour_axes(model, node))
    return out


def neighbour_axes(model, node: str) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Axis of `node`'s parent cells -> (state index of the interval just below, just above)
    per state, for every parent that is continuous (discretized) and actionable; a state
    without such a neighbour (the first or last interval, or a state that is not an interval,
    such as `na`) maps to itself."""
    actionable = {v.name for v in model.spec.model_variables if v.actionable}
    out = {}
    for axis, parent in enumerate(model.parents(node)):
        if parent not in model.intervals or parent not in actionable:
            continue
        states = list(model.state_names[parent])
        labels = list(model.intervals[parent].labels)
        below = np.arange(len(states))
        above = np.arange(len(states))
        for j, lab in enumerate(labels):
            if lab not in states:
                continue
            i = states.index(lab)
            if j > 0 and labels[j - 1] in states:
                below[i] = states.index(labels[j - 1])
            if j + 1 < len(labels) and labels[j + 1] in states:
                above[i] = states.index(labels[j + 1])
        out[axis] = (below, above)
    return out


def worst_of_neighbours(bound: np.ndarray, axes: Mapping[int, tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """Per cell the smallest of its `bound` and its neighbours' along each axis of `axes`
    (neighbour_axes); neighbours without trials (NaN) are passed over, and a cell without
    trials stays NaN."""
    out = bound.copy()
    for axis, (below, above) in axes.items():
        for idx in (below, above):
            out = np.fmin(out, np.take(bound, idx, axis=axis))
    return np.where(np.isnan(bound), np.nan, out)


class RobustModel:
    """Marker base: the class `robust` makes derives from the model's own class and this."""


def robust(model, counts: Mapping[str, Any] | None = None, settings: RobustSettings | None = None):
    """`model` with each rated node's P(goal | cell) replaced by its lower bound (module
    docstring); `counts` as `variant_counts` returns (default: the model's own
    `variant_counts`, saved with it; None there: the pooled bound only)."""
    from pipeline.causal.parameters import CPT

    settings = settings or RobustSettings()
    if counts is None:
        counts = getattr(model, "variant_counts", None)
    bounds = lower_bounds(model, counts, settings)
    cpts = dict(model.cpts)
    for node, goal in outcome_nodes(model).items():
        c = model.cpts[node]
        low = bounds[node]
        gi = [model.state_names[node].index(g) for g in goal]
        oi = [i for i in range(len(model.state_names[node])) if i not in gi]
        t = c.table.copy()
        pg = t[gi].sum(axis=0)
        po = t[oi].sum(axis=0)
        new_g = np.where(np.isfinite(low), low, pg)
        # Goal states share the bound as they shared P (a cell of P 0 has a bound of 0); the
        # rest share 1 - bound as they shared 1 - P, or equally where 1 - P was 0.
        with np.errstate(invalid="ignore", divide="ignore"):
            t[gi] = t[gi] * np.where(pg > 0, new_g / pg, 0.0)
            t[oi] = np.where(po > 0, t[oi] * ((1.0 - new_g) / po), (1.0 - new_g) / len(oi))
        cpts[node] = CPT(node=c.node, parents=c.parents, table=t, support=c.support)
    cls = _robust_class(type(model))
    kwargs = {f.name: getattr(model, f.name) for f in fields(model) if f.init}
    kwargs["cpts"] = cpts
    out = cls(**kwargs)
    out.base_cpts = model.cpts
    out.bounds = bounds
    out.robust_settings = settings
    return out


_CLASSES: dict[type, type] = {}


def _robust_class(base: type) -> type:
    """A subclass of the model's class with `p_interval` (made once per class)."""
    cls = _CLASSES.get(base)
    if cls is None:

        def p_interval(self, states: Mapping[str, str]) -> dict[str, float] | None:
            """The promise at the outcome-parent cell of `states`: {"p": pooled share,
            "low": the bound the decisions use, "high": the upper end of the Beta interval,
            "level": its two-sided level, "support": trials}; None when a parent is not
            given or the cell has no training trials."""
            node = self.outcome
            c = self.base_cpts[node]
            try:
                idx = tuple(self.state_names[p].index(states[p]) for p in c.parents)
            except (KeyError, ValueError):
                return None
            n = int(c.support[idx])
            if n == 0:
                return None
            goal = [self.state_names[node].index(g) for g in self.goal_states]
            p = float(c.table[goal][(slice(None), *idx)].sum())
            s = round(p * n)
            q = self.robust_settings.quantile
            hi = float(beta_quantile(np.array(s), np.array(n), 1.0 - q))
            return {"p": p, "low": float(self.bounds[node][idx]), "high": hi, "level": 1.0 - 2.0 * q, "support": n}

        def for_outcome(self, node, goal_states):
            """The view rating `node` (CausalModel.for_outcome), with the bounds kept."""
            view = base.for_outcome(self, node, goal_states)
            if view is not self:
                view.base_cpts, view.bounds, view.robust_settings = self.base_cpts, self.bounds, self.robust_settings
            return view

        cls = type("Robust" + base.__name__, (base, RobustModel),
                   {"p_interval": p_interval, "for_outcome": for_outcome, "__doc__": robust.__doc__})
        _CLASSES[base] = cls
    return cls


# --- the variants' counts ------------------------------------------------------------------
def variant_counts(df, model, params, column: str = VARIANT_COLUMN) -> dict[str, Any] | None:
    """Per rated node, per physics variant: successes and trials per parent cell of the sim
    rows of trials frame `df`, discretized with `model`'s intervals (None if `df` has no
    `column` or a single variant)."""
    from pipeline.causal.data import encode_table, frame_source

    if column not in df.columns:
        return None
    sim = df[df["source"] == "sim"] if "source" in df.columns else df
    names = sorted(str(v) for v in sim[column].dropna().unique())
    if len(names) < 2:
        return None
    spec = model.spec
    cols = [c for c in ["trial_id", "source", *spec.model_nodes] if c in df.columns]
    p = params.model_copy(update={"cv": params.cv.model_copy(update={"folds": 0})})
    rated = outcome_nodes(model)
    out: dict[str, Any] = {node: {"parents": list(model.parents(node)), "variants": {}} for node in rated}
    for name in names:
        part = sim[sim[column].astype(str) == name]
        enc = encode_table(frame_source(part[cols], p.batch_size), spec, p, f"trials of physics variant {name!r}",
                           intervals=model.intervals, states=model.state_names)
        total = enc.total
        for node, goal in rated.items():
            parents = list(model.parents(node))
            keep = [enc.nodes.index(x) for x in (node, *parents)]
            drop = tuple(i for i in range(total.ndim) if i not in keep)
            marg = total.sum(axis=drop)
            # Axes of marg are in node order of `keep` sorted; put node first, parents after.
            order = sorted(keep)
            marg = np.transpose(marg, [order.index(i) for i in keep])
            gi = [model.state_names[node].index(g) for g in goal]
            out[node]["variants"][name] = {"n": marg.sum(axis=0).astype(int).ravel().tolist(),
                                           "s": marg[gi].sum(axis=0).astype(int).ravel().tolist()}
    return out


def load_robust(directory: str | Path, settings: RobustSettings | None = None):
    """The robust model of a model folder (its variants.json when present)."""
    from pipeline.causal.model import CausalModel

    return robust(CausalModel.load(directory), None, settings)


__all__ = [
    "RobustSettings", "RobustModel", "robust", "lower_bounds", "beta_quantile", "variant_counts", "load_robust",
    "neighbour_axes", "worst_of_neighbours",
    "VARIANTS_FILE", "VARIANT_COLUMN",
]
