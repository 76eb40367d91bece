"""Review of the tower (a multi-action task): per-action markers on the timeline and the ghost
of the corrected action, on real pybullet trials and a real .rrd read back."""

from __future__ import annotations

import os
import subprocess

import numpy as np
import pandas as pd
import pytest

os.environ.setdefault("RERUN_ANALYTICS", "0")

from review_helpers import column, read_rrd  # noqa: E402 (tests/review/review_helpers.py)

from pipeline.causal.discretize import make_intervals  # noqa: E402
from pipeline.cli import main as whyfail  # noqa: E402
from pipeline.review.content import build_review, release_index  # noqa: E402
from pipeline.review.log import save_review, trial_root  # noqa: E402
from pipeline.review.replay import with_replays  # noqa: E402
from pipeline.review.viewer import rerun_executable  # noqa: E402
from pipeline.tasks import ACTION_SUCCESS, load_task  # noqa: E402

TOWER = load_task("cube_tower")
EDGES = np.array([-0.03, -0.01, 0.01, 0.03])  # x1 x2 x3 (m)


@pytest.fixture(scope="module")
def tower_trials(tmp_path_factory):
    """Real tower trials: simulated in pybullet, recorded to MCAP, tabulated to Parquet."""
    root = tmp_path_factory.mktemp("tower")
    assert whyfail(["simulate", "cube_tower", "--trials", "60", "--out", str(root / "rec"), "--workers", "1",
                    "--chunk-size", "60", "--trajectories", "none"]) == 0
    assert whyfail(["tabulate", str(root / "rec"), "--out", str(root / "data")]) == 0
    return root, pd.read_parquet(root / "data" / "trials.parquet")


def _intervals():
    return {f"xOff_{i}": make_intervals(f"xOff_{i}", EDGES, "x") for i in (1, 2, 3)}


def _record(row: dict, changed: str, to: str) -> dict:
    """An explanation record whose solution moves `changed` to interval `to` (the search's
    record fields; the review reads these)."""
    ivs = _intervals()
    start = {}
    for v, iv in ivs.items():
        x = row.get(v)
        start[v] = iv.labels[iv.index(x)[0]] if x is not None and x == x else "na"
    sol = {**start, changed: to}
    return {
        "trial_id": row["trial_id"], "task": TOWER.name, "source": "sim", "values": {}, "intervals": start,
        "outside_range": [], "p_now": 0.1, "found": True, "solution_intervals": sol, "p_solution": 0.9,
        "changed": [changed], "sentence": "The tower fell because of an earlier cube.", "other_solutions": [],
        "best_p": 0.9, "nodes_expanded": 1, "search_ms": 0.1,
        "tree": [{"id": 0, "parent": None, "intervals": start, "changed_var": None, "p": 0.1, "supported": True, "solution": False},
                 {"id": 1, "parent": 0, "intervals": sol, "changed_var": changed, "p": 0.9, "supported": True, "solution": True}],
    }


def _pick(trials: pd.DataFrame, stood: list[str]) -> dict:
    """The first trial whose action outcomes start with `stood` (e.g. success, success, failure)."""
    for r in trials.to_dict("records"):
        if [r[f"onTop_{i}"] for i in range(1, len(stood) + 1)] == stood:
            return r
    pytest.skip(f"no simulated tower trial with actions {stood}")


@pytest.fixture(scope="module")
def tower_review(tower_trials, tmp_path_factory):
    """The review of two failed towers: one whose third cube fell, explained by correcting the
    first action; one whose second cube fell, explained by correcting the second action."""
    _, trials = tower_trials
    third = _pick(trials, [ACTION_SUCCESS, ACTION_SUCCESS, "failure"])
    second = _pick(trials, [ACTION_SUCCESS, "failure"])
    records = [_record(third, "xOff_1", "x2" if third["xOff_1"] > 0.01 else "x3"),
               _record(second, "xOff_2", "x2" if second["xOff_2"] > -0.01 else "x3")]
    review = build_review(TOWER, [third["trial_id"], second["trial_id"]], trials, {}, records, intervals=_intervals())
    review = with_replays(review, 240.0)
    path = tmp_path_factory.mktemp("rrd") / "tower.rrd"
    save_review(path, review)
    return path, review, third, second


def _t(rows):
    return np.array([r["sim_time"].total_seconds() if hasattr(r["sim_time"], "total_seconds") else r["sim_time"] / 1e9 for r in rows])


def test_replay_times_each_action(tower_review):
    """The replay knows when each action ended; the next cube leaves its parking place right
    then (the release), and the outcomes are the recorded ones."""
    _, review, third, second = tower_review
    t3 = review.trials[0]
    assert t3.replay is not None and t3.replay.matches is True
    assert t3.replay.action_outcomes == (ACTION_SUCCESS, ACTION_SUCCESS, "failure")
    ends = t3.replay.action_ends
    assert len(ends) == 3 and 0 < ends[0] < ends[1] < ends[2] <= t3.replay.trajectory.t[-1] + 1e-9
    traj = t3.replay.trajectory
    for i in (2, 3):  # cube i is parked (x = -10 m) until action i-1 ends, then above the tower
        b = traj.bodies.index(f"cube_{i}")
        k = release_index(traj, ends, i)
        assert traj.t[k] > ends[i - 2] and traj.t[k - 1] <= ends[i - 2]
        assert traj.positions[b, k - 1, 0] < -5 and abs(traj.positions[b, k, 0]) < 0.2
    t2 = review.trials[1]
    assert t2.replay.action_outcomes == (ACTION_SUCCESS, "failure", "not_attempted") and len(t2.replay.action_ends) == 2


def test_action_markers_in_the_rrd(tower_review):
    """Text log events at each action's release and decision, and marker series on the outcome
    plot, on the sim_time timeline at the replay's action times."""
    path, review, *_ = tower_review
    ents = read_rrd(path)
    t3 = review.trials[0]
    root = "/" + trial_root(t3.trial_id)
    ends = t3.replay.action_ends
    logs = [r for r in ents[f"{root}/events"] if r.get("TextLog:text")]
    texts = [r["TextLog:text"][0] for r in logs]
    times = _t(logs)
    want = [(0.0, "action 1: the first cube released"), (ends[0], "action 1: the first cube stayed on top"),
            (ends[0], "action 2: the second cube released"), (ends[1], "action 2: the second cube stayed on top"),
            (ends[1], "action 3: the third cube released"), (ends[2], "action 3: the third cube fell")]
    for when, text in want:
        hits = [k for k, x in enumerate(texts) if x.startswith(text)]
        assert len(hits) == 1, (text, texts)
        assert times[hits[0]] == pytest.approx(when, abs=1e-6)
    levels = {x: r["TextLog:level"][0] for x, r in zip(texts, logs)}
    assert levels[next(x for x in texts if x.startswith("action 3: the third cube fell"))] == "WARN"
    assert levels[next(x for x in texts if x.startswith("action 2: the second cube stayed"))] == "INFO"
    released = [r for r in ents[f"{root}/series/outcome/released"] if r.get("Scalars:scalars")]
    decided = [r for r in ents[f"{root}/series/outcome/decided"] if r.get("Scalars:scalars")]
    np.testing.assert_allclose(_t(released), [0.0, ends[0], ends[1]], atol=1e-6)
    np.testing.assert_allclose(_t(decided), list(ends), atol=1e-6)
    assert [r["Scalars:scalars"][0] for r in decided] == [1.0, 1.0, 0.0]
    # The second trial: two actions decided (the third was not attempted: no marker for it).
    r2 = "/" + trial_root(review.trials[1].trial_id)
    assert [r["Scalars:scalars"][0] for r in ents[f"{r2}/series/outcome/decided"] if r.get("Scalars:scalars")] == [1.0, 0.0]
    assert not [r for r in ents[f"{r2}/events"] if (r.get("TextLog:text") or [""])[0].startswith("action 3")]


def test_ghost_of_the_corrected_action(tower_review):
    """The ghost is placed for the action the solution changes: correcting action 1 of a tower
    whose third cube fell labels the first cube's ghost, its arrow from cube 1's actual release
    pose to the corrected one; correcting action 2 ghosts cubes 2 and 3 (not cube 1), the arrow
    from cube 2's pose at its own release, not from its parking place."""
    path, review, *_ = tower_review
    ents = read_rrd(path)
    for trial, corrected, ghosts in ((review.trials[0], 1, {"cube_1", "cube_2", "cube_3"}), (review.trials[1], 2, {"cube_2", "cube_3"})):
        root = "/" + trial_root(trial.trial_id) + "/world"
        have = {k.rsplit("/", 1)[1] for k in ents if k.startswith(f"{root}/ghost/")}
        assert have == ghosts, (trial.trial_id, have)
        labelled = [k.rsplit("/", 1)[1] for k in ents if k.startswith(f"{root}/ghost/")
                    and any(column(ents[k], "Boxes3D:labels"))]
        assert labelled == [f"cube_{corrected}"]
        arrow = [r for r in ents[f"{root}/fix_arrow"] if r.get("Arrows3D:origins")][0]
        assert len(arrow["Arrows3D:origins"]) == 1  # one arrow: the corrected action's cube
        traj, fix = trial.replay.trajectory, trial.fix.trajectory
        b = traj.bodies.index(f"cube_{corrected}")
        a0 = traj.positions[b, release_index(traj, trial.replay.action_ends, corrected)]
        g0 = fix.positions[b, release_index(fix, trial.fix.action_ends, corrected)]
        np.testing.assert_allclose(arrow["Arrows3D:origins"][0], a0, atol=1e-5)
        np.testing.assert_allclose(np.add(arrow["Arrows3D:origins"][0], arrow["Arrows3D:vectors"][0]), g0, atol=1e-5)
        assert abs(a0[0]) < 0.2 and abs(g0[0]) < 0.2  # release poses above the tower, not parked
        # The corrected cube is released where the solution puts it: xOff moved to the solution's midpoint.
        iv = _intervals()[f"xOff_{corrected}"]
        lab = trial.explanation["solution_intervals"][f"xOff_{corrected}"]
        j = iv.labels.index(lab)
        assert trial.fix.values[f"xOff_{corrected}"] != trial.replay.values[f"xOff_{corrected}"]
        assert trial.fix.values[f"xOff_{corrected}"] == pytest.approx((iv.edges[j] + iv.edges[j + 1]) / 2)


def test_rrd_print_shows_the_markers(tower_review):
    """Another tool reads them: `rerun rrd print` lists the events and marker entities."""
    path, review, *_ = tower_review
    out = subprocess.run([rerun_executable(), "rrd", "print", str(path)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-500:]
    root = trial_root(review.trials[0].trial_id)
    for ent in ("events", "series/outcome/released", "series/outcome/decided"):
        assert f"{root}/{ent}" in out.stdout
