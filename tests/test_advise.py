"""The Advisor (pipeline/advise.py) on a CausalModel fitted to a planted cube table, and the
`whyfail predict` command.

Planted rule (tests/planted.py cube_frame): P(onTop) = 0.97 - 0.22 |xi - 2| - 0.22 |yi - 2|
- 0.05 zi over the nominal bins xi, yi in 0..4 and zi in 0..6, so the centre cell at the
lowest drop is 0.97, one x interval off 0.75, two off 0.53.
"""

from __future__ import annotations

import dataclasses
import json
import math

import pytest

from pipeline.advise import Advisor, action_of, nearest_inside, values_from_json
from pipeline.errors import QueryError
from pipeline.explain.query import parse_assignments
from pipeline.tasks import Variable, load_task
from tests.factories import two_action_spec
from tests.planted import cube_frame

# The paper's advisor (point estimates, no fallback): these tests check its mechanics on
# planted probabilities; tests/explain/test_robust.py checks the default rating by the bound.
PAPER = dict(rating="estimate", fallback_gain=None)

CUBE = load_task("cube_stacking")
CENTRE = {"xOff": 0.0, "yOff": 0.0, "dropOff": 0.01}
BAD_X = {"xOff": 0.025, "yOff": 0.0, "dropOff": 0.01}


def fit(spec):
    from pipeline.causal.model import fit_model
    from pipeline.causal.params import LearnParams

    return fit_model(cube_frame(30000, seed=4), spec, LearnParams(labels={"dropOff": "z"}, cv={"folds": 0}))


@pytest.fixture(scope="module")
def model():
    return fit(CUBE)


@pytest.fixture(scope="module")
def model_dir(model, tmp_path_factory):
    d = tmp_path_factory.mktemp("advise") / "cube_stacking"
    model.save(d)
    return d


def bounds(m, var, label):
    iv = m.intervals[var]
    return iv.bounds(list(iv.labels).index(label))


def test_nearest_inside_hand_worked():
    assert nearest_inside(0.5, 0.0, 1.0, 0.1) == 0.5  # inside, away from the edges: kept
    assert nearest_inside(2.0, 0.0, 1.0, 0.1) == 0.9  # above: the upper edge, 10 % inside
    assert nearest_inside(-3.0, 0.0, 1.0, 0.25) == 0.25
    assert nearest_inside(0.95, 0.0, 1.0, 0.1) == 0.9  # inside but nearer than the margin
    assert nearest_inside(0.2, 0.0, 1.0, 0.5) == 0.5  # 0.5: the midpoint
    for bad in (0.0, 0.51, -0.1):
        with pytest.raises(ValueError, match="margin"):
            nearest_inside(0.2, 0.0, 1.0, bad)


def test_a_plan_rated_above_epsilon_comes_back_unchanged(model):
    a = Advisor(model, **PAPER, epsilon=0.8, min_support=5).advise(CENTRE)
    assert a.p_success > 0.9 and not a.correct and not a.found
    assert a.advised == CENTRE and a.changed == [] and a.p_advised == a.p_success
    assert a.intervals == a.advised_intervals == {"xOff": "x3", "yOff": "y3", "dropOff": "z1"}
    assert a.support == a.support_advised and a.support > 100


def test_a_bad_plan_gets_the_nearest_point_of_the_solution_moved_inside(model):
    # x5 (0.53) -> x4 (0.75) is not above 0.8; x3 (0.97) is: two steps of xOff.
    for margin in (0.1, 0.25, 0.5):
        a = Advisor(model, **PAPER, epsilon=0.8, min_support=5, margin=margin).advise(BAD_X)
        assert a.correct and a.found and a.changed == ["xOff"]
        assert a.intervals["xOff"] == "x5" and a.advised_intervals["xOff"] == "x3"
        lo, hi = bounds(model, "xOff", "x3")
        # Planned 2.5 cm lies above x3: its upper edge, margin * width inside.
        assert a.advised["xOff"] == pytest.approx(hi - margin * (hi - lo))
        assert a.advised["yOff"] == 0.0 and a.advised["dropOff"] == 0.01
        assert a.p_advised == pytest.approx(0.97, abs=0.04) and a.p_advised > 0.8
        # The advised values fall in the advised intervals.
        assert model.to_states(a.advised)[0] == a.advised_intervals
    assert "too far to the right" in a.sentence


def test_a_plan_exactly_at_epsilon_is_searched_as_the_search_does(model):
    # The search's goal is P > epsilon: a plan at exactly epsilon is not above it.
    plan = {"xOff": 0.01, "yOff": 0.0, "dropOff": 0.01}  # x4: about 0.75
    p = Advisor(model, **PAPER, epsilon=0.5, min_support=5).advise(plan).p_success
    tie = Advisor(model, **PAPER, epsilon=p, min_support=5).advise(plan)
    assert tie.p_success == p and tie.correct and tie.found and tie.changed == ["xOff"]
    below = Advisor(model, **PAPER, epsilon=math.nextafter(p, 0.0), min_support=5).advise(plan)
    assert not below.correct and below.changed == [] and below.advised == plan


def test_advice_never_changes_a_variable_the_robot_cannot_act_on():
    spec = dataclasses.replace(
        CUBE, variables=tuple(dataclasses.replace(v, actionable=False) if v.name == "xOff" else v for v in CUBE.variables)
    )
    m = fit(spec)
    a = Advisor(m, **PAPER, epsilon=0.8, min_support=5).advise(BAD_X)
    assert "xOff" not in a.changeable and "xOff" not in a.changed
    assert a.advised["xOff"] == BAD_X["xOff"] and a.advised_intervals["xOff"] == "x5"
    # Without xOff the best reachable P is 0.53 (x5 with y3, z1): no correction.
    assert a.correct and not a.found and a.advised == BAD_X


def test_advice_never_changes_the_history():
    spec = two_action_spec()
    m = fit(spec)
    assert action_of(spec) == {"xOff": 0, "yOff": 1, "dropOff": 1, "colorUp": 1, "colorDown": 1}
    adv = Advisor(m, **PAPER, epsilon=0.7, min_support=5)
    # xOff = 1 cm (x4) already happened; the next action's plan y5 is bad: only yOff/dropOff move.
    a = adv.advise({"yOff": 0.025, "dropOff": 0.01}, history={"xOff": 0.01})
    assert a.action == 1 and a.history == {"xOff": 0.01} and "xOff" not in a.advised
    # In the task's search priority (dropOff first: the cube task's defaults.explain.priority).
    assert a.changeable == ["dropOff", "yOff"] and a.changed == ["yOff"]
    # P is of the plan given the history: x4 (0.75 factor) with y3, z1 is about 0.75 > 0.7.
    assert a.advised_intervals == {"yOff": "y3", "dropOff": "z1"} and a.p_advised == pytest.approx(0.75, abs=0.04)
    # With the history at x3 the same plan needs less.
    assert adv.advise({"yOff": 0.0, "dropOff": 0.01}, history={"xOff": 0.0}).changed == []
    with pytest.raises(QueryError, match="belong to one action"):
        adv.advise({"xOff": 0.0, "yOff": 0.0, "dropOff": 0.01})
    with pytest.raises(QueryError, match="earlier actions only"):
        adv.advise({"xOff": 0.0}, history={"yOff": 0.0})
    with pytest.raises(QueryError, match="both the plan and the history"):
        adv.advise({"yOff": 0.0, "dropOff": 0.01}, history={"yOff": 0.0})


def test_a_single_action_task_has_no_history(model):
    with pytest.raises(QueryError, match="earlier actions only"):
        Advisor(model).advise({"xOff": 0.0, "yOff": 0.0}, history={"dropOff": 0.01})


@pytest.mark.parametrize(
    "plan",
    [{"xOff": 0.5, "yOff": 0.0, "dropOff": 0.01}, {"height": 1.0}, {"colorUp": "Pink", "xOff": 0.0}],
)
def test_json_values_get_the_cli_message(plan):
    items = [f"{k}={v}" for k, v in plan.items()]
    with pytest.raises(QueryError) as cli:
        parse_assignments(CUBE, items)
    with pytest.raises(QueryError) as js:
        values_from_json(CUBE, plan, "plan")
    assert str(js.value) == str(cli.value)


def test_bad_json_shapes():
    for raw, msg in [([1, 2], "expected an object"), ({"xOff": None}, "not a number or a category"),
                     ({"xOff": True}, "not a number or a category"), ({"x=1": 0.0}, "not a variable name")]:
        with pytest.raises(QueryError, match=msg):
            values_from_json(CUBE, raw, "plan")


def test_missing_parent_is_refused(model):
    with pytest.raises(QueryError, match="missing dropOff"):
        Advisor(model).advise({"xOff": 0.0, "yOff": 0.0})


def run_cli(argv, capsys):
    from pipeline.cli import main

    code = main(argv)
    out = capsys.readouterr()
    return code, out.out, out.err


def test_cli_predict_prints_the_same_advice(model_dir, capsys, tmp_path):
    from pipeline.cli.predict import Params, make_advisor

    # The planted peak is one cell (0.97) among cells of 0.75: rated with its neighbours it
    # reads 0.68 and no plan is left alone; the printing is checked with the cell alone.
    params = tmp_path / "params.yaml"
    params.write_text("advise: {neighbours: 0}\n")
    cli = ["--params", str(params)]
    code, out, err = run_cli(["predict", str(model_dir), "xOff=0.025", "yOff=0", "dropOff=0.01", "--json", *cli],
                             capsys)
    assert code == 0, err
    expected = make_advisor(model_dir, Params(neighbours=0)).advise(BAD_X).to_json()
    assert json.loads(out) == json.loads(json.dumps(expected))
    code, out, _ = run_cli(["predict", str(model_dir), "xOff=0.025", "yOff=0", "dropOff=0.01", *cli], capsys)
    assert code == 0 and ": correct" in out and "*" in out and "too far to the right" in out
    code, out, _ = run_cli(["predict", str(model_dir), "xOff=0", "yOff=0", "dropOff=0.01", *cli], capsys)
    assert code == 0 and ": go ahead" in out and "*" not in out
    # At the defaults (neighbours 1) the same centre plan is not rated above epsilon (it is
    # the best rated cell, so there is nothing better to advise).
    code, out, _ = run_cli(["predict", str(model_dir), "xOff=0", "yOff=0", "dropOff=0.01"], capsys)
    assert code == 0 and ": go ahead" not in out and ": no correction found" in out
    code, out, err = run_cli(["predict", str(model_dir), "xOff=0", "yOff=0", "dropOff=0.01", "--history", "colorUp=Red"], capsys)
    assert code == 2 and "earlier actions only" in err and out == ""
    code, _, err = run_cli(["predict", str(model_dir), "xOff=0.5", "yOff=0", "dropOff=0.01"], capsys)
    assert code == 2 and "outside the physically plausible range" in err


def test_a_measured_result_of_an_action_is_not_part_of_its_plan():
    # A multi-action task measures where a cube came to rest after its action: that state is
    # evidence for later actions, never known while its own action is planned.
    from pipeline.advise import results_of_actions

    tower = load_task("cube_tower")
    results = results_of_actions(tower)
    assert results == {v.name for v in tower.model_variables if v.is_measured}
    assert results and not any(v.startswith("xOff") for v in results)
    assert results_of_actions(CUBE) == set()  # a task without actions measures its setup first
    spec = two_action_spec()
    measured = dataclasses.replace(spec.variable("dropOff"), sample={"measured": "after action 1"})
    spec2 = dataclasses.replace(spec, variables=tuple(measured if v.name == "dropOff" else v for v in spec.variables))
    assert results_of_actions(spec2) == {"dropOff"}
    adv = Advisor(fit(spec), epsilon=0.7, min_support=5)
    adv.results_ = results_of_actions(spec2)
    with pytest.raises(QueryError, match="measured after action 1"):
        adv.advise({"yOff": 0.0, "dropOff": 0.01}, history={"xOff": 0.0})
