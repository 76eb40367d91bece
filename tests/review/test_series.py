"""A trial's series and where their legends go (pipeline.review.series), hand-checked."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.review.series import CORNERS, TrialSeries, legend_corner, legend_corners


def test_the_legend_never_covers_the_marker_and_avoids_the_lines():
    x, y = (0.0, 1.0), (0.0, 10.0)
    # A line along the bottom; the marker top left (the cube's failure at 0.22 s, high up).
    bottom = np.column_stack([np.linspace(0, 1, 11), np.full(11, 1.0)])
    assert legend_corner(bottom, (0.2, 9.0), x, y) == "RightTop"
    # The marker top right: the top left is free of points too.
    assert legend_corner(bottom, (0.9, 9.0), x, y) == "LeftTop"
    # Points in the top half everywhere but the left bottom; the marker bottom right.
    top = np.column_stack([np.linspace(0, 1, 11), np.full(11, 9.0)])
    assert legend_corner(top, (0.9, 1.0), x, y) == "LeftBottom"
    # Every corner holds points: the fewest win, the marker's corner never does.
    pts = np.array([[0.9, 9.0]] * 3 + [[0.1, 9.0]] * 2 + [[0.1, 1.0]] * 1 + [[0.9, 1.0]] * 4)
    assert legend_corner(pts, (0.1, 1.0), x, y) == "LeftTop"
    assert legend_corner(pts, None, x, y) == "LeftBottom"
    # The box's edge: a point exactly at 1 - width is inside the right corners.
    assert legend_corner(np.array([[0.5, 9.0]]), None, x, y, box=(0.5, 0.4)) == "RightBottom"
    assert set(CORNERS) == {"LeftTop", "RightTop", "LeftBottom", "RightBottom"}


def test_legend_corners_of_a_trial_that_failed_early():
    """A cube that failed at 0.22 s of 1.5 s, high on its fall: neither legend on the marker."""
    t = np.round(np.arange(0, 1.5001, 0.02), 6)
    z = np.interp(t, [0.0, 0.5], [12.5, 2.5])
    k = int(np.searchsorted(t, 0.22))
    reach = np.where(t < 0.22, 1.0, 0.0)
    s = TrialSeries("cube_up", t, z, None, None, t, reach, k)
    height, outcome = legend_corners(s)
    assert height != "LeftTop" and outcome != "LeftBottom"
    assert (height, outcome) == ("RightTop", "RightTop")
    assert z[k] == pytest.approx(12.5 - 10 * 0.22 / 0.5)  # the marker high on the left
