"""The reviewed trials re-simulated to rest (pipeline.review.replay)."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

os.environ.setdefault("RERUN_ANALYTICS", "0")

from review_helpers import CUBE, column, read_rrd  # noqa: E402 (tests/review/review_helpers.py)

from pipeline.cli import main as whyfail  # noqa: E402
from pipeline.review.content import build_review, select_trials, trajectories_from_frame  # noqa: E402
from pipeline.review.log import trial_root  # noqa: E402
from pipeline.review.replay import with_replays  # noqa: E402
from pipeline.tasks import load_task  # noqa: E402
from pipeline.review.text import explanation_markdown, short_id  # noqa: E402


def test_replay_to_rest_reproduces_the_recording(cube_data, cube_explained):
    """The re-simulation at 240 Hz passes exactly through the recorded 30 Hz poses, has the
    recorded outcome, runs past the moment it was decided to rest, and is deterministic; the
    fix is re-simulated with the same release."""
    from pipeline.cli.review import read_records, read_review_model

    root, trials, traj = cube_data
    parquet, _ = cube_explained
    spec, intervals, cpt = read_review_model(root / "models" / "cube_stacking")
    ids = select_trials(read_records(parquet, spec.name, select_only=True), None, 3)
    records = read_records(parquet, spec.name, ids)
    recorded = trajectories_from_frame(traj[traj["trial_id"].isin(ids)], spec.bodies)
    review = build_review(spec, ids, trials[trials["trial_id"].isin(ids)], recorded, records, intervals=intervals, cpt=cpt)
    a = with_replays(review, 240.0)
    b = with_replays(review, 240.0)
    rows = trials.set_index("trial_id")
    for ta, tb in zip(a.trials, b.trials):
        r, rec = ta.replay, recorded[ta.trial_id]
        assert r.matches is True and r.outcome == bool(rows.loc[ta.trial_id, "onTop"])
        np.testing.assert_array_equal(r.trajectory.positions, tb.replay.trajectory.positions)  # deterministic
        assert np.allclose(np.diff(r.trajectory.t[:-1]), 1 / 240)
        k = np.rint(rec.t * 240).astype(int)
        np.testing.assert_array_equal(r.trajectory.positions[:, k], rec.positions)  # bit for bit
        assert r.trajectory.duration > r.decided_s == pytest.approx(rows.loc[ta.trial_id, "sim_seconds"])
        if ta.explanation["found"]:
            assert ta.fix is not None and ta.fix.trajectory.duration > 0
            xy = ta.fix.trajectory.positions[ta.fix.trajectory.bodies.index("cube_up"), 0, :2]
            moved = [v for v in ("xOff", "yOff") if v in ta.explanation["changed"]]
            for i, v in enumerate(("xOff", "yOff")):
                want = intervals[v].midpoint(intervals[v].labels.index(ta.explanation["solution_intervals"][v])) if v in moved else ta.values[v]
                assert xy[i] == pytest.approx(want, abs=1e-9)
    text = explanation_markdown(spec, a.trials[0], intervals)
    assert "the same outcome as recorded" in text and f"decided it {a.trials[0].replay.decided_s:.2f} s after release" in text


def test_review_command_replays_and_reads_parquet(cube_data, cube_model, cube_explained, tmp_path, capsys):
    root, trials, _ = cube_data
    parquet, _ = cube_explained
    out = tmp_path / "r.rrd"
    assert whyfail(["review", str(cube_model), "--data", str(root / "data"), "--explanations", str(parquet),
                    "--failures", "2", "--save", str(out)]) == 0
    ents = read_rrd(out)
    picked = select_trials([json.loads(x) for x in parquet.with_suffix(".jsonl").read_text().splitlines()], None, 2)
    for tid in picked:
        base = "/" + trial_root(tid)
        t = sorted(r["sim_time"].total_seconds() for r in ents[f"{base}/world/cube_up"] if not r["_static"])
        assert t[1] - t[0] == pytest.approx(1 / 240, abs=1e-6)  # the replay at 240 Hz
        assert t[-1] > float(trials.set_index("trial_id").loc[tid, "sim_seconds"])  # to rest
        h = [r for r in ents[f"{base}/series/height/actual"] if not r["_static"]]
        assert len(h) == len(t)
        assert any(k == f"{base}/series/outcome/failed" for k in ents)
    # The index links each trial; tabs are short.
    index = column(ents["/index"], "TextDocument:text")[0][0]
    assert f"[#{short_id(picked[0])}](recording://{trial_root(picked[0])})" in index


# --- the body a failure is about, on planted trajectories -----------------------------------
def _tower_traj():
    """A tower whose second cube fell: cube_3 parked at x = -10 m falls freely from 1 m (the
    largest height range, never released); cube_2 released at 1.0 s (action 1 ended at 0.95 s)
    from 12.5 cm, falling to the table (2.5 cm); cube_1 and the base stand."""
    from pipeline.trajectory import Trajectory

    t = np.round(np.arange(0, 2.0001, 0.05), 6)
    n = len(t)
    pos = np.zeros((4, n, 3))
    pos[0, :, 2] = 0.025
    pos[1, :, 2] = 0.075
    pos[2, :, 0] = np.where(t < 1.0, -10.0, 0.01)
    pos[2, :, 2] = np.where(t < 1.0, 0.5, np.interp(t, [1.0, 1.6], [0.125, 0.025]))
    pos[3, :, 0] = -10.0
    pos[3, :, 2] = np.interp(t, [0.0, 2.0], [1.0, 0.025])
    quat = np.tile([0.0, 0.0, 0.0, 1.0], (4, n, 1))
    return Trajectory(("cube_base", "cube_1", "cube_2", "cube_3"), t, pos, quat)


def test_failing_body_is_the_failed_action_s_not_a_parked_one():
    from pipeline.review.replay import failed_action, failing_body, moving_body

    tower = load_task("cube_tower")
    traj = _tower_traj()
    assert traj.bodies[moving_body(traj)] == "cube_3"  # the largest height range: the parked cube
    outcomes = ("success", "failure", "not_attempted")
    assert failed_action(tower, outcomes) == 2 and failed_action(tower, ("success",) * 3) is None
    b, k = failing_body(tower, traj, (0.95, 1.7), outcomes)
    assert traj.bodies[b] == "cube_2" and traj.t[k] == pytest.approx(1.0)  # from its release on
    # Without the actions' outcomes: the largest range among the bodies on the scene.
    b, k = failing_body(tower, traj)
    assert traj.bodies[b] == "cube_2" and traj.t[k] == pytest.approx(1.0)
    # A single-action task: the body that moved most, from the first pose.
    b, k = failing_body(CUBE, traj.__class__(("cube_down", "cube_up"), traj.t, traj.positions[1:3] * [0, 0, 1], traj.quaternions[:2]))
    assert (b, k) == (1, 0)


def test_outcome_text_names_the_failing_body_and_its_fall():
    from pipeline.review.content import Replay, TrialReview
    from pipeline.review.text import outcome_text

    tower = load_task("cube_tower")
    replay = Replay(_tower_traj(), False, {}, 1.7, True, (0.95, 1.7), ("success", "failure", "not_attempted"))
    trial = TrialReview(trial_id="t", values={}, outcome=False, replay=replay)
    text = outcome_text(tower, trial)
    assert "cube_2 fell from 12.5 cm to 2.5 cm above the table" in text and "cube_3" not in text
