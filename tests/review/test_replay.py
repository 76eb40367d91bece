"""The reviewed trials re-simulated to rest (pipeline.review.replay)."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

os.environ.setdefault("RERUN_ANALYTICS", "0")

from review_helpers import column, read_rrd  # noqa: E402 (tests/review/review_helpers.py)

from pipeline.cli import main as whyfail  # noqa: E402
from pipeline.review.content import build_review, select_trials, trajectories_from_frame  # noqa: E402
from pipeline.review.log import trial_root  # noqa: E402
from pipeline.review.replay import with_replays  # noqa: E402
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
