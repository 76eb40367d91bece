"""The tower's science on real data: per-action outcome nodes learned per action context from
real pybullet trials, explanations across actions, and the Advisor rating each action by its
own outcome (prevent episodes on real physics)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from pipeline.causal.model import fit_model
from pipeline.causal.params import LearnParams
from pipeline.explain.actions import action_counts, action_target, failed_action, up_to_action
from pipeline.tasks import load_task
from tests.tower_planted import tower_frame

TOWER = load_task("cube_tower")
BINS = {"xOff_1": 7, "xOff_2": 7, "xOff_3": 7, "towerX_1": 5, "towerX_2": 5}


@pytest.fixture(scope="module")
def planted():
    bins = {v: 5 for v in BINS}
    return fit_model(tower_frame(30_000, seed=1), TOWER, LearnParams(bins=bins, cv={"folds": 0}))


@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    """3,000 tower trials of real pybullet physics (default profile, seed 0, two workers),
    written as MCAP and tabulated as the stages do, and the model learned from them."""
    from pipeline import schema
    from pipeline.cli.simulate import provenance
    from pipeline.simulate import make_plan, run_simulation
    from pipeline.tables import ParquetSink, find_recordings, tabulate

    tmp = tmp_path_factory.mktemp("tower_sim")
    run_simulation(make_plan("cube_tower", 3000, seed=0, chunk_size=750, trajectories="none"), tmp / "sim",
                   provenance(), workers=2)
    sink = ParquetSink(tmp / schema.TRIALS_FILE, tmp / schema.TRAJECTORIES_FILE)
    try:
        tabulate(find_recordings([tmp / "sim"]), sink)
    finally:
        sink.close()
    df = pd.read_parquet(tmp / schema.TRIALS_FILE)
    return df, fit_model(df, TOWER, LearnParams(bins=BINS, cv={"folds": 0}))


# -- the model read with an action's own outcome -------------------------------------------
def test_an_action_view_gives_the_action_outcome_by_hand(planted):
    m = planted
    v = m.for_outcome("onTop_1", ("success",))
    assert v.outcome == "onTop_1" and v.goal_states == ["success"] and m.outcome == "towerStands"
    # P(onTop_1 = success | do(xOff_1 = x)) is its CPT (the planted onTop_1 depends on the
    # first cube's offset over the base cube); where the cube came to rest is its child.
    t1, o1 = m.cpt("towerX_1"), m.cpt("onTop_1")
    assert set(t1.parents) == {"xOff_1", "onTop_1"} and o1.parents == ("xOff_1",)
    ok = m.states("onTop_1").index("success")
    for i, x in enumerate(m.states("xOff_1")):
        assert v.p_goal({}, {"xOff_1": x}) == pytest.approx(float(o1.table[ok, i]), abs=1e-12)
    # Evidence on the later node (where the cube lies) reads backwards by Bayes' rule:
    # P(ok | t1) = sum_x P(x) P(ok | x) P(t1 | x, ok) / sum_x,o P(x) P(o | x) P(t1 | x, o).
    px = m.cpt("xOff_1").table
    def p_t(x, o):  # P(towerX_1 = t1 | xOff_1 = x, onTop_1 = o), parents in the CPT's order
        cfg = {"xOff_1": x, "onTop_1": o}
        return t1.table[(0, *[cfg[p] for p in t1.parents])]
    num = sum(px[x] * o1.table[ok, x] * p_t(x, ok) for x in range(len(m.states("xOff_1"))))
    den = sum(px[x] * o1.table[o, x] * p_t(x, o) for x in range(len(m.states("xOff_1")))
              for o in range(len(m.states("onTop_1"))))
    assert v.p_goal({"towerX_1": "t1"}, {}) == pytest.approx(float(num / den), abs=1e-12)
    # The task's own outcome is unchanged by the view.
    assert m.p_goal({}, {"xOff_1": "x3"}) == pytest.approx(m.for_outcome("towerStands", ("True",)).p_goal({}, {"xOff_1": "x3"}))
    with pytest.raises(Exception, match="not saved"):
        v.save("/nonexistent/never")


def test_failed_action_and_the_values_it_is_explained_with():
    row = {"xOff_1": 0.01, "onTop_1": "success", "towerX_1": 0.01, "xOff_2": 0.0, "onTop_2": "success",
           "towerX_2": 0.02, "xOff_3": 0.0, "onTop_3": "failure", "towerStands": False}
    assert failed_action(TOWER, row) == 3
    assert failed_action(TOWER, {**row, "onTop_2": "failure", "onTop_3": "not_attempted"}) == 2
    assert failed_action(TOWER, {**row, "onTop_3": "success"}) is None
    # Where the second cube came to rest is the failure's result, not evidence about its cause.
    assert set(up_to_action(TOWER, row, 2, "onTop_2")) == {"xOff_1", "onTop_1", "towerX_1", "xOff_2"}


def test_action_counts_hand_worked():
    recs = [
        {"intervals": {"xOff_1": "x1", "towerX_1": "t1"}, "found": True, "changed": ["xOff_1"]},
        {"intervals": {"xOff_1": "x4", "onTop_1": "success", "xOff_2": "x1"}, "found": True, "changed": ["xOff_1"]},
        {"intervals": {"xOff_1": "x4", "onTop_1": "success", "xOff_2": "x1"}, "found": False, "changed": []},
        {"intervals": {"xOff_1": "x4", "xOff_2": "x4", "xOff_3": "x7"}, "found": True, "changed": ["xOff_3"]},
    ]
    c = action_counts(TOWER, recs)
    assert c["failures_by_action"] == {"1": 1, "2": 2, "3": 1}
    assert c["explained_by_action"] == {"1": 1, "2": 1, "3": 1}
    assert c["explained_by_an_earlier_action"] == 1


def test_action_targets(planted):
    assert action_target(planted, 1) == ("onTop_1", ("success",))
    assert action_target(planted, 3) == ("towerStands", ("True",))  # onTop_3 is not a node


# -- learned from real simulated trials -------------------------------------------------------
@pytest.mark.slow
def test_learned_from_simulation_action_1_reaches_the_outcome_through_the_tower(simulated):
    df, m = simulated
    assert len(df) == 3000
    edges = set(m.edges)
    # The timely-shifted path through the measured tower, not only through the gates.
    assert {("xOff_1", "towerX_1"), ("towerX_1", "towerX_2"), ("towerX_2", "towerStands")} <= edges
    # The gates are known from the spec; nothing later causes anything earlier.
    assert {("onTop_1", "xOff_2"), ("onTop_1", "onTop_2"), ("onTop_2", "xOff_3"), ("onTop_2", "towerStands")} <= edges
    assert m.arc_origin[("onTop_1", "onTop_2")] == "gate"
    assert all(TOWER.tier(a) <= TOWER.tier(b) for a, b in edges)
    assert m.parents("xOff_2") == ["onTop_1"] and m.parents("xOff_1") == []
    # The physics' causes of each outcome: its own offset over the cube below (the overhang)
    # and where that cube rests; never where the cube itself came to rest (that follows from
    # whether it fell).
    assert {"xOff_1"} <= set(m.parents("onTop_1")) and "towerX_1" not in m.parents("onTop_1")
    assert {"xOff_2", "towerX_1"} <= set(m.parents("onTop_2")) and "towerX_2" not in m.parents("onTop_2")
    assert {"xOff_3", "towerX_2"} <= set(m.parents("towerStands"))


@pytest.mark.slow
def test_the_third_cube_fell_because_of_the_first(simulated):
    from pipeline.explain.batch import explain_failures
    from pipeline.explain.search import Explainer, SearchSettings

    df, m = simulated
    # Constructed: the first two cubes stacked right of the one below, both stayed; the tower
    # leans right and the third cube, centred on the second, fell.
    row = {"trial_id": "c1", "source": "sim", "robot": None, "xOff_1": 0.009, "onTop_1": "success",
           "towerX_1": 0.012, "xOff_2": 0.018, "onTop_2": "success", "towerX_2": 0.034, "xOff_3": 0.0,
           "onTop_3": "failure", "towerStands": False}
    ex = Explainer(m, SearchSettings(epsilon=0.8, min_support=20, priority=("xOff_1", "xOff_2", "xOff_3")))
    (rec,) = list(explain_failures(ex, pd.DataFrame([row]), trees="none"))
    # Moving the first cube alone would have to count on it staying on top where it is moved
    # (P is of both cubes below staying and the third): the second cube's offset goes too.
    assert rec["sentence"] == ("The third cube fell because the first cube was stacked too far to the right of the "
                               "base cube. The second cube was stacked too far to the right of the first cube.")
    assert rec["changed"] == ["xOff_1", "xOff_2"] and rec["p_solution"] > 0.8 > rec["p_now"]
    # Every failed action of the simulated trials is explained by its own outcome: most are.
    failed = df[~df.towerStands.astype(bool)].head(600)
    recs = list(explain_failures(ex, failed, trees="none"))
    counts = action_counts(TOWER, recs)
    assert sum(counts["failures_by_action"].values()) == len(failed)
    assert sum(r["found"] for r in recs) >= 0.9 * len(failed)
    assert counts["explained_by_action"]["1"] >= 0.9 * counts["failures_by_action"]["1"] > 0


@pytest.mark.slow
def test_the_advisor_rates_each_action_by_its_own_outcome_and_prevents_on_real_physics(simulated):
    from pipeline.advise import Advisor
    from pipeline.prevent import plan_of, run_episode
    from pipeline.sim import Simulator, resolve_profile
    from pipeline.sim.simulator import load_scene_module

    _, m = simulated
    adv = Advisor(m, epsilon=0.95, min_support=20, margin=0.5)
    a = adv.advise({"xOff_1": 0.027})
    view = m.for_outcome("onTop_1", ("success",))
    p_model = view.p_goal({}, {"xOff_1": m.to_states({"xOff_1": 0.027})[0]["xOff_1"]})
    # Rated by the bound (the default): the promise's point is the model's P, the rating below it.
    assert a.plan_promise["p"] == pytest.approx(p_model) and a.p_success <= p_model
    # Rated with its neighbours, the correction goes deep inside the region that succeeds: the
    # centre's interval (within 1.5 cm of the axis), not the first interval right of it.
    assert a.correct and a.found and a.changed == ["xOff_1"] and abs(a.advised["xOff_1"]) < 0.015 and a.p_advised > 0.95
    # Episodes whose first cube was planned far off centre (it falls): advised, it stays, the
    # later actions happen with the episode's own draws, and the tower mostly stands.
    ks = [k for k in range(400) if abs(plan_of(TOWER, 1000, k)[0]["xOff_1"]) > 0.026][:6]
    assert len(ks) == 6
    scene = load_scene_module(TOWER.scene)
    with Simulator(TOWER, resolve_profile("default", TOWER.name)) as sim:
        eps = [run_episode(sim, adv, k, 1000, scene) for k in ks]
    assert not any(e.success_planned for e in eps)
    assert all("xOff_1" in e.changed and e.realizable for e in eps)
    assert sum(e.success_advised for e in eps) >= 5


def test_a_plan_rated_above_epsilon_reads_as_its_own_action(planted):
    from pipeline.explain.words import success_sentence

    assert success_sentence(TOWER, 0.97, 0.95, "onTop_1") == "Nothing to correct: P(the first cube stayed on top) = 0.970 > 0.95."
    assert success_sentence(TOWER, 0.9, 0.8) == "Nothing to correct: P(the tower of three cubes stood) = 0.900 > 0.8."
    from pipeline.advise import Advisor

    a = Advisor(planted, epsilon=0.5, min_support=1, margin=0.5).advise({"xOff_1": 0.0})
    # Before acting, the words are of the plan (the spec's `plan` words), not the past.
    assert not a.correct and a.sentence == f"Go ahead as planned: the first cube would stay on top (P = {a.p_success:.3f} > 0.5)."
