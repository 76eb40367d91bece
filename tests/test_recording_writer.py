import io
import json

import numpy as np
import pytest
from mcap.reader import make_reader

from pipeline import schema
from pipeline.errors import RecordingError
from pipeline.recording.reader import read_recording
from pipeline.recording.writer import TrialWriter
from pipeline.tasks import load_task
from pipeline.trajectory import Trajectory


def _traj(n, seed):
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(2, n, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return Trajectory(("cube_down", "cube_up"), np.arange(n) / 30.0, rng.normal(size=(2, n, 3)), q)


def _write(path, trials):
    spec = load_task("cube_stacking")
    with open(path, "wb") as f:
        w = TrialWriter(f, spec, {"params": {"seed": 1}, "package_version": "test"})
        for trial, traj in trials:
            w.write_trial(trial, traj)
        w.finish()


def _trial(k, on_top):
    return {"trial_id": f"t{k}", "task": "cube_stacking", "source": "sim", "xOff": 0.001 * k,
            "colorUp": "Red", "onTop": on_top}


def test_round_trip_keeps_trials_trajectories_and_boundaries(tmp_path):
    path = tmp_path / "c.mcap"
    trajs = [_traj(12, 0), None, _traj(7, 2)]
    _write(path, [(_trial(k, k % 2 == 0), trajs[k]) for k in range(3)])
    rec = read_recording(path)
    assert [t["trial_id"] for t in rec.trials] == ["t0", "t1", "t2"]
    assert [t["has_trajectory"] for t in rec.trials] == [True, False, True]
    assert rec.trials[1]["onTop"] is False and rec.trials[2]["xOff"] == pytest.approx(0.002)
    assert set(rec.trajectories) == {"t0", "t2"}
    got = rec.trajectories["t2"]
    np.testing.assert_allclose(got.t, trajs[2].t, atol=1e-9)
    np.testing.assert_allclose(got.positions, trajs[2].positions)
    np.testing.assert_allclose(got.quaternions, trajs[2].quaternions)
    # trials do not overlap on the log-time axis
    ends = [(t["t_start_ns"], t["t_end_ns"]) for t in rec.trials]
    assert all(a[1] < b[0] for a, b in zip(ends, ends[1:]))
    assert json.loads(rec.metadata[schema.RUN_METADATA]["params"]) == {"seed": 1}


def test_channels_use_json_schema_and_foxglove_frame_transforms(tmp_path):
    path = tmp_path / "c.mcap"
    _write(path, [(_trial(0, True), _traj(3, 0))])
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    topics = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()}
    assert topics[schema.TRAJECTORY_TOPIC].name == "foxglove.FrameTransforms"
    assert topics[schema.TRIAL_TOPIC].encoding == "jsonschema"
    trial_schema = json.loads(topics[schema.TRIAL_TOPIC].data)
    assert trial_schema["properties"]["onTop"] == {"type": "boolean"}


def test_flipped_byte_is_detected_not_read_as_data(tmp_path):
    path = tmp_path / "c.mcap"
    _write(path, [(_trial(k, True), _traj(200, k)) for k in range(5)])
    data = bytearray(path.read_bytes())
    data[len(data) // 3] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(RecordingError, match=str(path.name)):
        read_recording(path)
