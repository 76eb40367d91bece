"""The PNG figures: real files of the expected size, layout and colours (plain-array inputs)."""

from __future__ import annotations

import numpy as np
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
