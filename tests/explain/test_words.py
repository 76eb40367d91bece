"""Sentences from the spec's words, and Table I's six inputs explained end to end.

The first tests check the sentence form on Table I's interval changes directly. The golden
tests then fit real models (pgmpy-backed CausalModel) on tables with a planted outcome rule
and explain the paper's six inputs: the intervals and probabilities are our model's, the
sentences must read as Table I's.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from pipeline.explain.records import explanation_record
from pipeline.explain.search import Explainer
from pipeline.explain.words import contrast_sentence, no_solution_sentence
from pipeline.tasks import load_task

XY = [f"x{i}" for i in range(1, 6)]
YS = [f"y{i}" for i in range(1, 6)]
ZS = [f"z{i}" for i in range(1, 8)]
SS = [f"s{i}" for i in range(1, 6)]
HS = [f"h{i}" for i in range(1, 6)]
CUBE_STATES = {"xOff": XY, "yOff": YS, "dropOff": ZS}
SPHERE_STATES = {"xOff": XY, "yOff": YS, "contSize": SS, "contHeight": HS, "contType": ["Glass", "Plate", "Bowl"]}


@pytest.mark.parametrize(
    "failure, solution, changed, sentence",
    [
        # Table I, cube 1: y5 z6 -> y4 z3.
        ({"yOff": "y5", "dropOff": "z6"}, {"yOff": "y4", "dropOff": "z3"}, ["dropOff", "yOff"],
         "The upper cube was stacked too high and too far to the front of the lower cube."),
        # Cube 2: z4 -> z3.
        ({"dropOff": "z4"}, {"dropOff": "z3"}, ["dropOff"], "The upper cube was stacked too high."),
        # Cube 3: x1 y1 -> x2 y2 (a lower interval fixed by a higher one: "down" words).
        ({"xOff": "x1", "yOff": "y1"}, {"xOff": "x2", "yOff": "y2"}, ["xOff", "yOff"],
         "The upper cube was stacked too far to the left and too far to the back of the lower cube."),
    ],
)
def test_cube_sentence_form(failure, solution, changed, sentence):
    assert contrast_sentence(load_task("cube_stacking"), CUBE_STATES, failure, solution, changed) == sentence


@pytest.mark.parametrize(
    "failure, solution, changed, sentence",
    [
        ({"contSize": "s1", "contHeight": "h4"}, {"contSize": "s3", "contHeight": "h3"}, ["contSize", "contHeight"],
         "The container was too small and too high."),
        ({"xOff": "x5"}, {"xOff": "x4"}, ["xOff"], "The sphere was dropped too far to the right."),
        ({"contSize": "s3"}, {"contSize": "s4"}, ["contSize"], "The container was too small."),
        ({"contType": "Glass"}, {"contType": "Bowl"}, ["contType"], "The container was a glass; a bowl would have worked."),
        # Different subjects make separate sentences, in the order given.
        ({"contSize": "s2", "xOff": "x1"}, {"contSize": "s3", "xOff": "x2"}, ["contSize", "xOff"],
         "The container was too small. The sphere was dropped too far to the left."),
        ({"xOff": "x5", "contType": "Plate"}, {"xOff": "x4", "contType": "Bowl"}, ["xOff", "contType"],
         "The sphere was dropped too far to the right. The container was a plate; a bowl would have worked."),
    ],
)
def test_sphere_sentence_form(failure, solution, changed, sentence):
    assert contrast_sentence(load_task("sphere_dropping"), SPHERE_STATES, failure, solution, changed) == sentence


def test_three_phrases_and_no_solution():
    spec = load_task("cube_stacking")
    s = contrast_sentence(
        spec, CUBE_STATES, {"dropOff": "z5", "xOff": "x5", "yOff": "y1"}, {"dropOff": "z4", "xOff": "x4", "yOff": "y2"},
        ["dropOff", "xOff", "yOff"],
    )
    assert s == "The upper cube was stacked too high, too far to the right and too far to the back of the lower cube."
    assert no_solution_sentence(0.8, 0.6312, 8, "max_changes") == (
        "No parametrization within 8 interval changes reaches P(success) > 0.8 on enough training data; "
        "the best found is 0.631."
    )


# -- Table I end to end, on models fitted to planted rules -----------------------------------
# Container geometry of the planted table at scalingFactor 1: type -> (rim diameter, height,
# curvature), metres (fixed here, independent of the simulator's calibration).
BASE = {"Glass": (0.12, 0.14, "None"), "Plate": (0.24, 0.025, "Low"), "Bowl": (0.26, 0.10, "High")}


def planted_sphere_trials(n=40000, seed=1, margin=0.035):
    """Sphere trials on a fixed container geometry (contSize = s * base size, contHeight =
    s * base height) with a planted rule: inside (P 0.97) iff the release point lies more than
    3.5 cm inside the rim, times 0.3 for containers taller than 9.5 cm (the sphere bounces out)."""
    rng = np.random.default_rng(seed)
    types = np.array(["Glass", "Plate", "Bowl"])[rng.integers(3, size=n)]
    s = rng.uniform(0.4, 1.0, n)
    size = s * np.array([BASE[t][0] for t in types])
    height = s * np.array([BASE[t][1] for t in types])
    x, y = rng.uniform(-0.06, 0.06, n), rng.uniform(-0.06, 0.06, n)
    p = 0.97 * (np.hypot(x, y) < size / 2 - margin) * np.where(height > 0.095, 0.3, 1.0)
    return pd.DataFrame(
        {
            "trial_id": [f"sphere_dropping-default-s1-{i:07d}" for i in range(n)],
            "source": "sim",
            "xOff": x, "yOff": y, "contType": types, "scalingFactor": s, "contSize": size, "contHeight": height,
            "contCurvature": [BASE[t][2] for t in types],
            "contColor": np.array(["Red", "Blue", "Green", "Orange"])[rng.integers(4, size=n)],
            "inCont": rng.random(n) < p,
        }
    )


@pytest.fixture(scope="module")
def explainers():
    from pipeline.causal.model import fit_model
    from pipeline.causal.params import LearnParams
    from pipeline.cli.explain import Params, search_settings
    from tests.factories import planted_cube_trials

    params = Params()
    cube = fit_model(planted_cube_trials(), load_task("cube_stacking"), LearnParams(labels={"dropOff": "z"}, cv={"folds": 0}))
    sphere = fit_model(
        planted_sphere_trials(),
        load_task("sphere_dropping"),
        LearnParams(
            labels={"contSize": "s", "contHeight": "h"},
            orient=[["contType", "contHeight"], ["contType", "contSize"], ["contType", "contCurvature"], ["contSize", "contHeight"]],
            cv={"folds": 0},
        ),
    )
    return {
        "cube_stacking": Explainer(cube, search_settings(params, cube.spec)),
        "sphere_dropping": Explainer(sphere, search_settings(params, sphere.spec)),
    }


TABLE_I = [
    ("cube_stacking", {"xOff": 0.0, "yOff": 0.02, "dropOff": 0.08},
     {"xOff": "x3", "yOff": "y5", "dropOff": "z6"}, ["dropOff", "yOff"],
     "The upper cube was stacked too high and too far to the front of the lower cube."),
    ("cube_stacking", {"xOff": 0.015, "yOff": 0.0, "dropOff": 0.05},
     {"xOff": "x4", "yOff": "y3", "dropOff": "z4"}, ["dropOff"],
     "The upper cube was stacked too high."),
    # The paper prints x1/y1 for these values; with its own intervals they are x2 and y4.
    ("cube_stacking", {"xOff": -0.015, "yOff": 0.015, "dropOff": 0.02},
     {"xOff": "x2", "yOff": "y4", "dropOff": "z2"}, ["xOff"],
     "The upper cube was stacked too far to the left of the lower cube."),
    ("sphere_dropping", {"xOff": 0.015, "yOff": 0.015, "contSize": 0.08, "contHeight": 0.1},
     {"xOff": "x4", "yOff": "y4", "contSize": "s1", "contHeight": "h5"}, ["contSize", "contHeight"],
     "The container was too small and too high."),
    ("sphere_dropping", {"xOff": 0.059, "yOff": 0.059, "contSize": 0.21, "contHeight": 0.09},
     {"xOff": "x5", "yOff": "y5", "contSize": "s5", "contHeight": "h4"}, ["xOff"],
     "The sphere was dropped too far to the right."),
    ("sphere_dropping", {"xOff": -0.03, "yOff": -0.03, "contSize": 0.15, "contHeight": 0.017},
     {"xOff": "x2", "yOff": "y2", "contSize": "s3", "contHeight": "h1"}, ["contSize"],
     "The container was too small."),
]


@pytest.mark.parametrize("task, values, intervals, changed, sentence", TABLE_I)
def test_table1_golden(explainers, task, values, intervals, changed, sentence):
    rec = explanation_record(explainers[task], values)
    assert rec["intervals"] == intervals
    assert rec["p_now"] <= 0.8 < rec["p_solution"]
    assert rec["changed"] == changed and rec["sentence"] == sentence


def test_conttype_alone_cannot_fix_when_sizes_are_held(explainers):
    ex = explainers["sphere_dropping"]
    rec = explanation_record(ex, {"xOff": -0.03, "yOff": -0.03, "contSize": 0.15, "contHeight": 0.017, "contType": "Plate"})
    type_only = [n for n in rec["tree"] if n["changed_var"] == "contType" and n["parent"] == 0]
    assert len(type_only) == 2
    assert all(n["p"] == pytest.approx(rec["p_now"]) and not n["solution"] for n in type_only)


def test_conttype_is_the_fix_when_sizes_are_not_given(explainers):
    ex = explainers["sphere_dropping"]
    rec = explanation_record(ex, {"xOff": 0.0, "yOff": 0.0, "contType": "Glass"})
    assert rec["found"] and rec["changed"] == ["contType"]
    assert rec["sentence"] == f"The container was a glass; {'a bowl' if rec['solution_intervals']['contType'] == 'Bowl' else 'a plate'} would have worked."
