"""The paper's figures as PNG files, headless (matplotlib's Agg canvas, no pyplot state).

`plot_cpt` and `plot_sim_vs_real` take plain arrays and small dataclasses and draw what
they are handed, in the units they are handed (the callers pass centimetres, like the
paper). `write_task_figures` turns a model and a sim2real result into those inputs (through
the builders in pipeline.sim2real) and writes every figure of one task.
"""

from __future__ import annotations

import logging
import math
import re
import textwrap
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import Normalize
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle

from pipeline.atomic import atomic_path

log = logging.getLogger(__name__)

CMAP = "viridis"
# Cells with no data behind them (unsupported parent configurations) are drawn in this beige.
NO_DATA = "#e3cfbd"
# The range evaluated on the real robot (the paper draws it black; red reads on dark cells).
EVALUATED = "tab:red"
DPI = 110


@dataclass(frozen=True)
class Heatmap:
    """One panel: P(goal) over the cells of two interval axes.

    `grid[j, i]` is the probability in x interval i and y interval j (NaN: no data).
    """

    title: str
    grid: np.ndarray
    x_edges: np.ndarray
    y_edges: np.ndarray


@dataclass(frozen=True)
class Measured:
    """Real trials at evaluation points of one panel (x, y in plot units)."""

    x: np.ndarray
    y: np.ndarray
    successes: np.ndarray
    trials: np.ndarray
    # True where a value lies outside the model's trained range (drawn apart, not contoured).
    outside: np.ndarray | None = None

    @property
    def inside(self) -> np.ndarray:
        return np.ones(len(self.x), bool) if self.outside is None else ~np.asarray(self.outside, bool)

    @property
    def rate(self) -> np.ndarray:
        return np.asarray(self.successes, float) / np.asarray(self.trials, float)


@dataclass(frozen=True)
class Comparison:
    """One row of a sim-vs-real figure: the model's panel and the real trials beside it."""

    title: str
    model: Heatmap
    real: Measured
    # P_model at each measured point, same order as `real`.
    p_model: np.ndarray = field(default_factory=lambda: np.zeros(0))


def _save(fig: Figure, path: str | Path) -> Path:
    FigureCanvasAgg(fig)
    path = Path(path)
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, format="png", dpi=DPI)
    return path


def _grid_shape(n: int, cols: int | None) -> tuple[int, int]:
    cols = cols or min(n, 4)
    return math.ceil(n / cols), cols


def _draw_heatmap(ax, hm: Heatmap, norm: Normalize, annotate: bool, fontsize: float = 7):
    grid = np.ma.masked_invalid(np.asarray(hm.grid, float))
    ax.set_facecolor(NO_DATA)
    mesh = ax.pcolormesh(hm.x_edges, hm.y_edges, grid, cmap=CMAP, norm=norm, edgecolors="white", linewidth=0.4)
    if annotate:
        xc = (hm.x_edges[:-1] + hm.x_edges[1:]) / 2
        yc = (hm.y_edges[:-1] + hm.y_edges[1:]) / 2
        for j, y in enumerate(yc):
            for i, x in enumerate(xc):
                v = hm.grid[j, i]
                text = "n/a" if np.isnan(v) else f"{v:.2f}".lstrip("0") if v < 1 else "1"
                color = "black" if np.isnan(v) or v > 0.6 else "white"
                ax.text(x, y, text, ha="center", va="center", fontsize=fontsize, color=color)
    ax.set_xlim(hm.x_edges[0], hm.x_edges[-1])
    ax.set_ylim(hm.y_edges[0], hm.y_edges[-1])
    return mesh


def plot_cpt(
    path: str | Path,
    panels: Sequence[Heatmap],
    x_label: str,
    y_label: str,
    title: str,
    cols: int | None = None,
    rect: tuple[float, float, float, float] | None = None,
) -> Path:
    """Heatmaps of P(goal | x, y, panel) in a grid of panels (the paper's Fig. 6 and 9).

    `rect` = (x0, y0, x1, y1) draws a black rectangle (the range evaluated on the real robot)
    on every panel (red). Cell values are written in when there are at most 12 panels.
    """
    if not panels:
        raise ValueError("plot_cpt: no panels")
    rows, cols = _grid_shape(len(panels), cols)
    annotate = len(panels) <= 12
    fig = Figure(figsize=(2.6 * cols + 1.2, 2.5 * rows + 0.9), layout="constrained")
    axes = np.atleast_2d(fig.subplots(rows, cols, squeeze=False, sharex=True, sharey=True))
    norm = Normalize(0.0, 1.0)
    mesh = None
    for k, ax in enumerate(axes.flat):
        if k >= len(panels):
            ax.set_axis_off()
            continue
        hm = panels[k]
        mesh = _draw_heatmap(ax, hm, norm, annotate, fontsize=7 if cols <= 4 else 5.5)
        if rect is not None:
            x0, y0, x1, y1 = rect
            ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, edgecolor=EVALUATED, linewidth=1.6))
        ax.set_title(hm.title, fontsize=8 if cols <= 4 else 6.5)
        ax.set_aspect("equal")
        if k % cols == 0:
            ax.set_ylabel(y_label, fontsize=8)
        if k // cols == rows - 1 or k + cols >= len(panels):
            ax.set_xlabel(x_label, fontsize=8)
        ax.tick_params(labelsize=7)
    fig.colorbar(mesh, ax=axes.ravel().tolist(), shrink=0.8, label="P(success)")
    fig.suptitle(title, fontsize=10)
    if any(np.isnan(np.asarray(hm.grid, float)).any() for hm in panels):
        fig.supxlabel("beige: no training data behind the cell (a combination the simulation never produced)", fontsize=7)
    return _save(fig, path)


def _full_grid(x: np.ndarray, y: np.ndarray) -> bool:
    """Whether the points are every combination of their distinct x and y (at least 2 x 2)."""
    xs, ys = np.unique(x), np.unique(y)
    return len(xs) >= 2 and len(ys) >= 2 and len(set(zip(x.tolist(), y.tolist()))) == len(x) == len(xs) * len(ys)


def _limits(ax, x: np.ndarray, y: np.ndarray, base: tuple[float, float, float, float] | None = None) -> None:
    """Axis limits: the points' range padded (no `base`), or `base` = (x0, x1, y0, y1)
    widened, with a pad, on each side where a point lies beyond it."""

    def side(lo: float, hi: float, vals: np.ndarray, fixed: tuple[float, float] | None):
        # 12 % of the points' span on their own; 4 % of the model's range beyond its cells.
        pad = 0.04 * (fixed[1] - fixed[0]) if fixed else 0.12 * ((vals.max() - vals.min()) or 1.0 / 0.12)
        if fixed is None:
            return vals.min() - pad, vals.max() + pad
        return (fixed[0] if vals.min() >= fixed[0] else vals.min() - pad,
                fixed[1] if vals.max() <= fixed[1] else vals.max() + pad)

    ax.set_xlim(*side(0, 0, x, base[:2] if base else None))
    ax.set_ylim(*side(0, 0, y, base[2:] if base else None))


def _draw_real(ax, m: Measured, norm: Normalize):
    """Contours of the real success rate where the points inside the trained range form a
    full grid; every other point as a dot coloured by its rate (outside ones as triangles)."""
    rate = m.rate
    inside = m.inside
    contoured = np.zeros(len(m.x), bool)
    for subset in (np.ones(len(m.x), bool), inside):
        if _full_grid(m.x[subset], m.y[subset]):
            xs, ys = np.unique(m.x[subset]), np.unique(m.y[subset])
            z = np.full((len(ys), len(xs)), np.nan)
            for x, y, r in zip(m.x[subset], m.y[subset], rate[subset]):
                z[np.searchsorted(ys, y), np.searchsorted(xs, x)] = r
            ax.contourf(xs, ys, z, levels=np.linspace(0.0, 1.0, 11), cmap=CMAP, norm=norm)
            contoured = subset
            break
    for mask, marker in ((contoured & inside, "o"), (contoured & ~inside, "^")):
        if mask.any():
            ax.scatter(m.x[mask], m.y[mask], c="black", s=16 if marker == "o" else 30, marker=marker, zorder=3)
    for mask, marker in ((~contoured & inside, "o"), (~contoured & ~inside, "^")):
        if mask.any():
            ax.scatter(m.x[mask], m.y[mask], c=rate[mask], cmap=CMAP, norm=norm, s=110, marker=marker,
                       edgecolors="black", zorder=3)
    for x, y, k, n, ok in zip(m.x, m.y, m.successes, m.trials, inside):
        ax.annotate(f"{int(k)}/{int(n)}" + ("" if ok else "*"), (x, y), xytext=(3, 3),
                    textcoords="offset points", fontsize=7, color="black",
                    bbox=dict(boxstyle="round,pad=0.1", fc="white", ec="none", alpha=0.7))
    _limits(ax, m.x, m.y)


def plot_sim_vs_real(
    path: str | Path,
    rows: Sequence[Comparison],
    x_label: str,
    y_label: str,
    title: str,
) -> Path:
    """Model and real robot side by side, one row per panel (the paper's Fig. 7 and 8).

    Left: the model's P(goal) over the interval cells, the evaluated range boxed and the
    measured points dotted with P_model. Right: the real success rate at the points
    (contours when the points form a full grid), each labelled successes/trials; points
    outside the model's trained range are triangles and their label has a `*`.
    """
    if not rows:
        raise ValueError("plot_sim_vs_real: no rows")
    n = len(rows)
    fig = Figure(figsize=(7.6, 2.9 * n + 0.8), layout="constrained")
    axes = fig.subplots(n, 2, squeeze=False)
    norm = Normalize(0.0, 1.0)
    mesh = None
    any_outside = False
    for r, row in enumerate(rows):
        ax_m, ax_r = axes[r]
        mesh = _draw_heatmap(ax_m, row.model, norm, annotate=False)
        m = row.real
        if len(m.x):
            x0, x1, y0, y1 = m.x.min(), m.x.max(), m.y.min(), m.y.max()
            ax_m.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, edgecolor=EVALUATED, linewidth=1.6))
            any_outside = any_outside or not m.inside.all()
            ax_m.scatter(m.x, m.y, c="black", edgecolors="white", linewidths=0.6, s=16, zorder=3)
            # Points outside the trained range widen the axes: they sit off the model's cells.
            hm = row.model
            _limits(ax_m, m.x, m.y, (hm.x_edges[0], hm.x_edges[-1], hm.y_edges[0], hm.y_edges[-1]))
            for x, y, p in zip(m.x, m.y, row.p_model):
                ax_m.annotate(f"{p:.2f}", (x, y), xytext=(3, 3), textcoords="offset points", fontsize=6.5,
                              bbox=dict(boxstyle="round,pad=0.1", fc="white", ec="none", alpha=0.7))
            _draw_real(ax_r, m, norm)
        ax_m.set_aspect("equal")
        ax_r.set_aspect("equal")
        wrapped = textwrap.fill(row.title, 48)
        ax_m.set_title(f"model: {wrapped}", fontsize=8)
        ax_r.set_title(f"real: {wrapped}", fontsize=8)
        for ax in (ax_m, ax_r):
            ax.set_xlabel(x_label, fontsize=8)
            ax.set_ylabel(y_label, fontsize=8)
            ax.tick_params(labelsize=7)
    fig.colorbar(mesh, ax=axes.ravel().tolist(), shrink=0.6, label="P(success)")
    fig.suptitle(title, fontsize=10)
    note = "red box: the range evaluated on the robot; labels: successes/trials"
    if any_outside:
        note += "; triangle, *: a value outside the model's trained range (end interval used)"
    fig.supxlabel(note, fontsize=7)
    return _save(fig, path)


# --- the figures of one task, from a model and its sim2real result ------------------------------


def _heatmap(model, title: str, grid: np.ndarray, axes: Sequence[str]) -> Heatmap:
    from pipeline import sim2real

    (fx, _), (fy, _) = (sim2real.display_factor(model, v) for v in axes)
    return Heatmap(title, grid, np.asarray(model.intervals[axes[0]].edges) * fx, np.asarray(model.intervals[axes[1]].edges) * fy)


def write_task_figures(model, result, out_dir: str | Path, axes: Sequence[str], cpt_panels: Sequence[str] | None = None) -> list[Path]:
    """Write the figures of one task into `out_dir` and return their paths:
    cpt_<task>.png (Fig. 6 / 9), sim2real_<task>_<robot>.png per robot (Fig. 7 / 8),
    dag_<task>.png (Fig. 5, hand-directed arcs in blue, drawn by pipeline.causal.plot)."""
    from pipeline import sim2real

    out_dir = Path(out_dir)
    task = result.task
    written = []
    missing = [v for v in axes if v not in model.nodes]
    if missing:
        log.warning("%s: heatmap axes %s are not nodes of the model; CPT and sim-vs-real figures skipped "
                    "(params sim2real.axes)", task, missing)
        return written + [_write_dag(model, out_dir, task)]
    x_label, y_label = (sim2real.axis_label(model, v) for v in axes)
    panel_vars = sim2real.cpt_panel_variables(model, axes, cpt_panels)
    panels = [_heatmap(model, t, g, axes) for t, g in sim2real.cpt_panels(model, axes, panel_vars)]
    pts = result.points
    rect = None
    if len(pts) and all(v in pts for v in axes):
        (fx, _), (fy, _) = (sim2real.display_factor(model, v) for v in axes)
        xs, ys = pts[axes[0]].astype(float) * fx, pts[axes[1]].astype(float) * fy
        if xs.notna().all() and ys.notna().all():
            rect = (xs.min(), ys.min(), xs.max(), ys.max())
    given = ", ".join([*axes, *panel_vars])
    cols = len(model.states(panel_vars[-1])) if len(panel_vars) == 2 else None
    written.append(plot_cpt(out_dir / f"cpt_{task}.png", panels, x_label, y_label,
                            f"{task}: P({model.outcome} | {given})" + (", real-robot range in red" if rect else ""),
                            cols=cols, rect=rect))
    if all(v in result.point_vars for v in axes):
        (fx, _), (fy, _) = (sim2real.display_factor(model, v) for v in axes)
        for robot in sorted(pts["robot"].unique()):
            mine = pts[pts["robot"] == robot]
            rows = []
            for panel in sim2real.point_panels(mine, result.point_vars, axes):
                first = panel.iloc[0]
                evidence = {v: first[f"{v}_interval"] for v in result.point_vars
                            if v not in axes and first[f"{v}_interval"] is not None}
                grid = sim2real.cpt_grid(model, axes[0], axes[1], evidence)
                title = sim2real.panel_title(model, panel, result.point_vars, axes)
                real = Measured(panel[axes[0]].to_numpy(float) * fx, panel[axes[1]].to_numpy(float) * fy,
                                panel["successes"].to_numpy(), panel["trials"].to_numpy(),
                                (panel["outside"] != "").to_numpy())
                rows.append(Comparison(title, _heatmap(model, title, grid, axes), real, panel["p_model"].to_numpy()))
            acc = result.summary["accuracy"][robot]
            head = (f"{task}, {robot}: model vs real, sim2real accuracy {acc['value']:.2f} "
                    f"[{acc['ci_low']:.2f}, {acc['ci_high']:.2f}]")
            safe = re.sub(r"[^A-Za-z0-9_.-]", "_", str(robot))  # a robot name is not a path
            written.append(plot_sim_vs_real(out_dir / f"sim2real_{task}_{safe}.png", rows, x_label, y_label, head))
    written.append(_write_dag(model, out_dir, task))
    return written


def _write_dag(model, out_dir: Path, task: str) -> Path:
    """dag_<task>.png, drawn by the learn stage's own drawer (hand-directed arcs in blue)."""
    from pipeline.causal.plot import write_dag_png

    dag = out_dir / f"dag_{task}.png"
    with atomic_path(dag, suffix=".png") as tmp:
        write_dag_png(tmp, list(model.nodes), list(model.edges), dict(model.arc_origin), model.outcome,
                      f"{task}: learned DAG")
    return dag


def plot_learning_curve(curve, task: str, path: str | Path) -> Path:
    """Held-out sim2real accuracy against the number of real points adapted on, per robot:
    the adapted model (mean over the repeats, with each repeat as a dot) and the
    simulation-only model on the same held-out points (dashed)."""
    fig = Figure(figsize=(6.4, 4.0), layout="constrained")
    ax = fig.add_subplot()
    colors = ["tab:blue", "tab:orange", "tab:green", "tab:red"]
    for i, (robot, g) in enumerate(sorted(curve.groupby("robot"), key=lambda kv: kv[0])):
        c = colors[i % len(colors)]
        m = g.groupby("points_adapted")[["accuracy_adapted", "accuracy_sim"]].mean()
        ax.scatter(g["points_adapted"], g["accuracy_adapted"], s=8, color=c, alpha=0.35)
        ax.plot(m.index, m["accuracy_adapted"], "-o", color=c, label=f"{robot}: adapted")
        ax.plot(m.index, m["accuracy_sim"], "--", color=c, label=f"{robot}: simulation only")
    ax.set_xscale("log", base=2)
    ax.set_xlabel("real evaluation points adapted on")
    ax.set_ylabel("sim2real accuracy on the other points")
    ax.set_title(f"{task}: learning curve (held-out points)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path)
