"""The outcome's CPT (pipeline.review.cpt): from a model and its files, the heat map and cells in the .rrd."""

from __future__ import annotations

import os

import numpy as np
import pytest

os.environ.setdefault("RERUN_ANALYTICS", "0")

from rerun import escape_entity_path_part as rr_escape  # noqa: E402
from review_helpers import CUBE, column, read_rrd  # noqa: E402 (tests/review/review_helpers.py)

from pipeline.review.cpt import CPT_CELL, OutcomeCPT, cpt_heatmap, outcome_cpt, viridis  # noqa: E402
from pipeline.tasks.views import NEUTRAL  # noqa: E402


def test_cpt_tensor_and_heatmap(cube_review):
    path = cube_review[0]
    ents = read_rrd(path)
    assert "/model/cpt_map/image" in ents and "/model/cpt_map/scale" in ents
    img = column(ents["/model/cpt_map/image"], "Image:format")[0][0]
    assert (img["width"], img["height"]) == (7 * CPT_CELL, 5 * CPT_CELL)
    axes = column(ents["/model/cpt_map/labels"], "Points2D:labels")[0]
    assert {"z1", "z7", "x1", "x5", "P(onTop) 1.0", "0.5", "0.0", "no data", "rows: xOff ↓   dropOff →"} <= set(axes)
    data = column(ents["/model/cpt"], "Tensor:data")[0][0]
    assert data["shape"] == [5, 7]
    assert data["names"] == ["xOff", "dropOff"]
    legend = column(ents["/model/legend"], "TextDocument:text")[0][0]
    assert "**dropOff**: z1, z2, z3, z4, z5, z6, z7" in legend
    # Each trial's cell (white) and its fix's (green), in the trial's own entity.
    rec = cube_review[2][0]
    r, c = ("x1 x2 x3 x4 x5".split().index(rec["intervals"]["xOff"]), "z1 z2 z3 z4 z5 z6 z7".split().index(rec["intervals"]["dropOff"]))
    cells = ents["/model/cpt_map/cells/" + rr_escape(rec["trial_id"])]
    mins = column(cells, "Boxes2D:half_sizes")[0]
    centers = column(cells, "Boxes2D:centers")[0]
    k = CPT_CELL
    assert tuple(centers[0]) == ((c + 0.5) * k, (r + 0.5) * k) and tuple(mins[0]) == (k / 2, k / 2)
    z_sol = "z1 z2 z3 z4 z5 z6 z7".split().index(rec["solution_intervals"]["dropOff"])
    assert tuple(centers[1]) == ((z_sol + 0.5) * k, (r + 0.5) * k)
    assert column(cells, "Boxes2D:labels")[0] == ["this trial, P 0.31", "fix, P 0.93"]


def test_outcome_cpt_from_a_model():
    class CPT:
        support = np.array([5, 0, 9])

    class Model:
        spec = CUBE

        def outcome_cpt(self):
            return ["xOff"], np.array([0.1, 0.8, 0.4])

        def states(self, var):
            return {"onTop": ["False", "True"], "xOff": ["x1", "x2", "x3"]}[var]

        def cpt(self, var):
            return CPT()

    cpt = outcome_cpt(Model())
    assert cpt.parents == ("xOff",) and cpt.parent_states == (("x1", "x2", "x3"),)
    np.testing.assert_allclose(cpt.p_goal, [0.1, 0.8, 0.4])
    img = cpt_heatmap(cpt, cell=2)
    assert img.shape == (2, 6, 3)
    # viridis: p 0.1 and 0.4 are anchors 1 and 4; x2 was never seen: grey.
    assert img[0, 0].tolist() == [72, 36, 117] and img[0, 4].tolist() == [42, 120, 142]
    assert img[0, 2].tolist() == list(NEUTRAL)
    assert viridis(np.array([0.025])).tolist() == [[69, 10, 92]]  # a quarter of the way from anchor 0 to 1


def test_model_files_read_without_pgmpy_match_the_model(cube_model):
    from pipeline.causal.model import CausalModel
    from pipeline.cli.review import read_review_model

    spec, intervals, cpt = read_review_model(cube_model)
    m = CausalModel.load(cube_model)
    want = outcome_cpt(m)
    assert spec.name == "cube_stacking" and cpt.parents == want.parents and cpt.parent_states == want.parent_states
    np.testing.assert_array_equal(cpt.p_goal, want.p_goal)  # the XMLBIF table in the right order
    np.testing.assert_array_equal(cpt.support, want.support)
    assert {v: iv.edges for v, iv in intervals.items()} == {v: iv.edges for v, iv in m.intervals.items()}


def _overlaps(boxes) -> list[tuple[int, int]]:
    return [(i, j) for i, a in enumerate(boxes) for j, b in enumerate(boxes) if i < j
            and a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]]


@pytest.mark.parametrize("shape", [(5, 7), (3, 8), (5, 5, 6)])
def test_cpt_axis_labels_do_not_overlap_in_the_tab_s_pane(shape):
    """The cube's 5 x 7, the tower's 3 x 8 and a sphere-like 25 x 6 map (three parents): every
    label's box on screen in a trial tab's CPT pane overlaps no other and stays in the pane;
    every row labelled while the rows are as tall as a label, every k-th when they are not."""
    from pipeline.review.cpt import CPT_PANE_PX, cpt_labels, label_boxes

    names = ("xOff", "yOff", "dropOff")[: len(shape)]
    states = tuple(tuple(f"{n[0]}{k + 1}" for k in range(m)) for n, m in zip(names, shape))
    cpt = OutcomeCPT("onTop", names, states, np.linspace(0, 1, int(np.prod(shape))).reshape(shape))
    lab = cpt_labels(cpt)
    boxes = label_boxes(lab)
    assert _overlaps(boxes) == []
    w, h = CPT_PANE_PX
    assert all(-1 <= b[0] and b[2] <= w + 1 and -1 <= b[1] and b[3] <= h + 1 for b in boxes)
    rows = int(np.prod(shape[:-1]))
    row_labels = [t for t in lab.texts if " " in t and not t.startswith(("rows:", "P(")) and t != "no data"] if len(shape) > 2 else \
        [t for t in lab.texts if t in states[0]]
    assert 0 < len(row_labels) <= rows and (len(row_labels) == rows) == (rows <= 5)
    assert "P(onTop) 1.0" in lab.texts and "no data" in lab.texts and any(t.endswith(f"{names[-1]} →") for t in lab.texts)
