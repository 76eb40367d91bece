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


class _PerSampleWriter(TrialWriter):
    """The earlier layout: one FrameTransforms message per sample time, at that log time."""

    def _write_trajectory(self, traj, start_ns, sequence):
        import orjson

        for i, t in enumerate(traj.t.tolist()):
            ns = start_ns + int(round(t * 1e9))
            stamp = {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}
            transforms = [
                {"timestamp": stamp, "parent_frame_id": schema.WORLD_FRAME, "child_frame_id": body,
                 "translation": dict(zip("xyz", traj.positions[b, i].tolist())),
                 "rotation": dict(zip("xyzw", traj.quaternions[b, i].tolist()))}
                for b, body in enumerate(traj.bodies)
            ]
            self._writer.add_message(channel_id=self._tf_channel, log_time=ns, publish_time=ns,
                                     sequence=sequence, data=orjson.dumps({"transforms": transforms}))


def test_one_trajectory_message_per_trial_each_pose_stamped_with_its_time(tmp_path):
    path = tmp_path / "c.mcap"
    trajs = [_traj(12, 0), None, _traj(7, 2)]
    _write(path, [(_trial(k, k % 2 == 0), trajs[k]) for k in range(3)])
    with open(path, "rb") as f:
        msgs = [(c.topic, m) for _, c, m in make_reader(f).iter_messages(topics=[schema.TRAJECTORY_TOPIC])]
    assert [m.sequence for _, m in msgs] == [0, 2]  # one message per trial with a trajectory
    trials = read_recording(path).trials
    for (_, m), k in zip(msgs, (0, 2)):
        assert m.log_time == trials[k]["t_start_ns"]
        tfs = json.loads(m.data)["transforms"]
        assert len(tfs) == 2 * len(trajs[k])  # every sample, both bodies
        stamps = [tr["timestamp"]["sec"] * 10**9 + tr["timestamp"]["nsec"] for tr in tfs]
        expected = [trials[k]["t_start_ns"] + round(t * 1e9) for t in trajs[k].t for _ in range(2)]
        assert stamps == expected
        assert stamps[-1] == trials[k]["t_end_ns"]


def test_earlier_per_sample_files_read_the_same(tmp_path):
    import pyarrow.parquet as pq

    from pipeline.cli import main

    trials = [(_trial(k, k % 2 == 0), [_traj(12, 0), None, _traj(7, 2), _traj(1, 3)][k]) for k in range(4)]
    spec = load_task("cube_stacking")
    for name, cls in (("new", TrialWriter), ("old", _PerSampleWriter)):
        (tmp_path / name).mkdir()
        with open(tmp_path / name / "c.mcap", "wb") as f:
            w = cls(f, spec, {"params": {"seed": 1}})
            for trial, traj in trials:
                w.write_trial(trial, traj)
            w.finish()
    new, old = (read_recording(tmp_path / n / "c.mcap") for n in ("new", "old"))
    assert new.trials == old.trials and set(new.trajectories) == set(old.trajectories) == {"t0", "t2", "t3"}
    for tid, a in new.trajectories.items():
        b = old.trajectories[tid]
        assert a.bodies == b.bodies == ("cube_down", "cube_up")
        np.testing.assert_array_equal(a.t, b.t)
        np.testing.assert_array_equal(a.positions, b.positions)
        np.testing.assert_array_equal(a.quaternions, b.quaternions)
    np.testing.assert_array_equal(new.trajectories["t2"].positions, trials[2][1].positions)
    tables = {}
    for n in ("new", "old"):
        assert main(["tabulate", str(tmp_path / n), "--task", "cube_stacking", "--out", str(tmp_path / f"{n}_out")]) == 0
        tables[n] = pq.read_table(tmp_path / f"{n}_out" / schema.TRAJECTORIES_FILE)
    assert tables["new"].num_rows == 2 * (12 + 7 + 1)
    assert tables["new"].equals(tables["old"])
    import pyarrow.compute as pc

    t2 = tables["new"].filter(pc.equal(tables["new"]["trial_id"], "t2"))
    np.testing.assert_allclose(t2["t"].to_numpy()[::2], trials[2][1].t, atol=1e-9)


def test_a_transform_without_timestamp_is_an_error_naming_the_file_and_trial(tmp_path, capsys):
    from pipeline.cli import main

    class _NoStamp(TrialWriter):
        def _write_trajectory(self, traj, start_ns, sequence):
            import orjson

            tfs = [{"parent_frame_id": schema.WORLD_FRAME, "child_frame_id": b,
                    "translation": {"x": 0.0, "y": 0.0, "z": 0.0}, "rotation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}
                   for b in traj.bodies]
            self._writer.add_message(channel_id=self._tf_channel, log_time=start_ns, publish_time=start_ns,
                                     sequence=sequence, data=orjson.dumps({"transforms": tfs}))

    (tmp_path / "rec").mkdir()
    with open(tmp_path / "rec" / "c.mcap", "wb") as f:
        w = _NoStamp(f, load_task("cube_stacking"), {"params": {}})
        w.write_trial(_trial(0, True), None)
        w.write_trial(_trial(1, False), _traj(3, 1))
        w.finish()
    assert main(["tabulate", str(tmp_path / "rec"), "--task", "cube_stacking", "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "c.mcap" in err and "trial index 1" in err and "no timestamp" in err
    out = tmp_path / "out"
    assert not out.exists() or list(out.glob("*")) == []  # nothing half-written
