"""The outcome's CPT as the review shows it: P(outcome in X_goal | parents) over every parent
configuration, its heat map on the viridis colour map, the cell of a configuration, the
bounds and the legend of the drawing (pipeline.review.log logs it)."""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from pipeline.review.content import ReviewError
from pipeline.tasks.views import NEUTRAL


@dataclass(frozen=True)
class OutcomeCPT:
    """P(outcome in X_goal | parents) over every parent configuration.

    p_goal has one axis per parent, in `parents` order, of length len(parent_states[i]).
    """

    outcome: str
    parents: tuple[str, ...]
    parent_states: tuple[tuple[str, ...], ...]
    p_goal: np.ndarray
    # Training rows per parent configuration (same shape); cells with none are drawn grey.
    support: np.ndarray | None = None


def outcome_cpt(model: Any) -> OutcomeCPT:
    """The outcome's CPT of a causal model (pipeline.causal.model.CausalModel: `outcome_cpt()`
    -> (parents, P(goal | parents) with one axis per parent), `states(var)`, `cpt(var).support`)."""
    spec = model.spec
    parents, p_goal = model.outcome_cpt()
    parents = tuple(parents)
    pstates = tuple(tuple(str(s) for s in model.states(v)) for v in parents)
    p_goal = np.asarray(p_goal, dtype=float)
    shape = tuple(len(s) for s in pstates)
    if p_goal.shape != shape:
        raise ReviewError(f"outcome CPT of {spec.outcome.name!r}: shape {p_goal.shape}, expected {shape}")
    support = None
    if hasattr(model, "cpt"):
        sup = getattr(model.cpt(spec.outcome.name), "support", None)
        if sup is not None and np.shape(sup) == shape:
            support = np.asarray(sup)
    return OutcomeCPT(spec.outcome.name, parents, pstates, p_goal, support)


# matplotlib's viridis at 11 even steps (colour-blind safe, monotone in lightness).
VIRIDIS = np.array(
    [(68, 1, 84), (72, 36, 117), (65, 68, 135), (53, 95, 141), (42, 120, 142), (33, 145, 140),
     (34, 168, 132), (68, 191, 112), (122, 209, 81), (189, 223, 38), (253, 231, 37)],
    dtype=float,
)
CPT_CELL = 24  # pixels a cell of the heat map


def viridis(p: np.ndarray) -> np.ndarray:
    """RGB (uint8) of values in [0, 1] on the viridis map (linear between its 11 anchors)."""
    p = np.clip(np.nan_to_num(np.asarray(p, dtype=float), nan=0.0), 0.0, 1.0)
    x = np.linspace(0.0, 1.0, len(VIRIDIS))
    rgb = np.stack([np.interp(p, x, VIRIDIS[:, c]) for c in range(3)], axis=-1)
    return np.rint(rgb).astype(np.uint8)


def _cpt_grid(cpt: OutcomeCPT) -> tuple[np.ndarray, np.ndarray]:
    """P and 'unseen' as 2D grids: rows the configurations of all parents but the last (first
    parent slowest), columns the last parent's states."""
    p = np.asarray(cpt.p_goal, dtype=float)
    p2 = p.reshape(1, 1) if p.ndim == 0 else p.reshape(-1, p.shape[-1])
    unseen = np.isnan(p2)
    if cpt.support is not None:
        unseen |= np.asarray(cpt.support).reshape(p2.shape) == 0
    return p2, unseen


def cpt_heatmap(cpt: OutcomeCPT, cell: int = CPT_CELL) -> np.ndarray:
    """An RGB image of P(goal | parents) (`_cpt_grid`'s rows and columns, `cell` pixels each)
    on the viridis map; configurations never seen in training grey."""
    p2, unseen = _cpt_grid(cpt)
    rgb = viridis(p2)
    rgb[unseen] = NEUTRAL
    return np.repeat(np.repeat(rgb, cell, axis=0), cell, axis=1)


def cpt_cell(cpt: OutcomeCPT, states: Mapping[str, Any]) -> tuple[int, int] | None:
    """(row, column) of the heat map holding the parents' `states` (None if one is unknown)."""
    if not cpt.parents:
        return (0, 0)
    idx = []
    for par, sts in zip(cpt.parents, cpt.parent_states):
        s = states.get(par)
        if s is None or str(s) not in sts:
            return None
        idx.append(sts.index(str(s)))
    row = 0
    for i, sts in zip(idx[:-1], cpt.parent_states[:-1]):
        row = row * len(sts) + i
    return row, idx[-1]


def _row_labels(cpt: OutcomeCPT) -> list[str]:
    if len(cpt.parents) <= 1:
        return [cpt.outcome if not cpt.parents else ""]
    return [" ".join(c) for c in itertools.product(*cpt.parent_states[:-1])]


def cpt_bounds(cpt: OutcomeCPT, cell: int = CPT_CELL) -> tuple[tuple[float, float], tuple[float, float]]:
    """2D bounds (x, y) that fit the heat map, its axis labels and the colour scale."""
    p2, _ = _cpt_grid(cpt)
    rows, cols = p2.shape
    return (-3.4 * cell, (cols + 4.2) * cell), (-2.0 * cell, max(rows, 3) * cell + 1.6 * cell)

def cpt_legend(cpt: OutcomeCPT) -> str:
    """Markdown naming the CPT's axes and the states along each."""
    lines = [f"# P({cpt.outcome} in X_goal | {', '.join(cpt.parents) or '∅'})", ""]
    if cpt.parents:
        lines.append(
            "Heat map: one column per state of the last parent, one row per configuration of the "
            "others (first parent slowest); viridis from 0 (dark purple) to 1 (yellow); grey: never "
            "seen in training. In a trial's tab the white box is the trial's cell, the green one the fix's."
        )
        lines.append("")
    for par, states in zip(cpt.parents, cpt.parent_states):
        lines.append(f"- **{par}**: {', '.join(states)}")
    return "\n".join(lines) + "\n"

