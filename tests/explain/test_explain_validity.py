"""Explanation validity: an explanation's change applied to its trial and re-simulated with
the same random numbers (real pybullet), counted by hand."""

from __future__ import annotations

import pytest

from pipeline.causal.discretize import Intervals
from pipeline.causal.model import fit_model
from pipeline.explain import validity as V
from pipeline.sim import Simulator, resolve_profile
from pipeline.sim.simulator import load_scene_module
from pipeline.tasks import load_task, sample_values, trial_rng
from tests.tower_planted import tower_frame

TOWER = load_task("cube_tower")


@pytest.fixture(scope="module")
def model():
    return fit_model(tower_frame(20000, seed=1), TOWER)


# Hand-made intervals of the offsets (metres): the middle one centred, the last one's
# midpoint 3.5 cm, past the edge of the 5 cm cube below.
EDGES = (-0.04, -0.01, 0.01, 0.03, 0.04)
INTERVALS = {f"xOff_{i}": Intervals(f"xOff_{i}", EDGES, ("a", "mid", "b", "far")) for i in (1, 2, 3)}


def _case(k, action, solution, changed, **values):
    drawn = sample_values(TOWER, trial_rng(9, k))
    drawn.update({f"yOff_{i}": 0.0 for i in (1, 2, 3)})
    drawn.update({f"dropOff_{i}": 0.005 for i in (1, 2, 3)})
    drawn.update({"xOff_1": 0.0, "xOff_2": 0.0, "xOff_3": 0.0}, **values)
    return V.Case(f"t-{k}", action, 9, k, drawn, solution, tuple(changed))


def test_rerun_counts_the_failed_action_and_the_blamed_earlier_one():
    mid, far = "mid", "far"
    cases = [
        # The first cube past the edge, moved to the middle: it stays.
        _case(0, 1, {"xOff_1": mid}, ["xOff_1"], xOff_1=0.028),
        # Moved to the far interval instead: it falls again.
        _case(1, 1, {"xOff_1": far}, ["xOff_1"], xOff_1=0.028),
        # The second cube past the edge of the first, centred: it stays.
        _case(2, 2, {"xOff_2": mid}, ["xOff_2"], xOff_2=0.028),
        # Blamed on the first cube, moved far right: the first cube falls (so the second is
        # not even attempted): neither the failed action nor the blamed one succeeds.
        _case(3, 2, {"xOff_1": far, "xOff_2": mid}, ["xOff_1", "xOff_2"], xOff_2=0.028),
    ]
    scene = load_scene_module(TOWER.scene)
    with Simulator(TOWER, resolve_profile("default", TOWER.name)) as sim:
        runs = [V.rerun(sim, TOWER, INTERVALS, c, scene) for c in cases]
        again = [V.rerun(sim, TOWER, INTERVALS, c, scene) for c in cases]
    assert [r.success for r in runs] == [True, False, True, False]
    assert [r.earlier_stayed for r in runs] == [None, None, None, False]
    assert runs == again  # the same random numbers, the same outcomes
    fig = V.validity_figures(TOWER, runs, {1: 10, 2: 5})
    assert (fig["sampled"], fig["succeed"], fig["share"]) == (4, 2, 0.5)
    assert fig["explained"] == 15
    assert fig["by_action"]["1"]["share"] == 0.5 and fig["by_action"]["2"]["share"] == 0.5
    assert fig["by_action"]["3"]["sampled"] == 0 and fig["by_action"]["3"]["share"] is None
    assert (fig["blame_earlier"], fig["earlier_stayed"], fig["earlier_stayed_share"]) == (1, 0, 0.0)


def test_blamed_and_failed_actions():
    case = _case(0, 3, {}, ["xOff_1", "xOff_3"])
    assert V.blamed_actions(TOWER, case) == [1]
    assert V.failed_action_of(TOWER, {"intervals": {"xOff_1": "x4", "onTop_1": "success", "xOff_2": "x1"}}) == 2
    assert V.action_succeeded(TOWER, {"onTop_2": "failure"}, False, 2) is False
    assert V.action_succeeded(TOWER, {"onTop_1": "success"}, False, 1) is True
    # The last action's outcome falls back to the task's when its own is not recorded.
    assert V.action_succeeded(TOWER, {}, True, 3) is True


def test_fresh_plans_in_another_physics_are_explained_and_rerun(model):
    from pipeline.explain.search import SearchSettings

    settings = SearchSettings(epsilon=0.8, min_support=5, priority=("xOff_1", "xOff_2", "xOff_3"))
    import pandas as pd

    empty = pd.DataFrame(columns=["trial_id", "source", "towerStands"])
    a = V.measure_validity(model, settings, empty, [], 3, 10, 4, ["reality-gap"])
    b = V.measure_validity(model, settings, empty, [], 3, 10, 4, ["reality-gap"])
    assert a == b
    v = a["profiles"]["reality-gap"]
    assert 0 < v["failures"] <= 10
    assert v["sampled"] == sum(e["sampled"] for e in v["by_action"].values()) <= min(v["explained"], 9)
    assert all(e["sampled"] <= min(3, e["explained"]) for e in v["by_action"].values())
    assert v["succeed"] == sum(e["succeed"] for e in v["by_action"].values())
