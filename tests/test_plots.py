"""The PNG figures: real files of the expected size, layout and colours (plain-array inputs)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from matplotlib.colors import to_rgb
from PIL import Image

from pipeline import plots

EDGES = np.array([-3.0, -1.8, -0.6, 0.6, 1.8, 3.0])


def grid(scale: float) -> np.ndarray:
    c = (EDGES[:-1] + EDGES[1:]) / 2
    x, y = np.meshgrid(c, c)
    return np.exp(-(x**2 + y**2) / scale)


def read_png(path) -> np.ndarray:
    with open(path, "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"
    return np.asarray(Image.open(path).convert("RGB"))


def has_colour(img: np.ndarray, colour: str, tol: int = 6, min_pixels: int = 30) -> bool:
    rgb = np.round(np.array(to_rgb(colour)) * 255)
    return int((np.abs(img.astype(int) - rgb).max(axis=2) <= tol).sum()) >= min_pixels


def test_cpt_png_size_follows_panel_grid(tmp_path):
    panels = [plots.Heatmap(f"dropOff z{k + 1}", grid(4.0 - 0.4 * k), EDGES, EDGES) for k in range(7)]
    out = plots.plot_cpt(tmp_path / "cpt.png", panels, "xOff (cm)", "yOff (cm)", "P(onTop | xOff, yOff, dropOff)")
    img = read_png(out)
    # 7 panels -> 2 rows x 4 columns: (2.6 * 4 + 1.2) x (2.5 * 2 + 0.9) inches at DPI.
    assert img.shape[:2] == (round((2.5 * 2 + 0.9) * plots.DPI), round((2.6 * 4 + 1.2) * plots.DPI))
    assert not has_colour(img, plots.NO_DATA, min_pixels=500)
    # 13 panels in 5 columns (more than 12: no cell values) -> 3 rows, the last one partly empty.
    out13 = plots.plot_cpt(tmp_path / "cpt13.png", [panels[0]] * 13, "x", "y", "t", cols=5)
    assert read_png(out13).shape[:2] == (round((2.5 * 3 + 0.9) * plots.DPI), round((2.6 * 5 + 1.2) * plots.DPI))


def test_cpt_marks_cells_without_data_and_the_evaluated_range(tmp_path):
    g = grid(3.0)
    g[0, :2] = np.nan
    out = plots.plot_cpt(tmp_path / "cpt.png", [plots.Heatmap("p", g, EDGES, EDGES)], "x", "y", "t", rect=(0, 0, 2, 2))
    img = read_png(out)
    assert has_colour(img, plots.NO_DATA, min_pixels=500)
    assert has_colour(img, plots.EVALUATED, tol=30)


def test_sim_vs_real_one_row_per_panel(tmp_path):
    px, py = (a.ravel().astype(float) for a in np.meshgrid([0, 1, 2], [0, 1, 2]))
    rows = [
        plots.Comparison(f"dropOff = {d} cm", plots.Heatmap("m", grid(3.0), EDGES, EDGES),
                         plots.Measured(px, py, np.arange(9) % 6, np.full(9, 5)), np.linspace(0, 1, 9))
        for d in (0.5, 2.0, 3.5, 5.0)
    ]
    out = plots.plot_sim_vs_real(tmp_path / "svr.png", rows, "xOff (cm)", "yOff (cm)", "tiago")
    assert read_png(out).shape[:2] == (round((2.9 * 4 + 0.8) * plots.DPI), round(7.6 * plots.DPI))
    # Points that are not a full grid are drawn as coloured dots, not contours.
    partial = [plots.Comparison("one", rows[0].model, plots.Measured(px[:4], py[:4], np.ones(4), np.full(4, 5)), np.ones(4))]
    assert read_png(plots.plot_sim_vs_real(tmp_path / "p.png", partial, "x", "y", "t")).shape[0] == round(3.7 * plots.DPI)


def test_no_half_written_png_on_error(tmp_path):
    with pytest.raises(ValueError):
        plots.plot_cpt(tmp_path / "x.png", [], "x", "y", "t")
    assert list(tmp_path.iterdir()) == []


# --- the fixed layout: every text on the canvas, clear of the other panels --------------------


def drawn_texts(fig):
    """(axes or None, what, window extent) of every text the drawn figure shows."""
    r = fig.canvas.get_renderer()
    out = [(None, f"figure text {t.get_text()[:40]!r}", t.get_window_extent(r))
           for t in fig.texts if t.get_visible() and t.get_text()]
    for ax in fig.axes:
        if not (ax.get_visible() and ax.axison):
            continue
        for axis in (ax.xaxis, ax.yaxis):
            for tick in axis._update_ticks():  # the ticks the axis draws (inside its limits)
                out += [(ax, f"tick label {lab.get_text()!r}", lab.get_window_extent(r))
                        for lab in (tick.label1, tick.label2) if lab.get_visible() and lab.get_text()]
            if axis.label.get_text():
                out.append((ax, f"axis label {axis.label.get_text()!r}", axis.label.get_window_extent(r)))
        if ax.title.get_text():
            out.append((ax, f"title {ax.title.get_text()[:40]!r}", ax.title.get_window_extent(r)))
        out += [(ax, f"text {t.get_text()!r}", t.get_window_extent(r)) for t in ax.texts if t.get_text()]
    return out


def layout_problems(fig) -> list[str]:
    """Texts past the canvas, over another axes (panel or colour bar), over a text of
    another axes or of the figure, or over their own axes' title; from the extents of the
    drawn figure."""
    fig.canvas.draw()
    w, h = fig.canvas.get_width_height()
    tol = 0.5  # pixels
    inner = lambda b: b.from_extents(b.x0 + tol, b.y0 + tol, b.x1 - tol, b.y1 - tol)  # noqa: E731
    texts = drawn_texts(fig)
    boxes = [(ax, ax.get_window_extent()) for ax in fig.axes if ax.get_visible() and ax.axison]
    out = []
    for owner, what, bb in texts:
        if bb.x0 < -tol or bb.y0 < -tol or bb.x1 > w + tol or bb.y1 > h + tol:
            out.append(f"{what} past the {w} x {h} canvas: {bb.extents.round(1)}")
        out += [f"{what} over another axes at {ab.extents.round(1)}"
                for ax, ab in boxes if ax is not owner and inner(bb).overlaps(ab)]
    for i, (o1, w1, b1) in enumerate(texts):
        # Texts of one axes may meet (a cell value on its cell), except over its title.
        out += [f"{w1} over {w2}" for o2, w2, b2 in texts[i + 1:]
                if (o1 is not o2 or o1 is None or "title" in (w1[:5], w2[:5])) and inner(b1).overlaps(inner(b2))]
    return out


def two_line_panels(n: int, edges=EDGES) -> list:
    return [plots.Heatmap(f"contSize s{k // 5 + 1}: [5.0, 8.9] cm\ncontHeight h{k % 5 + 1}: [0.9, 1.7] cm",
                          grid(3.0), edges, edges) for k in range(n)]


def test_cpt_layout_keeps_every_text_on_the_canvas_and_off_other_panels():
    g = grid(3.0)
    g[0, 0] = np.nan  # the note under the panels
    wide = EDGES * 100  # tick labels -300 ... 300: the margins follow the labels' width
    cases = [
        plots.cpt_figure([plots.Heatmap(f"dropOff z{k + 1}: [0.4, 1.8] cm", g, EDGES, EDGES) for k in range(7)],
                         "xOff (cm)", "yOff (cm)", "cube: P(onTop | xOff, yOff, dropOff)", rect=(0, 0, 2, 2)),
        plots.cpt_figure(two_line_panels(10), "xOff (cm)", "yOff (cm)", "sphere: P(inCont | ...)", cols=5),
        plots.cpt_figure(two_line_panels(6, wide), "a much longer x label (cm)", "a long y label (mm)", "t", cols=3),
        # Titles wider than their panels: the gaps between the columns widen.
        plots.cpt_figure([plots.Heatmap("dropOff z1: [0.4, 1.8] cm, contHeight h1: [0.9, 1]", g, EDGES, EDGES)] * 4,
                         "x", "y", "t", cols=2),
    ]
    for fig in cases:
        assert layout_problems(fig) == []
    r = cases[-1].canvas.get_renderer()
    assert cases[-1].axes[0].title.get_window_extent(r).width > cases[-1].axes[0].get_window_extent().width * 1.1
    # The 7-panel figure keeps its size (2 rows x 4 columns).
    assert tuple(cases[0].get_size_inches()) == (2.6 * 4 + 1.2, 2.5 * 2 + 0.9)


def test_sim_vs_real_and_curve_layouts_keep_every_text_on_the_canvas():
    px, py = (a.ravel().astype(float) for a in np.meshgrid([0, 3, 6], [0, 3, 6]))
    long_title = "contType = Bowl, contSize = 26.0 cm (s5), contHeight = 10.0 cm (h5)"  # wraps to 2 lines
    rows = [plots.Comparison(long_title, plots.Heatmap("m", grid(3.0), EDGES * 2, EDGES * 2),
                             plots.Measured(px, py, np.arange(9) % 6, np.full(9, 5),
                                            np.r_[np.zeros(8, bool), True]), np.linspace(0, 1, 9))
            for _ in range(3)]
    assert layout_problems(plots.sim_vs_real_figure(rows, "xOff (cm)", "yOff (cm)", "sphere, tiago: model vs real")) == []
    # Short titles, panels twice as wide as high (they fill their columns): the gap between
    # the columns holds the right panel's y labels.
    short = [plots.Comparison("z1", plots.Heatmap("m", grid(3.0), EDGES * 100, EDGES * 50),
                              plots.Measured(px * 40, py * 20, np.ones(9), np.full(9, 5)), np.ones(9))] * 2
    assert layout_problems(plots.sim_vs_real_figure(short, "x (mm)", "y (mm)", "cube, ur3")) == []
    one = [plots.Comparison("all points", plots.Heatmap("m", grid(3.0), EDGES, EDGES),
                            plots.Measured(px / 6, py / 3, np.ones(9), np.full(9, 5)), np.ones(9))]
    assert layout_problems(plots.sim_vs_real_figure(one, "xOff_1 (cm)", "xOff_2 (cm)", "tower")) == []
    curve = pd.DataFrame([{"robot": r, "points_adapted": 2 ** k, "repeat": i, "accuracy_adapted": 0.5 + 0.05 * k + 0.01 * i,
                           "accuracy_sim": 0.6} for r in ("tiago", "ur3") for k in range(6) for i in range(3)])
    assert layout_problems(plots.learning_curve_figure(curve, "cube_stacking")) == []


def test_layout_check_sees_a_text_past_the_canvas_and_titles_that_meet():
    # The checker itself: a margin too small or a gap too narrow is reported.
    fig = plots.cpt_figure([plots.Heatmap("p", grid(3.0), EDGES, EDGES)] * 2, "x", "y", "t", cols=2)
    fig.subplots_adjust(left=0.0)  # the y tick labels and label now start left of the canvas
    assert any("past the" in p and "tick label" in p for p in layout_problems(fig))
    fig = plots.cpt_figure([plots.Heatmap("a title wider than its panel, " * 3, grid(3.0), EDGES, EDGES)] * 2,
                           "x", "y", "t", cols=2)
    fig.subplots_adjust(wspace=0.05)
    assert any(p.startswith("title") and " over title" in p for p in layout_problems(fig))


def test_labels_too_large_for_the_figure_overlap_rather_than_fail(tmp_path, caplog):
    # A y label of 60 lines cannot fit beside 2 columns: a warning and a PNG, not an error.
    tall = "\n".join(["y"] * 60)
    out = plots.plot_cpt(tmp_path / "c.png", [plots.Heatmap("p", grid(3.0), EDGES, EDGES)] * 2, "x", tall, "t", cols=2)
    assert read_png(out).shape[:2] == (round(3.4 * plots.DPI), round(6.4 * plots.DPI))
    assert "too small" in caplog.text
