"""The Advisor's settings, caches and edge cases (pipeline/advise.py): the checks at the edges
of each range, the defaults of params.yaml, the bounded caches of explainers, plans without
support, and the promise and change-size helpers. On the planted cube trials of
tests/planted.py (P(onTop) = 0.97 - 0.22 |xi - 2| - 0.22 |yi - 2| - 0.05 zi)."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import pytest
import yaml

import pipeline.advise
from pipeline.advise import (
    Advisor, AdviseSettings, change_size, check_epsilon, check_margin, promise_of, values_from_json,
)
from pipeline.errors import ParamsError, QueryError
from pipeline.tasks import load_task
from tests.factories import two_action_spec
from tests.planted import cube_frame

PAPER = dict(rating="estimate", fallback_gain=None)
CUBE = load_task("cube_stacking")
CENTRE = {"xOff": 0.0, "yOff": 0.0, "dropOff": 0.01}
BAD_X = {"xOff": 0.025, "yOff": 0.0, "dropOff": 0.01}
PARAMS = Path(__file__).resolve().parents[1] / "params.yaml"


def fit(spec, frame=None):
    from pipeline.causal.model import fit_model
    from pipeline.causal.params import LearnParams

    frame = cube_frame(30000, seed=4) if frame is None else frame
    return fit_model(frame, spec, LearnParams(labels={"dropOff": "z"}, cv={"folds": 0}))


@pytest.fixture(scope="module")
def model():
    return fit(CUBE)


# --- the settings' ranges, at their edges ----------------------------------------------------
@pytest.mark.parametrize("field,good,bad", [
    ("quantile", (1e-9, math.nextafter(0.5, 0.0)), (0.0, 0.5, -0.1)),
    ("shrink", (0.0, 1e9), (-1e-9,)),
    ("fallback_gain", (None, 0.0, math.nextafter(1.0, 0.0)), (1.0, -1e-9)),
    ("fallback_depth", (1, 2), (0, -1)),
    ("min_support", (0, 1), (-1,)),
    ("max_changes", (1,), (0,)),
    ("max_nodes", (1,), (0,)),
    ("epsilon", (1e-9, math.nextafter(1.0, 0.0)), (0.0, 1.0)),
    ("margin", (1e-9, 0.5), (0.0, math.nextafter(0.5, 1.0))),
])
def test_each_setting_is_checked_at_the_edges_of_its_range(field, good, bad):
    for v in good:
        assert getattr(AdviseSettings(**{field: v}), field) == v
    for v in bad:
        with pytest.raises(ValueError, match=field):
            AdviseSettings(**{field: v})


def test_each_setting_is_checked_whatever_the_others():
    # A bad setting beside good ones is refused, whichever comes first in the check.
    for bad in ({"quantile": 0.5, "shrink": 10.0}, {"quantile": 0.1, "shrink": -1.0},
                {"min_support": -1}, {"max_changes": 0}, {"max_nodes": 0}):
        with pytest.raises(ValueError, match="must be"):
            AdviseSettings(**bad)
    with pytest.raises(ValueError, match="rating must be one of bound, estimate, got 'mean'"):
        AdviseSettings(rating="mean")
    assert AdviseSettings(rating="estimate").rating == "estimate"


def test_check_epsilon_and_margin_take_numbers_only():
    assert check_epsilon(0.5) == 0.5 and isinstance(check_epsilon(0.5), float)
    assert check_margin(0.5) == 0.5 and check_margin(1e-9) == 1e-9
    for bad in (True, False, "0.5", None, 0, 1, 0.0, 1.0, -0.5, 1.5):
        with pytest.raises(ValueError, match=r"^eps must be a number in \(0, 1\)"):
            check_epsilon(bad, "eps")
    for bad in (True, "0.2", None, 0, 0.0, 1, 0.6, -0.2):
        with pytest.raises(ValueError, match=r"^m must be a number in \(0, 0.5\]"):
            check_margin(bad, "m")


def test_the_defaults_are_the_advise_section_of_params_yaml():
    raw = yaml.safe_load(PARAMS.read_text())["advise"]
    d = AdviseSettings()
    for key in ("epsilon", "min_support", "margin", "max_changes", "max_nodes", "rating", "quantile", "shrink",
                "fallback_gain", "fallback_depth"):
        assert getattr(d, key) == raw[key], key
    assert d.priority == {} and d.inventory == {}


# --- priority ----------------------------------------------------------------------------------
def test_a_priority_of_the_settings_orders_the_changeable_variables(model):
    a = Advisor(model, **PAPER, epsilon=0.8, min_support=5, priority={"cube_stacking": ("yOff", "xOff")}).advise(BAD_X)
    assert a.changeable[:2] == ["yOff", "xOff"]
    # A list is this task's priority.
    b = Advisor(model, **PAPER, epsilon=0.8, min_support=5, priority=["xOff"])
    assert b.settings.priority == {"cube_stacking": ("xOff",)} and b.settings_.priority == ("xOff",)
    # Another task's priority leaves this one at its folder's defaults.
    c = Advisor(model, **PAPER, priority={"sphere_dropping": ("xOff",)})
    from pipeline.tasks import task_defaults

    assert c.settings_.priority == tuple(task_defaults("explain", "priority")["cube_stacking"])
    with pytest.raises(ParamsError, match=r"advise\.priority\.cube_stacking: unknown variable\(s\) zOff"):
        Advisor(model, **PAPER, priority={"cube_stacking": ("xOff", "zOff")})


# --- the caches of explainers ----------------------------------------------------------------
def test_fallback_explainers_are_bounded_and_the_settings_own_is_kept(model, monkeypatch):
    monkeypatch.setattr(pipeline.advise, "MAX_FALLBACK_EXPLAINERS", 2)
    adv = Advisor(model, **PAPER, epsilon=0.8, min_support=5)
    own = adv.explainer((), 0)
    assert adv._fallback_keys == []
    fbs = [adv.explainer((), 0, epsilon=e) for e in (0.5, 0.6, 0.7)]
    # The fallback's search: its own epsilon, fallback_depth times as deep.
    assert fbs[0].settings.epsilon == 0.5 and fbs[0].settings.max_changes == 8 * 4
    assert own.settings.epsilon == 0.8 and own.settings.max_changes == 8
    # The oldest fallback is dropped; the settings' own explainer stays, whatever the fallbacks.
    assert [k[-1] for k in adv._fallback_keys] == [0.6, 0.7] and len(adv._explainers) == 3
    assert adv.explainer((), 0) is own and adv.explainer((), 0, epsilon=0.7) is fbs[2]
    assert adv.explainer((), 0, epsilon=0.5) is not fbs[0]


def test_explainers_per_request_are_bounded_and_the_oldest_dropped(model, monkeypatch):
    monkeypatch.setattr(pipeline.advise, "MAX_REQUEST_INVENTORIES", 2)
    adv = Advisor(model, **PAPER, epsilon=0.8, min_support=5)
    own = adv.explainer((), 0)
    mine = [adv.explainer((f"v{i}",), 0, per_request=True) for i in range(3)]
    assert [k[0] for k in adv._request_keys] == [("v1",), ("v2",)] and len(adv._explainers) == 3
    assert adv.explainer(("v2",), 0, per_request=True) is mine[2] and adv.explainer((), 0) is own
    assert adv._request_keys[0][0] == ("v1",)


# --- plans, history and support --------------------------------------------------------------
def test_a_history_of_an_earlier_action_is_evidence_for_the_next():
    adv = Advisor(fit(two_action_spec()), **PAPER, epsilon=0.7, min_support=5)
    assert adv.current_action({"yOff": 0.0}, {"xOff": 0.0}) == 1
    assert adv.current_action({"xOff": 0.0}, {}) == 0
    with pytest.raises(QueryError, match=r"yOff \(action 1\), xOff \(action 0\)"):
        adv.current_action({"yOff": 0.0, "xOff": 0.0}, {})
    with pytest.raises(QueryError, match=r"history: yOff belong\(s\) to action 1 or later.*the plan is action 1"):
        adv.current_action({"dropOff": 0.01}, {"xOff": 0.0, "yOff": 0.0})
    # The first action's plan needs no history; the next action's needs the first's values.
    assert adv.advise({"xOff": 0.0}).action == 0
    with pytest.raises(QueryError, match="missing xOff"):
        adv.advise({"yOff": 0.0, "dropOff": 0.01})


def test_a_plan_in_a_cell_without_training_trials_has_no_p():
    import itertools

    from pipeline.causal.model import fit_model
    from pipeline.causal.params import LearnParams

    # 300 trials over 175 cells: some cells hold none.
    parents = ["xOff", "yOff", "dropOff"]
    m = fit_model(cube_frame(300, seed=4), CUBE, LearnParams(labels={"dropOff": "z"}, cv={"folds": 0},
                                                             required=[[p, "onTop"] for p in parents]))
    assert sorted(m.parents("onTop")) == sorted(parents)
    empty = [dict(zip(parents, c)) for c in itertools.product(*[m.states(p) for p in parents])
             if m.support("onTop", dict(zip(parents, c))) == 0]
    assert empty
    said = {True: 0, False: 0}
    for cell in empty[:6]:
        plan = {p: m.intervals[p].midpoint(m.states(p).index(s)) for p, s in cell.items()}
        a = Advisor(m, **PAPER, epsilon=0.6, min_support=3).advise(plan)
        assert a.support == 0 and a.p_success is None and a.correct
        head = (f"No support: no training trial has xOff = {cell['xOff']}, yOff = {cell['yOff']}, "
                f"dropOff = {cell['dropOff']}; P(onTop) is not estimated there.")
        if a.found:
            # The correction's words follow.
            assert a.sentence.startswith(head + " ") and len(a.sentence) > len(head) + 20 and a.support_advised >= 3
        else:
            assert a.sentence == head and a.changed == []
        said[a.found] += 1
    assert said[True] > 0
    # No fallback from a cell without trials (its P is a placeholder, not a rating to beat);
    # the same settings fall back from a supported plan.
    # (At least 5 trials: the best supported cell has P = 3/5, below epsilon.)
    unreachable = dict(rating="estimate", fallback_gain=0.0, epsilon=0.999, min_support=5)
    for cell in empty[:6]:
        plan = {p: m.intervals[p].midpoint(m.states(p).index(s)) for p, s in cell.items()}
        a = Advisor(m, **unreachable).advise(plan)
        assert a.correct and not a.fallback and a.changed == [] and a.advised == plan
    # A supported plan has its P and support.
    full = [dict(zip(parents, c)) for c in itertools.product(*[m.states(p) for p in parents])
            if m.support("onTop", dict(zip(parents, c))) > 0 and m.p_goal(do=dict(zip(parents, c))) < 0.5][0]
    plan = {p: m.intervals[p].midpoint(m.states(p).index(s)) for p, s in full.items()}
    b = Advisor(m, **PAPER, epsilon=0.6, min_support=3).advise(plan)
    assert b.p_success is not None and b.support > 0 and not b.sentence.startswith("No support")
    fb = Advisor(m, **unreachable).advise(plan)
    assert fb.fallback and fb.changed and fb.p_advised == pytest.approx(0.6)


def test_support_and_promise_need_every_parent(model):
    adv = Advisor(model, **PAPER)
    st = model.to_states(CENTRE)[0]
    assert adv._support(st) == model.support("onTop", st) > 100
    assert adv._support({"xOff": st["xOff"], "yOff": st["yOff"]}) is None
    assert promise_of(model, st) is None  # a CausalModel offers no p_interval

    class WithInterval:
        outcome = "onTop"

        def __init__(self, out):
            self.out, self.asked = out, []

        def parents(self, v):
            return ["xOff", "yOff"]

        def p_interval(self, states):
            self.asked.append(dict(states))
            return self.out

    w = WithInterval({"p": 0.7, "low": 0.6, "high": 0.8, "level": 0.8})
    assert promise_of(w, {"xOff": "x1", "yOff": "y2", "dropOff": "z1"}) == w.out
    assert w.asked == [{"xOff": "x1", "yOff": "y2"}]
    assert promise_of(w, {"xOff": "x1"}) is None and len(w.asked) == 1
    assert promise_of(WithInterval(None), {"xOff": "x1", "yOff": "y2"}) is None


def test_change_size_is_the_distance_of_each_changed_number(model):
    a = Advisor(model, **PAPER, epsilon=0.8, min_support=5).advise(BAD_X)
    assert a.changed == ["xOff"]
    assert change_size(a) == {"xOff": pytest.approx(0.025 - a.advised["xOff"])}
    fake = dataclasses.replace(a, changed=["xOff", "yOff", "colorUp", "dropOff"],
                               plan={**a.plan, "yOff": 0.01, "colorUp": "Red", "dropOff": math.inf},
                               advised={**a.advised, "yOff": 0.004, "colorUp": "Blue", "dropOff": 0.01})
    got = change_size(fake)
    assert set(got) == {"xOff", "yOff"} and got["yOff"] == pytest.approx(0.006)


def test_json_values_none_and_floats():
    assert values_from_json(CUBE, None, "plan") == {}
    assert values_from_json(CUBE, {"xOff": 0.0125, "colorUp": "red"}, "plan") == {"xOff": 0.0125, "colorUp": "Red"}
    with pytest.raises(QueryError, match=r"^history: 3 is not a variable name"):
        values_from_json(CUBE, {3: 0.0}, "history")
    with pytest.raises(QueryError, match=r'plan: xOff=\[1\] is not a number'):
        values_from_json(CUBE, {"xOff": [1]}, "plan")


def test_an_empty_plan_is_refused(model):
    with pytest.raises(QueryError, match="plan: no variables given"):
        Advisor(model, **PAPER).advise({})


def test_a_value_beyond_the_trained_range_is_flagged_and_read_as_the_end_interval(model):
    hi = model.intervals["xOff"].edges[-1]
    plan = {"xOff": hi + 0.002, "yOff": 0.0, "dropOff": 0.01}
    a = Advisor(model, **PAPER, epsilon=0.8, min_support=5).advise(plan)
    assert a.outside_range == ["xOff"] and a.intervals["xOff"] == model.states("xOff")[-1]
    assert Advisor(model, **PAPER, epsilon=0.8, min_support=5).advise(BAD_X).outside_range == []


def test_a_robust_model_is_rated_as_it_is(model):
    from pipeline.explain.robust import RobustModel, robust

    r = robust(model)
    assert Advisor(r).model_ is r
    assert isinstance(Advisor(model).model_, RobustModel) and Advisor(model, rating="estimate").model_ is model


def test_the_settings_are_the_only_positional_argument_after_the_model(model):
    # cache and the overrides are keywords: a third positional argument is refused.
    with pytest.raises(TypeError):
        Advisor(model, AdviseSettings(), False)
    assert Advisor(model, AdviseSettings(**PAPER), cache=False).cache is False


def test_a_fallback_search_is_per_request_only_with_a_requests_inventory(model):
    adv = Advisor(model, rating="estimate", fallback_gain=0.0, epsilon=0.99, min_support=5)
    a = adv.advise(BAD_X)
    assert a.fallback and a.changed == ["xOff"]
    # The settings' search and its fallback: neither is a request's.
    assert adv._request_keys == [] and len(adv._fallback_keys) == 1 and len(adv._explainers) == 2
    b = adv.advise(BAD_X, inventory={"variables": {"yOff": {"range": [-0.03, 0.03]}}})
    assert b.fallback and b.changed == ["xOff"]
    # A request's inventory: its search and its fallback are the request's (bounded).
    assert len(adv._request_keys) == 2 and len(adv._fallback_keys) == 2 and len(adv._explainers) == 4
    assert all(k[2] is not None for k in adv._request_keys)


def test_a_single_action_tasks_variables_are_all_of_action_zero(model):
    from pipeline.advise import action_of

    assert action_of(CUBE) == {v.name: 0 for v in CUBE.model_variables}
    assert Advisor(model, **PAPER, epsilon=0.8, min_support=5).advise(BAD_X).action == 0


def test_a_result_of_the_planned_action_is_not_asked_for():
    # dropOff measured after action 1 (a parent of the outcome): the plan of action 1 is
    # advised without it (marginalized), and refused with it.
    from pipeline.advise import results_of_actions

    spec = two_action_spec()
    measured = dataclasses.replace(spec.variable("dropOff"), sample={"measured": "after action 1"})
    spec2 = dataclasses.replace(spec, variables=tuple(measured if v.name == "dropOff" else v for v in spec.variables))
    adv = Advisor(fit(spec), **PAPER, epsilon=0.5, min_support=5)
    adv.results_ = results_of_actions(spec2)
    a = adv.advise({"yOff": 0.0}, history={"xOff": 0.0})
    assert a.action == 1 and a.intervals == {"yOff": "y3"} and not a.correct and 0.5 < a.p_success < 0.97
    with pytest.raises(QueryError, match="missing xOff"):
        adv.advise({"yOff": 0.0})


def test_the_settings_inventory_is_no_requests(model):
    inv = {"cube_stacking": {"variables": {"yOff": {"range": [-0.03, 0.03]}}}}
    adv = Advisor(model, AdviseSettings(**PAPER, epsilon=0.8, min_support=5, inventory=inv))
    assert adv.inventory_ is not None
    a = adv.advise(BAD_X)
    assert a.found and a.sentence.endswith("too far to the right of the lower cube.")
    # An empty inventory in a request limits nothing: the settings' search, no request's.
    assert adv.advise(BAD_X, inventory={}).to_json() == Advisor(model, **PAPER, epsilon=0.8, min_support=5).advise(
        BAD_X).to_json()
    assert adv._request_keys == [] and len(adv._explainers) == 2
