"""The three-cube tower: scene physics, not-attempted actions, temporal tiers, planted truth,
words across actions, and bad input (queries, sheets)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.causal.model import fit_model, knowledge_of, temporal_arcs
from pipeline.causal.params import LearnParams
from pipeline.errors import QueryError, SheetError
from pipeline.explain.query import check_complete, parse_assignments
from pipeline.explain.words import contrast_sentence
from pipeline.tasks import ABSENT, NOT_ATTEMPTED, load_task, sample_values, trial_rng
from tests.tower_planted import TOWER_TRUTH, tower_frame

TOWER = load_task("cube_tower")


@pytest.fixture(scope="module")
def sim():
    from pipeline.sim import Simulator, resolve_profile

    with Simulator(TOWER, resolve_profile("default", TOWER.name)) as s:
        yield s


def _values(**over):
    v = sample_values(TOWER, trial_rng(0, 0))
    for i in (1, 2, 3):
        v.update({f"xOff_{i}": 0.0, f"yOff_{i}": 0.0, f"dropOff_{i}": 0.005})
    v.update(over)
    return v


def test_a_centred_tower_stands_and_is_measured(sim):
    r = sim.run_trial(_values(), trial_rng(0, 1), record=True)
    assert r.outcome is True
    assert [r.values[f"onTop_{i}"] for i in (1, 2, 3)] == ["success"] * 3
    for i in (1, 2, 3):
        assert abs(r.values[f"towerX_{i}"]) < 0.01 and r.values[f"tilt_{i}"] < 0.1
    # The replay holds the base and the three cubes, the third ending 3.5 edges up.
    assert r.trajectory.bodies == ("cube_base", "cube_1", "cube_2", "cube_3")
    assert r.trajectory.positions[3, -1, 2] == pytest.approx(0.175, abs=0.005)


def test_an_action_after_a_failure_is_not_attempted(sim):
    # The first cube released 4 cm off centre falls: actions 2 and 3 are not attempted.
    r = sim.run_trial(_values(xOff_1=0.04), trial_rng(0, 2), record=False)
    assert r.outcome is False
    assert r.values["onTop_1"] == "failure"
    assert r.values["onTop_2"] == r.values["onTop_3"] == NOT_ATTEMPTED
    assert r.values["towerX_1"] is not None and abs(r.values["towerX_1"]) > 0.025
    for name in ("xOff_2", "yOff_2", "dropOff_2", "towerX_2", "xOff_3", "towerX_3", "tilt_3"):
        assert r.values[name] is None


def test_an_offset_first_cube_topples_a_later_stack_of_the_same_sign(sim):
    # Each cube 1.8 cm right of the one below: the first two stand alone, the third does not
    # (the centre of mass of the three cubes passes the base cube's edge).
    right = dict(xOff_1=0.018, xOff_2=0.0, xOff_3=0.018)
    r = sim.run_trial(_values(**right), trial_rng(0, 3), record=False)
    centred = sim.run_trial(_values(xOff_1=0.0, xOff_2=0.0, xOff_3=0.018), trial_rng(0, 3), record=False)
    assert centred.values["onTop_3"] == "success"
    assert r.values["onTop_1"] == "success" and r.values["onTop_3"] != "success"


def test_temporal_tiers_forbid_later_causes_and_gate_later_actions():
    required, forbidden = temporal_arcs(TOWER)
    forbidden = set(forbidden)
    assert ("towerX_2", "towerX_1") in forbidden and ("xOff_3", "xOff_1") in forbidden
    assert ("towerStands", "xOff_1") in forbidden
    # Action 2's randomized offset depends only on whether action 2 happens: the first
    # action's outcome (a model node, so its gate arc is required).
    assert ("towerX_1", "xOff_2") in forbidden and ("xOff_1", "xOff_2") in forbidden
    assert ("onTop_1", "xOff_2") not in forbidden
    assert ("towerX_2", "xOff_2") in forbidden
    # An action's outcome causes no setting of its own action; the state measured after the
    # action is its result, never its outcome's cause (the outcome decides where the cube rests).
    assert ("onTop_1", "xOff_1") in forbidden and ("towerX_1", "onTop_1") in forbidden
    assert ("onTop_1", "towerX_1") not in forbidden and ("towerX_2", "onTop_2") in forbidden
    assert ("towerX_1", "onTop_2") not in forbidden  # where the cube below rests may
    assert ("xOff_1", "towerX_2") not in forbidden and ("towerX_2", "towerStands") not in forbidden
    assert required == [("onTop_1", "xOff_2"), ("onTop_2", "xOff_3")]
    k = knowledge_of(TOWER, LearnParams())
    assert k.roots == ("xOff_1",) and k.sink == "towerStands"
    assert temporal_arcs(load_task("cube_stacking")) == ([], [])


def test_context_table_counts_only_the_rows_where_the_gate_succeeded():
    from pipeline.causal.counts import Marginals
    from pipeline.causal.model import context_table

    # Axes (a, b, gate): b has a third state (its `na`) seen only where the gate failed.
    t = np.zeros((2, 3, 2), dtype=np.int64)
    t[0, 0, 0], t[1, 1, 0], t[0, 1, 0] = 5, 7, 2
    t[1, 2, 1], t[0, 2, 1] = 11, 3
    table, kept = context_table(Marginals(t, ["a", "b", "gate"]), ["a", "b"], "gate", 0)
    assert kept == ["a", "b"] and table.tolist() == [[5, 2], [0, 7]]
    # A node constant in the context is dropped (summed out).
    table, kept = context_table(Marginals(t, ["a", "b", "gate"]), ["a", "b"], "gate", 1)
    assert kept == ["a"] and table.tolist() == [3, 11]


def test_planted_tower_graph_is_recovered_with_the_tiers():
    # The planted network has 5 nominal bins per continuous node.
    bins = {v: 5 for v in ("xOff_1", "xOff_2", "xOff_3", "towerX_1", "towerX_2")}
    m = fit_model(tower_frame(60_000, seed=3), TOWER, LearnParams(bins=bins, cv={"folds": 0}))
    assert set(m.edges) == TOWER_TRUTH
    # The overhang over the cube below decides: the second cube's outcome has its own offset
    # and where the first cube rests as parents, never where the second came to rest (a
    # result of the action: the outcome decides it).
    assert set(m.parents("onTop_2")) == {"onTop_1", "xOff_2", "towerX_1"}
    assert "onTop_2" in m.parents("towerX_2") and m.parents("onTop_1") == ["xOff_1"]
    assert m.states("xOff_2")[-1] == ABSENT and len(m.states("xOff_2")) == 6
    assert ABSENT not in m.states("xOff_1")
    # Nothing later points at anything earlier.
    assert all(TOWER.tier(a) <= TOWER.tier(b) for a, b in m.edges)


def test_sentences_name_the_failed_action():
    states = {f"xOff_{i}": ["x1", "x2", "x3", "x4", "x5"] for i in (1, 2, 3)}
    failure = {"xOff_1": "x4", "xOff_2": "x3", "xOff_3": "x3"}
    solution = {**failure, "xOff_1": "x3"}
    assert contrast_sentence(TOWER, states, failure, solution, ["xOff_1"]) == (
        "The third cube fell because the first cube was stacked too far to the right of the base cube."
    )
    # Action 3 not attempted (its values not given): the second cube fell.
    failure2 = {"xOff_1": "x3", "xOff_2": "x1"}
    assert contrast_sentence(TOWER, states, failure2, {**failure2, "xOff_2": "x2"}, ["xOff_2"]) == (
        "The second cube fell because the second cube was stacked too far to the left of the first cube."
    )


def test_query_with_action_3_but_not_action_1_says_what_is_missing():
    values = parse_assignments(TOWER, ["xOff_3=0.01", "xOff_2=0"])
    with pytest.raises(QueryError, match=r"action 3 are given \(xOff_3\).*missing xOff_1"):
        check_complete(TOWER, values, ["xOff_3", "towerX_2"])
    ok = parse_assignments(TOWER, ["xOff_1=0.01", "xOff_2=0", "xOff_3=0.01", "onTop_1=success", "onTop_2=success"])
    check_complete(TOWER, ok, ["xOff_3", "towerX_2"])  # measured parents are inferred


def test_sheet_with_action_3_values_after_action_2_failed_is_refused(tmp_path):
    from pipeline.ingest import parse_sheet

    cols = ["trial_id", "task", "robot", "operator", "timestamp", "xOff_1", "xOff_2", "xOff_3",
            "onTop_1", "onTop_2", "onTop_3", "towerStands"]
    rows = [
        ["t1", "cube_tower", "tiago", "op", "2027-01-01T00:00:00Z", "0.01", "0.0", "", "success", "failure", "not_attempted", "false"],
        ["t2", "cube_tower", "tiago", "op", "2027-01-01T00:01:00Z", "0.01", "0.0", "0.01", "success", "failure", "success", "false"],
    ]
    sheet = tmp_path / "tiago.csv"
    sheet.write_text("\n".join(",".join(r) for r in [cols, *rows]) + "\n")
    with pytest.raises(SheetError) as e:
        parse_sheet(sheet)
    text = str(e.value)
    assert "line 3" in text and "xOff_3" in text and "onTop_3" in text and "action 2 did not succeed" in text
    assert "line 2" not in text


def test_tower_trials_are_deterministic(sim):
    v = sample_values(TOWER, trial_rng(7, 11))
    a = sim.run_trial(v, trial_rng(7, 11), record=False)
    b = sim.run_trial(v, trial_rng(7, 11), record=False)
    assert a.values == b.values and a.steps == b.steps
    assert not any(isinstance(x, float) and math.isnan(x) for x in a.values.values())
    assert np.isfinite(a.sim_seconds)


def test_tower_stage_mcap_determinism_resume_and_ray(tmp_path, monkeypatch):
    """The simulate stage on the tower: the same trial messages whatever the workers, chunk
    size or executor (Ray, last: it needs a local Ray to start), and a resumed run ends with
    exactly the same trials."""
    from pipeline import schema
    from pipeline.cli.simulate import provenance
    from pipeline.recording.reader import read_recording
    from pipeline.simulate import make_plan, run_simulation

    def trials(folder):
        out = {}
        for path in sorted(folder.glob(schema.CHUNK_GLOB)):
            for t in read_recording(path).trials:
                out[t["trial_id"]] = {k: v for k, v in t.items() if k not in ("t_start_ns", "t_end_ns")}
        return out

    prov = provenance()
    run_simulation(make_plan("cube_tower", 8, seed=2, chunk_size=3, trajectories="all"), tmp_path / "a", prov, workers=1)
    run_simulation(make_plan("cube_tower", 8, seed=2, chunk_size=4, trajectories="all"), tmp_path / "b", prov, workers=2)
    a, b = trials(tmp_path / "a"), trials(tmp_path / "b")
    assert a == b and len(a) == 8
    # Null (not attempted) values survive the MCAP round trip; every onTop_i is a state.
    assert all(t["onTop_3"] in ("success", "failure", "not_attempted") for t in a.values())
    stopped = [t for t in a.values() if t["onTop_2"] == "not_attempted"]
    assert all(t["xOff_2"] is None and t["xOff_3"] is None for t in stopped)
    # Resume: a removed chunk is simulated again, the others are kept.
    (tmp_path / "a" / schema.chunk_name(1)).unlink()
    summary = run_simulation(make_plan("cube_tower", 8, seed=2, chunk_size=3, trajectories="all"), tmp_path / "a", prov, workers=1)
    assert (summary.chunks_resumed, summary.simulated) == (2, 3) and trials(tmp_path / "a") == a
    ray = pytest.importorskip("ray")
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    run_simulation(make_plan("cube_tower", 8, seed=2, chunk_size=4, trajectories="all"), tmp_path / "r", prov,
                   executor="ray", workers=2)
    assert not ray.is_initialized() and trials(tmp_path / "r") == a
