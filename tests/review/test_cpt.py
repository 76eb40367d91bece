"""The outcome's CPT (pipeline.review.cpt): from a model and its files, the heat map and cells in the .rrd."""

from __future__ import annotations

import os

import numpy as np

os.environ.setdefault("RERUN_ANALYTICS", "0")

from rerun import escape_entity_path_part as rr_escape  # noqa: E402
from review_helpers import CUBE, column, read_rrd  # noqa: E402 (tests/review/review_helpers.py)

from pipeline.review.cpt import CPT_CELL, cpt_heatmap, outcome_cpt, viridis  # noqa: E402
from pipeline.tasks.views import NEUTRAL  # noqa: E402


def test_cpt_tensor_and_heatmap(cube_review):
    path = cube_review[0]
    ents = read_rrd(path)
    assert "/model/cpt_map/image" in ents and "/model/cpt_map/scale" in ents
    img = column(ents["/model/cpt_map/image"], "Image:format")[0][0]
    assert (img["width"], img["height"]) == (7 * CPT_CELL, 5 * CPT_CELL)
    axes = column(ents["/model/cpt_map/labels"], "Points2D:labels")[0]
    assert {"z1", "z7", "x1", "x5", "dropOff →", "1.0", "0.5", "0.0", "P(onTop)"} <= set(axes)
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
