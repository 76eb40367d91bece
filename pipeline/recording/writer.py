"""Write trials to an MCAP file: the trial channel (JSON schema) and trajectories as Foxglove
FrameTransforms. The caller opens the file; `TrialWriter` is handed the binary stream."""

from __future__ import annotations

import json
from typing import IO, Any

import orjson

from pipeline import schema
from pipeline.recording.chunked import ChunkedWriter
from pipeline.tasks import TaskSpec
from pipeline.trajectory import PoseSamples, Trajectory


def _meta(d: dict[str, Any]) -> dict[str, str]:
    return {str(k): v if isinstance(v, str) else json.dumps(v, sort_keys=True) for k, v in d.items()}


class TrialWriter:
    """Writes trials one after another into one MCAP stream.

    Trials are laid end to end on the log-time axis (schema.TRIAL_GAP_NS apart): the trial
    message at the trial's start, then its trajectory as one FrameTransforms message at the
    same log time (every sample's transforms, each with its sample time as its timestamp),
    both with MCAP `sequence` = the trial's index in this file.
    """

    def __init__(
        self,
        stream: IO[bytes],
        spec: TaskSpec,
        run_metadata: dict[str, Any],
        chunk_size: int = 256 * 1024,
        physics_fields: tuple[str, ...] = (),
    ):
        self._spec = spec
        # mcap's Writer's records and CRCs, with a lean message path (pipeline/recording/chunked.py)
        self._writer = ChunkedWriter(stream, chunk_size=chunk_size)
        self._writer.start(profile="", library="whyfail")
        trial_schema = self._writer.register_schema(
            name=schema.TRIAL_SCHEMA_NAME,
            encoding="jsonschema",
            data=json.dumps(schema.trial_json_schema(spec, physics_fields)).encode(),
        )
        tf_schema = self._writer.register_schema(
            name=schema.TRAJECTORY_SCHEMA_NAME,
            encoding="jsonschema",
            data=json.dumps(schema.FRAME_TRANSFORMS_JSON_SCHEMA).encode(),
        )
        self._trial_channel = self._writer.register_channel(
            topic=schema.TRIAL_TOPIC, message_encoding="json", schema_id=trial_schema
        )
        self._tf_channel = self._writer.register_channel(
            topic=schema.TRAJECTORY_TOPIC, message_encoding="json", schema_id=tf_schema
        )
        self._writer.add_metadata(schema.RUN_METADATA, _meta(run_metadata))
        self._clock_ns = 0
        self._count = 0

    def write_trial(self, trial: dict[str, Any], trajectory: Trajectory | PoseSamples | None = None) -> None:
        """Append one trial (a dict with schema.TRIAL_FIELDS' keys, the variables, the outcome)
        and its trajectory (as a Trajectory, or as the simulator's PoseSamples: same bytes)."""
        start = self._clock_ns
        duration_ns = int(round(trajectory.duration * 1e9)) if trajectory is not None else 0
        record = dict(trial)
        record["has_trajectory"] = trajectory is not None and len(trajectory) > 0
        record["t_start_ns"] = start
        record["t_end_ns"] = start + duration_ns
        self._writer.add_message(
            channel_id=self._trial_channel,
            log_time=start,
            publish_time=start,
            sequence=self._count,
            data=orjson.dumps(record, option=orjson.OPT_SERIALIZE_NUMPY),
        )
        if trajectory is not None:
            self._write_trajectory(trajectory, start, self._count)
        self._clock_ns = start + duration_ns + schema.TRIAL_GAP_NS
        self._count += 1

    def _write_trajectory(self, traj: Trajectory | PoseSamples, start_ns: int, sequence: int) -> None:
        # One FrameTransforms message per trial at the trial's start: every sample's transforms,
        # each stamped with its sample time (earlier files: one message per sample, ~10 a cube
        # failure; readers place poses by timestamp, so both layouts read alike).
        bodies = traj.bodies
        m = len(bodies)
        if isinstance(traj, PoseSamples):
            # The simulator's flat samples as they are (the same floats a Trajectory holds).
            dt = traj.dt
            times = [step * dt for step in traj.steps]
            poses = [[flat[7 * b: 7 * b + 7] for b in range(m)] for flat in traj.samples]
        else:
            times = traj.t.tolist()
            pos, quat = traj.positions.tolist(), traj.quaternions.tolist()
            poses = [[(*pos[b][i], *quat[b][i]) for b in range(m)] for i in range(len(times))]
        world = schema.WORLD_FRAME
        transforms = []
        append = transforms.append
        for t, sample in zip(times, poses):
            ns = start_ns + int(round(t * 1e9))
            stamp = {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}
            for body, (px, py, pz, qx, qy, qz, qw) in zip(bodies, sample):
                append(
                    {
                        "timestamp": stamp,
                        "parent_frame_id": world,
                        "child_frame_id": body,
                        "translation": {"x": px, "y": py, "z": pz},
                        "rotation": {"x": qx, "y": qy, "z": qz, "w": qw},
                    }
                )
        self._writer.add_message(
            channel_id=self._tf_channel,
            log_time=start_ns,
            publish_time=start_ns,
            sequence=sequence,
            # orjson: exact shortest float repr like json.dumps, ~8x faster
            data=orjson.dumps({"transforms": transforms}),
        )

    def add_metadata(self, name: str, data: dict[str, Any]) -> None:
        self._writer.add_metadata(name, _meta(data))

    @property
    def trials_written(self) -> int:
        return self._count

    def finish(self) -> None:
        self._writer.finish()
