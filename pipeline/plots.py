"""The paper's figures as PNG files, headless (matplotlib's Agg canvas, no pyplot state).

`plot_cpt` and `plot_sim_vs_real` take plain arrays and small dataclasses and draw what
they are handed, in the units they are handed (the callers pass centimetres, like the
paper). `write_task_figures` turns a model and a sim2real result into those inputs (through
the builders in pipeline.sim2real) and writes every figure of one task.

Layout: every figure here is a grid of panels of known structure, so its margins and gaps
are computed, in inches, from the sizes of the texts around the panels (tick labels, axis
labels, titles, the colour bar), each string measured once on the figure's own renderer,
and the figure is drawn once (matplotlib's constrained layout measured every axes' extents
in two passes and drew the figure once more before the real drawing: 31 % of the sim2real
stage's CPU in a profile of the default run, half the time of drawing its figures).
"""

from __future__ import annotations

import logging
import math
import re
import textwrap
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import matplotlib as mpl
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import Normalize
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle
from matplotlib.text import Text
from PIL import Image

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
    """Draw `fig` once on its Agg canvas (at its own dpi, no layout engine, no tight bbox)
    and write it as an RGB PNG: the figure is opaque, and the alpha channel of the RGBA
    buffer only cost encoding time and bytes."""
    canvas = fig.canvas if isinstance(fig.canvas, FigureCanvasAgg) else FigureCanvasAgg(fig)
    canvas.draw()
    img = Image.frombuffer("RGBA", canvas.get_width_height(), canvas.buffer_rgba(), "raw", "RGBA", 0, 1)
    path = Path(path)
    with atomic_path(path, suffix=".png") as tmp:
        img.convert("RGB").save(tmp, format="png", dpi=(fig.dpi, fig.dpi))
    return path


# --- fixed layout -------------------------------------------------------------------------------
# Lengths in inches. PAD is kept at the canvas' edge and on each side of every block of text
# (constrained layout's default pad); tick lengths, tick pads, label and title pads are the
# rc values matplotlib draws with.
PAD = 3 / 72


def _pt(points: float) -> float:
    return points / 72.0


def _rc_pt(key: str) -> float:
    return _pt(mpl.rcParams[key])


def _tick_depth(axis: str) -> float:
    """How far tick marks and the gap to their labels reach out of an axes."""
    return _rc_pt(f"{axis}tick.major.size") + _rc_pt(f"{axis}tick.major.pad")


class _Sizes:
    """Width and height (inches) of a string at a font size on `fig`'s renderer (the one
    the figure is drawn with), each (string, size) measured once."""

    def __init__(self, fig: Figure):
        FigureCanvasAgg(fig)
        self._fig = fig
        self._renderer = fig.canvas.get_renderer()
        self._cache: dict[tuple[str, float | str], tuple[float, float]] = {}

    def __call__(self, text: str | None, fontsize: float | str) -> tuple[float, float]:
        if not text:
            return 0.0, 0.0
        key = (text, fontsize)
        if key not in self._cache:
            t = Text(0, 0, text, fontsize=fontsize)
            t.set_figure(self._fig)
            bb = t.get_window_extent(self._renderer)
            self._cache[key] = (bb.width / self._fig.dpi, bb.height / self._fig.dpi)
        return self._cache[key]

    def widest(self, texts, fontsize: float | str) -> float:
        return max((self(t, fontsize)[0] for t in texts), default=0.0)

    def tallest(self, texts, fontsize: float | str) -> float:
        return max((self(t, fontsize)[1] for t in texts), default=0.0)


def _tick_labels(axis) -> list[str]:
    """The major tick labels `axis` will draw at its current length and limits: its locator
    and formatter run as at drawing time, without making tick artists."""
    locs = np.asarray(axis.get_major_locator()(), float)
    labels = axis.get_major_formatter().format_ticks(locs)
    lo, hi = sorted(axis.get_view_interval())
    tol = 1e-10 * max(hi - lo, 1e-300)
    return [t for v, t in zip(locs, labels) if t and lo - tol <= v <= hi + tol]


def _tick_size(sizes: _Sizes, axes, which: str, fontsize: float | str) -> tuple[float, float]:
    """Width of the widest and height of the tallest tick label of the `which` ("x" or "y")
    axis of `axes`, their aspect applied first (the tick count follows the axis length)."""
    texts: set[str] = set()
    for ax in axes:
        ax.apply_aspect()
        texts.update(_tick_labels(ax.xaxis if which == "x" else ax.yaxis))
    return sizes.widest(texts, fontsize), sizes.tallest(texts, fontsize)


def _squeeze(size: float, n: int, a: float, b: float, gap: float) -> tuple[float, float, float]:
    """Margins `a`, `b` and `n - 1` gaps along a side of `size` inches, scaled down if they
    leave the panels less than a tenth of it (the texts then overlap, nothing fails)."""
    used = a + b + (n - 1) * gap
    if size - used >= 0.1 * size:
        return a, b, gap
    log.warning("figure too small for its panels' labels (%.1f of %.1f in): they overlap", used, size)
    k = 0.9 * size / used
    return a * k, b * k, gap * k


def _place_grid(fig: Figure, left: float, right: float, bottom: float, top: float,
                wspace: float, hspace: float, rows: int, cols: int) -> float:
    """Set the subplot grid's margins and gaps, given in inches; returns the panel width."""
    W, H = fig.get_size_inches()
    left, right, wspace = _squeeze(W, cols, left, right, wspace)
    bottom, top, hspace = _squeeze(H, rows, bottom, top, hspace)
    pw = (W - left - right - (cols - 1) * wspace) / cols
    ph = (H - bottom - top - (rows - 1) * hspace) / rows
    fig.subplots_adjust(left=left / W, right=1 - right / W, bottom=bottom / H, top=1 - top / H,
                        wspace=wspace / pw, hspace=hspace / ph)
    return pw


def _fit_titles(W: float, cols: int, left: float, right: float, wspace: float,
                titles: Sequence[float], edge: float = PAD) -> tuple[float, float, float]:
    """Margins and column gap (inches) widened from the given ones where the columns' titles
    (their widths in `titles`) are wider than their panels: the titles stay PAD inside the
    canvas on the left, `edge` from its right side (what stands right of the grid, and its
    gap), 2 PAD apart, if the panels keep at least half their width that way; otherwise
    the given margins (titles that long overlap rather than squeeze the panels)."""
    pw0 = (W - left - right - (cols - 1) * wspace) / cols
    lo, ro, wo = left, right, wspace
    for _ in range(12):  # only grows, each round half the last one's growth or less
        gw = W - lo - ro
        # Titles are centred on panels a pitch (gw + wspace) / cols apart.
        need = max([(titles[c] + titles[c + 1]) / 2 + 2 * PAD for c in range(cols - 1)], default=0.0)
        ws = max(wspace, cols * need - gw)
        pw = (gw - (cols - 1) * ws) / cols
        lf = max(left, PAD + (titles[0] - pw) / 2)
        rt = max(right, edge + (titles[-1] - pw) / 2)
        if (W - lf - rt - (cols - 1) * ws) / cols < pw0 / 2:
            return left, right, wspace
        if (lf, rt, ws) == (lo, ro, wo):
            break
        lo, ro, wo = lf, rt, ws
    return lo, ro, wo


class _Colorbar:
    """A colour bar right of the panels, `shrink` of their height and centred on them, a
    twentieth as wide as long (matplotlib's default aspect), flush with the right margin."""

    def __init__(self, fig: Figure, mesh, sizes: _Sizes, label: str, shrink: float, bottom: float, top: float):
        W, H = fig.get_size_inches()
        self.length = shrink * (top - bottom)
        self.width = self.length / 20.0
        y0 = bottom + (top - bottom - self.length) / 2
        self.ax = fig.add_axes((0.0, y0 / H, self.width / W, self.length / H), label="<colorbar>")
        fig.colorbar(mesh, cax=self.ax, label=label)
        tick_w = sizes.widest(_tick_labels(self.ax.yaxis), mpl.rcParams["ytick.labelsize"])
        label_h = sizes(label, mpl.rcParams["axes.labelsize"])[1]
        # The bar, its ticks and labels, its label, PAD at the canvas' edge.
        self.block = self.width + _tick_depth("y") + tick_w + _rc_pt("axes.labelpad") + label_h + PAD
        self._fig = fig

    def place(self) -> None:
        W, _ = self._fig.get_size_inches()
        pos = self.ax.get_position()
        self.ax.set_position((1 - self.block / W, pos.y0, pos.width, pos.height))


def _suptitles(fig: Figure, title: str, note: str | None, title_size: float, note_size: float) -> None:
    """The figure's title at the top and its note at the bottom, PAD from the edges."""
    _, H = fig.get_size_inches()
    fig.suptitle(title, fontsize=title_size, y=1 - PAD / H, va="top")
    if note:
        fig.supxlabel(note, fontsize=note_size, y=PAD / H, va="bottom")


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
    return _save(cpt_figure(panels, x_label, y_label, title, cols, rect), path)


def cpt_figure(
    panels: Sequence[Heatmap],
    x_label: str,
    y_label: str,
    title: str,
    cols: int | None = None,
    rect: tuple[float, float, float, float] | None = None,
) -> Figure:
    """The figure `plot_cpt` writes, laid out, not drawn."""
    if not panels:
        raise ValueError("plot_cpt: no panels")
    rows, cols = _grid_shape(len(panels), cols)
    annotate = len(panels) <= 12
    fig = Figure(figsize=(2.6 * cols + 1.2, 2.5 * rows + 0.9), dpi=DPI)
    # Not shared axes (matplotlib visits every sibling of a shared axes at each look-up of
    # its limits: a quarter of drawing 25 panels) but the same limits and the outer panels'
    # tick labels only, as sharing draws them (the same pixels).
    axes = np.atleast_2d(fig.subplots(rows, cols, squeeze=False))
    norm = Normalize(0.0, 1.0)
    title_size, label_size, tick_size = (8 if cols <= 4 else 6.5), 8, 7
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
        # y=1: the title's pad above the axes (the ticks are below); spares matplotlib's
        # search, at every draw, for a place above each shared axes' tick labels.
        ax.set_title(hm.title, fontsize=title_size, y=1.0)
        ax.set_aspect("equal")
        if k % cols == 0:
            ax.set_ylabel(y_label, fontsize=label_size)
        if k // cols == rows - 1 or k + cols >= len(panels):
            ax.set_xlabel(x_label, fontsize=label_size)
        ax.tick_params(labelsize=tick_size, labelbottom=k // cols == rows - 1, labelleft=k % cols == 0)
        ax.xaxis.offsetText.set_visible(k // cols == rows - 1)
        ax.yaxis.offsetText.set_visible(k % cols == 0)
    last = panels[-1]  # shared axes would show the limits set last
    for ax in axes.flat[:len(panels)]:
        ax.set_xlim(last.x_edges[0], last.x_edges[-1])
        ax.set_ylim(last.y_edges[0], last.y_edges[-1])
    note = None
    if any(np.isnan(np.asarray(hm.grid, float)).any() for hm in panels):
        note = "beige: no training data behind the cell (a combination the simulation never produced)"

    # The layout in inches, from the texts around the panels (inner panels show no tick labels).
    sizes = _Sizes(fig)
    W, H = fig.get_size_inches()
    titles = [hm.title for hm in panels]
    title_h = sizes.tallest(titles, title_size) + _rc_pt("axes.titlepad")
    xlabel_h = sizes(x_label, label_size)[1] + _rc_pt("axes.labelpad")
    ylabel_h = sizes(y_label, label_size)[1] + _rc_pt("axes.labelpad")
    firsts, labelled = axes[:, 0], [ax for ax in axes.flat if ax.get_xlabel()]
    top = PAD + sizes(title, 10)[1] + 2 * PAD + title_h
    bottom = PAD + (sizes(note, 7)[1] + 2 * PAD if note else 0.0) + xlabel_h + _tick_depth("x") \
        + _tick_size(sizes, labelled, "x", tick_size)[1]
    # A panel above the bottom row with none below it has an x label: over the empty slot.
    hspace = 2 * PAD + title_h
    cbar = _Colorbar(fig, mesh, sizes, "P(success)", 0.8, bottom, H - top)
    left, right, wspace = PAD, cbar.block + 2 * PAD, _rc_pt("ytick.major.size") + 2 * PAD
    for _ in range(2):  # the y ticks follow the panels' height, which follows the margins
        _place_grid(fig, left, right, bottom, top, wspace, hspace, rows, cols)
        left = PAD + ylabel_h + _tick_depth("y") + _tick_size(sizes, firsts, "y", tick_size)[0]
        left, right, wspace = _fit_titles(W, cols, left, cbar.block + 2 * PAD, _rc_pt("ytick.major.size") + 2 * PAD,
                                          [sizes.widest(titles, title_size)] * cols, cbar.block + 2 * PAD)
    _place_grid(fig, left, right, bottom, top, wspace, hspace, rows, cols)
    cbar.place()
    _suptitles(fig, title, note, 10, 7)
    return fig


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
    return _save(sim_vs_real_figure(rows, x_label, y_label, title), path)


def sim_vs_real_figure(rows: Sequence[Comparison], x_label: str, y_label: str, title: str) -> Figure:
    """The figure `plot_sim_vs_real` writes, laid out, not drawn."""
    if not rows:
        raise ValueError("plot_sim_vs_real: no rows")
    n = len(rows)
    fig = Figure(figsize=(7.6, 2.9 * n + 0.8), dpi=DPI)
    axes = fig.subplots(n, 2, squeeze=False)
    norm = Normalize(0.0, 1.0)
    title_size, label_size, tick_size = 8, 8, 7
    mesh = None
    any_outside = False
    titles: list[tuple[str, str]] = []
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
            (xlo, xhi), (ylo, yhi) = ax_m.get_xlim(), ax_m.get_ylim()
            for x, y, p in zip(m.x, m.y, row.p_model):
                # Above right of its point; below or left of a point at the top or right
                # edge, so that it stays inside the panel (off the title and the gap).
                top, right = y > yhi - 0.06 * (yhi - ylo), x > xhi - 0.12 * (xhi - xlo)
                ax_m.annotate(f"{p:.2f}", (x, y), xytext=(-3 if right else 3, -3 if top else 3),
                              textcoords="offset points", fontsize=6.5, ha="right" if right else "left",
                              va="top" if top else "baseline",
                              bbox=dict(boxstyle="round,pad=0.1", fc="white", ec="none", alpha=0.7))
            _draw_real(ax_r, m, norm)
        else:  # no real point on these axes in this panel: say so (no limits from no data)
            ax_r.text(0.5, 0.5, "no real point on these axes", transform=ax_r.transAxes, ha="center",
                      va="center", fontsize=7)
            hm = row.model
            ax_r.set_xlim(hm.x_edges[0], hm.x_edges[-1])
            ax_r.set_ylim(hm.y_edges[0], hm.y_edges[-1])
        ax_m.set_aspect("equal")
        ax_r.set_aspect("equal")
        wrapped = textwrap.fill(row.title, 48)
        titles.append((f"model: {wrapped}", f"real: {wrapped}"))
        for ax, t in zip((ax_m, ax_r), titles[-1]):
            ax.set_title(t, fontsize=title_size, y=1.0)  # the pad above the axes (ticks below)
            ax.set_xlabel(x_label, fontsize=label_size)
            ax.set_ylabel(y_label, fontsize=label_size)
            ax.tick_params(labelsize=tick_size)
    note = "red box: the range evaluated on the robot; labels: successes/trials"
    if any_outside:
        note += "; triangle, *: a value outside the model's trained range (end interval used)"

    # The layout in inches, from the texts around the panels; every panel has its own ticks.
    sizes = _Sizes(fig)
    W, H = fig.get_size_inches()
    title_h = sizes.tallest([t for pair in titles for t in pair], title_size) + _rc_pt("axes.titlepad")
    xlabel_h = sizes(x_label, label_size)[1] + _rc_pt("axes.labelpad")
    ylabel_h = sizes(y_label, label_size)[1] + _rc_pt("axes.labelpad")
    xtick_h = _tick_size(sizes, axes.flat, "x", tick_size)[1]
    top = PAD + sizes(title, 10)[1] + 2 * PAD + title_h
    bottom = PAD + sizes(note, 7)[1] + 2 * PAD + xlabel_h + _tick_depth("x") + xtick_h
    hspace = xlabel_h + _tick_depth("x") + xtick_h + 2 * PAD + title_h
    cbar = _Colorbar(fig, mesh, sizes, "P(success)", 0.6, bottom, H - top)
    title_w = [sizes.widest([t[c] for t in titles], title_size) for c in (0, 1)]
    left, right, wspace = PAD, cbar.block + 2 * PAD, 2 * PAD
    for _ in range(2):  # the y ticks follow the panels' height, which follows the margins
        _place_grid(fig, left, right, bottom, top, wspace, hspace, n, 2)
        ylab = [ylabel_h + _tick_depth("y") + _tick_size(sizes, axes[:, c], "y", tick_size)[0] for c in (0, 1)]
        left, right, wspace = _fit_titles(W, 2, PAD + ylab[0], cbar.block + 2 * PAD, 2 * PAD + ylab[1], title_w,
                                          cbar.block + 2 * PAD)
    _place_grid(fig, left, right, bottom, top, wspace, hspace, n, 2)
    cbar.place()
    _suptitles(fig, title, note, 10, 7)
    return fig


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
        views: dict = {}
        for robot in sorted(pts["robot"].unique()):
            mine = pts[pts["robot"] == robot]
            rows = []
            for panel in sim2real.point_panels(mine, result.point_vars, axes):
                first = panel.iloc[0]
                # (A blank value, a later action's offset at an earlier action's point, is no state.)
                evidence = {v: first[f"{v}_interval"] for v in result.point_vars
                            if v not in axes and isinstance(first[f"{v}_interval"], str)}
                rated, title = model, sim2real.panel_title(model, panel, result.point_vars, axes)
                if "action" in panel:  # a sequence task: the action's own outcome, earlier ones standing
                    from pipeline.explain.actions import action_model
                    from pipeline.sim2real_actions import earlier_successes

                    a = int(first["action"])
                    rated = action_model(model, a, views)
                    evidence.update(earlier_successes(model.spec, model, a))
                    title = f"action {a} ({rated.outcome}), {title}"
                    grid = _action_grid(rated, axes, evidence)
                else:
                    grid = sim2real.cpt_grid(rated, axes[0], axes[1], evidence)
                # A point without a value on an axis (an action not attempted) has no place
                # in the panel: it is left out (and a panel left without points says so).
                on = (panel[axes[0]].notna() & panel[axes[1]].notna()).to_numpy()
                drawn = panel[on]
                real = Measured(drawn[axes[0]].to_numpy(float) * fx, drawn[axes[1]].to_numpy(float) * fy,
                                drawn["successes"].to_numpy(), drawn["trials"].to_numpy(),
                                (drawn["outside"] != "").to_numpy())
                rows.append(Comparison(title, _heatmap(model, title, grid, axes), real, drawn["p_model"].to_numpy()))
            acc = result.summary["accuracy"][robot]
            head = (f"{task}, {robot}: model vs real, sim2real accuracy {acc['value']:.2f} "
                    f"[{acc['ci_low']:.2f}, {acc['ci_high']:.2f}]")
            safe = re.sub(r"[^A-Za-z0-9_.-]", "_", str(robot))  # a robot name is not a path
            written.append(plot_sim_vs_real(out_dir / f"sim2real_{task}_{safe}.png", rows, x_label, y_label, head))
    written.append(_write_dag(model, out_dir, task))
    return written


def _action_grid(view, axes: Sequence[str], evidence: dict) -> np.ndarray:
    """P(an action succeeds | do(the axes' intervals), evidence) as grid[j, i], the view of
    that action's outcome (a later action's offset on an axis does not act on an earlier
    action: its row is flat); NaN where the model has no data behind the cell."""
    from pipeline.errors import QueryError

    x_var, y_var = axes
    xs, ys = (list(view.intervals[v].labels) for v in axes)
    parents = view.parents(view.outcome)
    grid = np.full((len(ys), len(xs)), np.nan)
    for j, y in enumerate(ys):
        for i, x in enumerate(xs):
            given = {**evidence, x_var: x, y_var: y}
            if all(p in given for p in parents) and not view.supported(None, {p: given[p] for p in parents}):
                continue
            try:
                grid[j, i] = view.p_goal(evidence, {x_var: x, y_var: y})
            except QueryError:
                pass
    return grid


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
    return _save(learning_curve_figure(curve, task), path)


def learning_curve_figure(curve, task: str) -> Figure:
    """The figure `plot_learning_curve` writes, laid out, not drawn."""
    fig = Figure(figsize=(6.4, 4.0), dpi=DPI)
    ax = fig.add_subplot()
    if not len(curve):  # nothing scored (a sequence task's adaptation is not): say so
        ax.text(0.5, 0.5, "no learning curve: the adapted model was not scored", transform=ax.transAxes,
                ha="center", va="center", fontsize=9)
        ax.set_axis_off()
        ax.set_title(f"{task}: learning curve (held-out points)", fontsize=10)
        return fig
    colors = ["tab:blue", "tab:orange", "tab:green", "tab:red"]
    for i, (robot, g) in enumerate(sorted(curve.groupby("robot"), key=lambda kv: kv[0])):
        c = colors[i % len(colors)]
        m = g.groupby("points_adapted")[["accuracy_adapted", "accuracy_sim"]].mean()
        ax.scatter(g["points_adapted"], g["accuracy_adapted"], s=8, color=c, alpha=0.35)
        ax.plot(m.index, m["accuracy_adapted"], "-o", color=c, label=f"{robot}: adapted")
        ax.plot(m.index, m["accuracy_sim"], "--", color=c, label=f"{robot}: simulation only")
    ax.set_xscale("log", base=2)
    xlabel, ylabel, title = "real evaluation points adapted on", "sim2real accuracy on the other points", \
        f"{task}: learning curve (held-out points)"
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title, y=1.0)  # the pad above the axes (the ticks are below)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)

    # One panel: margins from its tick labels, axis labels and title.
    sizes = _Sizes(fig)
    W, H = fig.get_size_inches()
    rc = mpl.rcParams
    label = lambda t: sizes(t, rc["axes.labelsize"])[1] + _rc_pt("axes.labelpad")  # noqa: E731
    xticks = _tick_labels(ax.xaxis)
    top = PAD + sizes(title, rc["axes.titlesize"])[1] + _rc_pt("axes.titlepad")
    bottom = PAD + label(xlabel) + _tick_depth("x") + sizes.tallest(xticks, rc["xtick.labelsize"])
    # The last x tick label is centred on the axes' right end: half of it reaches past.
    right = PAD + (sizes(xticks[-1], rc["xtick.labelsize"])[0] / 2 if xticks else 0.0)
    left = PAD
    for _ in range(2):  # the y ticks follow the axes' height
        _place_grid(fig, left, right, bottom, top, 0.0, 0.0, 1, 1)
        left = PAD + label(ylabel) + _tick_depth("y") + _tick_size(sizes, [ax], "y", rc["ytick.labelsize"])[0]
    _place_grid(fig, left, right, bottom, top, 0.0, 0.0, 1, 1)
    return fig
