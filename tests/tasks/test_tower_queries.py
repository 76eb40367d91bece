"""Tower queries mean what they say: a later action's values need the earlier outcomes as
explicit history, an impossible history is an error naming it, a cell without training
trials answers "no support", and the whole plan's chance never exceeds its first action's."""

from __future__ import annotations

import itertools

import pytest

from pipeline.advise import Advisor
from pipeline.causal.model import fit_model
from pipeline.errors import QueryError
from pipeline.explain.actions import action_model, p_sequence
from pipeline.explain.query import check_complete, check_history, parse_assignments
from pipeline.tasks import load_task
from tests.tower_planted import tower_frame

TOWER = load_task("cube_tower")


@pytest.fixture(scope="module")
def model():
    return fit_model(tower_frame(20000, seed=5), TOWER)


def test_later_values_without_history_name_the_missing_outcomes():
    v = parse_assignments(TOWER, ["xOff_1=0.024", "xOff_2=0", "xOff_3=0"])
    with pytest.raises(QueryError, match=r"give onTop_1=success onTop_2=success \(missing history: onTop_1, onTop_2\)"):
        check_complete(TOWER, v, ["xOff_3"])
    # Only the outcomes before the latest action given are needed.
    with pytest.raises(QueryError, match=r"missing history: onTop_1\)"):
        check_history(TOWER, parse_assignments(TOWER, ["xOff_1=0.01", "xOff_2=0"]))
    check_history(TOWER, parse_assignments(TOWER, ["xOff_1=0.01", "xOff_2=0", "onTop_1=success"]))
    check_history(TOWER, parse_assignments(TOWER, ["xOff_1=0.01"]))


def test_an_impossible_history_is_an_error_naming_it():
    for items, bad in [(["xOff_1=0", "xOff_2=0", "xOff_3=0", "onTop_1=success", "onTop_2=failure"], "onTop_2=failure"),
                       (["xOff_1=0", "xOff_2=0", "onTop_1=failure"], "onTop_1=failure"),
                       (["xOff_1=0", "onTop_1=failure", "onTop_2=success"], "onTop_1=failure"),
                       (["xOff_1=0", "xOff_2=0", "onTop_1=not_attempted"], "onTop_1=not_attempted")]:
        with pytest.raises(QueryError, match=f"impossible history: {bad}"):
            check_history(TOWER, parse_assignments(TOWER, items))


def test_the_advisor_refuses_an_action_after_a_failed_one(model):
    adv = Advisor(model, epsilon=0.9, min_support=5)
    hist = {"xOff_1": 0.0, "onTop_1": "success", "towerX_1": 0.0, "xOff_2": 0.0, "onTop_2": "failure", "towerX_2": 0.0}
    with pytest.raises(QueryError, match="impossible history: onTop_2=failure"):
        adv.advise({"xOff_3": 0.0}, hist)
    with pytest.raises(QueryError, match="missing history: onTop_1"):
        adv.advise({"xOff_2": 0.0}, {"xOff_1": 0.0, "towerX_1": 0.0})
    a = adv.advise({"xOff_2": 0.0}, {"xOff_1": 0.0, "towerX_1": 0.0, "onTop_1": "success"})
    assert a.p_success is not None and 0 < a.p_success < 1


def test_the_whole_plan_never_exceeds_its_first_action(model):
    cache: dict = {}
    first = action_model(model, 1, cache)
    labels = [model.states(f"xOff_{i}")[:-1] for i in (1, 2, 3)]  # the intervals, not na
    checked = 0
    for x1, x2, x3 in itertools.product(*labels):
        seq = dict(p_sequence(model, {"xOff_1": x1, "xOff_2": x2, "xOff_3": x3}, cache))
        p1 = first.p_goal({"xOff_1": x1})
        assert seq["onTop_1"] == pytest.approx(p1)
        assert seq["all"] <= p1 + 1e-12
        assert seq["all"] == pytest.approx(seq["onTop_1"] * seq["onTop_2"] * seq["towerStands"])
        # Each later factor is conditioned on the earlier successes, given explicitly.
        p2 = action_model(model, 2, cache).p_goal({"xOff_1": x1, "xOff_2": x2, "onTop_1": "success"})
        assert seq["onTop_2"] == pytest.approx(p2)
        checked += 1
    assert checked == len(labels[0]) * len(labels[1]) * len(labels[2])
    # Measured states given with the plan do not enter its chance (the plan is what is set).
    assert dict(p_sequence(model, {"xOff_1": labels[0][0], "towerX_1": model.states("towerX_1")[2]})) == dict(
        p_sequence(model, {"xOff_1": labels[0][0]}))


def test_a_cell_without_training_trials_answers_no_support():
    # Training trials without a third cube placed far left on a tower leaning left: that cell
    # of the third action's parents is never seen.
    df = tower_frame(20000, seed=2)
    small = fit_model(df[~((df["xOff_3"] < -0.015) & (df["towerX_2"] < -0.025))], TOWER)
    adv = Advisor(small, epsilon=0.9, min_support=5)
    view = adv.model_for(3)
    parents = view.parents(view.outcome)
    assert set(parents) >= {"onTop_2", "xOff_3"}
    measured = [p for p in parents if p not in ("onTop_2", "xOff_3")]
    found = None
    for cfg in itertools.product(*[small.states(p)[:-1] for p in [*measured, "xOff_3"]]):
        config = {**dict(zip([*measured, "xOff_3"], cfg)), "onTop_2": "success"}
        if view.support(view.outcome, config) == 0:
            found = config
            break
    assert found is not None
    mid = {p: small.intervals[p].midpoint(small.states(p).index(s)) for p, s in found.items() if p in small.intervals}
    hist = {"xOff_1": 0.0, "onTop_1": "success", "xOff_2": 0.0, "onTop_2": "success",
            **{p: mid[p] for p in measured}}
    a = adv.advise({"xOff_3": mid["xOff_3"]}, hist)
    assert a.support == 0 and a.p_success is None and a.sentence.startswith("No support: no training trial has")
    # A supported cell answers a probability.
    ok = adv.advise({"xOff_3": 0.0}, {**hist, **{p: 0.0 for p in measured}})
    assert ok.support > 0 and ok.p_success is not None


# --- words: the past for explanations, the plan for advice, from the same spec words ------------


def test_plan_and_past_sentences_come_from_the_spec_words():
    import dataclasses

    from pipeline.explain.words import contrast_sentence, plan_sentence, plan_success_sentence

    order = {"xOff_1": ["x1", "x2", "x3", "x4", "x5", "x6", "x7"]}
    past = contrast_sentence(TOWER, order, {"xOff_1": "x7", "onTop_1": "failure"}, {"xOff_1": "x5"}, ["xOff_1"])
    assert past == "The first cube fell because the first cube was stacked too far to the right of the base cube."
    plan = plan_sentence(TOWER, order, {"xOff_1": "x7"}, {"xOff_1": "x5"}, ["xOff_1"], {"xOff_1": 0.0123}, 1, 0.25)
    assert plan == "Place the first cube 1.2 cm further to the left: as planned, the first cube would fall with P = 0.75."
    # The correction's direction is the move from plan to advice (up: further to the right).
    up = plan_sentence(TOWER, order, {"xOff_1": "x2"}, {"xOff_1": "x3"}, ["xOff_1"], {"xOff_1": 0.004}, 1)
    assert up == "Place the first cube 0.4 cm further to the right: as planned, the first cube would fall."
    assert plan_success_sentence(TOWER, 0.97, 0.95, 3) == "Go ahead as planned: the third cube would stay on top (P = 0.970 > 0.95)."
    # The words are the spec's: other plan words, another sentence; none, no plan sentence.
    var = TOWER.variable("xOff_1")
    other = dataclasses.replace(var, words=dataclasses.replace(var.words, plan=dataclasses.replace(
        var.words.plan, subject="Put cube one", down="more to the left")))
    spec2 = dataclasses.replace(TOWER, variables=tuple(other if v.name == "xOff_1" else v for v in TOWER.variables))
    assert plan_sentence(spec2, order, {"xOff_1": "x7"}, {"xOff_1": "x5"}, ["xOff_1"], {}, 1).startswith(
        "Put cube one more to the left:")
    bare = dataclasses.replace(var, words=dataclasses.replace(var.words, plan=None))
    spec3 = dataclasses.replace(TOWER, variables=tuple(bare if v.name == "xOff_1" else v for v in TOWER.variables))
    assert plan_sentence(spec3, order, {"xOff_1": "x7"}, {"xOff_1": "x5"}, ["xOff_1"], {}, 1) is None


def test_the_advisor_speaks_of_the_plan(model):
    adv = Advisor(model, epsilon=0.9, min_support=5, margin=0.5)
    far = model.intervals["xOff_1"].edges[-1] - 1e-4
    a = adv.advise({"xOff_1": far})
    assert a.correct and a.found and a.changed == ["xOff_1"]
    size = abs(a.advised["xOff_1"] - far) * 100
    assert a.sentence == (f"Place the first cube {size:.1f} cm further to the left: as planned, the first cube "
                          f"would fall with P = {1 - a.p_success:.2f}.")
    assert " was " not in a.sentence and "fell" not in a.sentence
    ok = adv.advise({"xOff_1": 0.0})
    if not ok.correct:
        assert ok.sentence.startswith("Go ahead as planned: the first cube would stay on top")


def test_an_explanation_blaming_an_earlier_cube_counts_on_it_staying(model):
    # Explaining the second cube's failure by a change of the first cube's offset: P is that
    # of the first cube staying AND the second (the first action's outcome is released, not
    # held as the evidence "success" it was in the failed trial).
    from pipeline.explain.search import Explainer, SearchSettings

    v1, v2 = action_model(model, 1), action_model(model, 2)
    ex = Explainer(v2, SearchSettings(epsilon=0.9, min_support=5))
    labels = model.states("xOff_1")
    start = {"xOff_1": labels[3], "onTop_1": "success", "towerX_1": model.states("towerX_1")[2], "xOff_2": labels[5]}
    start = {k: s for k, s in start.items() if k in ex.relevant}
    for far in (labels[0], labels[6]):
        p, _ = ex.query(start, {**start, "xOff_1": far})
        p1 = v1.p_goal({}, {"xOff_1": far})
        p2_given = v2.p_goal({"xOff_2": labels[5], "onTop_1": "success"}, {"xOff_1": far})
        assert p == pytest.approx(p1 * p2_given, abs=1e-9)
        assert p <= p1 + 1e-12 and p < p2_given  # a first cube that falls there costs the second


def test_each_action_is_searched_by_its_own_explainer(model):
    adv = Advisor(model, epsilon=0.9, min_support=5)
    assert adv.per_action_
    ex = {k: adv.explainer((), k) for k in (1, 2, 3)}
    outcomes = [ex[k].model.outcome for k in (1, 2, 3)]
    assert len(set(outcomes)) == 3 and outcomes == [adv.model_for(k).outcome for k in (1, 2, 3)]
    assert adv.explainer((), 2) is ex[2] and len(adv._explainers) == 3
