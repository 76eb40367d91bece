"""The outcome's CPT as the review shows it: P(outcome in X_goal | parents) over every parent
configuration, its heat map on the viridis colour map, the cell of a configuration, the
bounds and the legend of the drawing (pipeline.review.log logs it)."""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from pipeline.errors import ReviewError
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



# The CPT's pane in a trial's tab of a 1600 x 1000 page (pixels, less its title bar).
CPT_PANE_PX = (620.0, 240.0)


@dataclass(frozen=True)
class CPTLabels:
    """The heat map's axis labels placed to be read in a pane: texts, their points (a label is
    drawn centred under its point), the colour scale's x and the view's bounds."""

    texts: list[str]
    points: list[tuple[float, float]]
    scale_x: float  # the colour scale's left edge
    swatch: tuple[tuple[float, float], tuple[float, float]]  # the "no data" swatch: min, size
    x_range: tuple[float, float]
    y_range: tuple[float, float]


def cpt_labels(cpt: OutcomeCPT, pane: tuple[float, float] = CPT_PANE_PX, cell: int = CPT_CELL) -> CPTLabels:
    """Axis labels that do not overlap in `pane` (pixels): the heat map drawn as large as the
    pane allows beside its row labels and colour scale; every k-th row and column labelled when
    the cells are smaller than a label; one header line naming the axes; the scale's ticks."""
    from pipeline.review.tree import LABEL_H_PX, label_px

    p2, _ = _cpt_grid(cpt)
    rows, cols = p2.shape
    row_texts = _row_labels(cpt) if len(cpt.parents) > 1 else [""] * rows
    col_texts = list(cpt.parent_states[-1]) if cpt.parents else [""]
    last = cpt.parents[-1] if cpt.parents else cpt.outcome
    header = (f"rows: {' '.join(cpt.parents[:-1])} ↓   " if len(cpt.parents) > 1 else "") + f"{last} →"
    ticks = [f"P({cpt.outcome}) 1.0", "0.5", "0.0"]
    w_rows = max((label_px(t) for t in row_texts if t), default=0.0)
    w_ticks = max(label_px(t) for t in ticks)
    h = max(rows, 3) * cell
    # px per unit: the map, its row labels, the scale bar and ticks across; the header, the
    # column labels, the map and the "no data" swatch down.
    s = min((pane[0] - w_rows - w_ticks - 40.0) / ((cols + 1.5) * cell),
            (pane[1] - 4 * LABEL_H_PX - 44.0) / h, 3.0)
    s = max(s, 1e-3)
    cell_px = cell * s
    k_row = max(1, -(-int(LABEL_H_PX) // max(int(cell_px), 1)))
    k_col = max(1, -(-int(max(label_px(t) for t in col_texts) + 4) // max(int(cell_px), 1)))
    texts, points = [], []
    for c, t in enumerate(col_texts):
        if c % k_col == 0 and t:
            texts.append(t), points.append(((c + 0.5) * cell, -(LABEL_H_PX + 13.0) / s))
    for r, t in enumerate(row_texts):
        if r % k_row == 0 and t:
            texts.append(t), points.append((-(w_rows / 2 + 6.0) / s, (r + 0.5) * cell - (LABEL_H_PX / 2 + 2.0) / s))
    left = -(w_rows + 12.0) / s
    texts.append(header), points.append((left + (label_px(header) / 2) / s, -(2 * LABEL_H_PX + 16.0) / s))
    bx = cols * cell + 0.5 * cell
    for v, t in zip((1.0, 0.5, 0.0), ticks):
        texts.append(t), points.append((bx + cell / 2 + (label_px(t) / 2 + 4.0) / s, (1 - v) * h - (LABEL_H_PX / 2 + 2.0) / s))
    # The "no data" swatch under the scale, labelled beside it like a tick.
    sy = h + (LABEL_H_PX + 6.0) / s
    swatch = ((bx, sy - 6.0 / s), (cell / 2, 12.0 / s))
    texts.append("no data"), points.append((bx + cell / 2 + (label_px("no data") / 2 + 4.0) / s, sy - (LABEL_H_PX / 2 + 2.0) / s))
    right = bx + cell / 2 + (max(w_ticks, label_px("no data")) + 10.0) / s
    top = -(2 * LABEL_H_PX + 20.0) / s
    bottom = sy + (LABEL_H_PX / 2 + 6.0) / s
    # The pane's aspect, centred (the view fits these bounds).
    w, hh = max(right - left, pane[0] / s), max(bottom - top, pane[1] / s)
    cx, cy = (left + right) / 2, (top + bottom) / 2
    return CPTLabels(texts, points, bx, swatch, (cx - w / 2, cx + w / 2), (cy - hh / 2, cy + hh / 2))


def label_boxes(lab: CPTLabels, pane: tuple[float, float] = CPT_PANE_PX) -> list[tuple[float, float, float, float]]:
    """Where each label lands on screen (x0, y0, x1, y1 pixels in the pane) when the view shows
    the labels' bounds fitted to `pane`: centred under its point."""
    from pipeline.review.tree import LABEL_H_PX, label_px

    (x0, x1), (y0, y1) = lab.x_range, lab.y_range
    s = min(pane[0] / (x1 - x0), pane[1] / (y1 - y0))
    ox, oy = (pane[0] - (x1 - x0) * s) / 2, (pane[1] - (y1 - y0) * s) / 2
    out = []
    for (x, y), text in zip(lab.points, lab.texts):
        cx, cy = ox + (x - x0) * s, oy + (y - y0) * s
        w = label_px(text)
        out.append((cx - w / 2, cy + 2.0, cx + w / 2, cy + 2.0 + LABEL_H_PX))
    return out
