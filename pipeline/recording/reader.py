"""Read trials back from MCAP files, CRCs checked. Damage raises RecordingError naming the file."""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import make_reader

from pipeline import schema
from pipeline.errors import RecordingError
from pipeline.trajectory import Trajectory


@dataclass
class Recording:
    """The contents of one MCAP file."""

    path: Path
    metadata: dict[str, dict[str, str]]
    trials: list[dict[str, Any]]
    # trial_id -> trajectory, for trials that have one.
    trajectories: dict[str, Trajectory] = field(default_factory=dict)


def read_metadata(path: str | Path) -> dict[str, dict[str, str]]:
    """The metadata records of an MCAP file (name -> {key: value})."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            reader = make_reader(f, validate_crcs=True)
            return {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    except (McapError, struct.error, ValueError, OSError) as e:
        raise RecordingError(f"{path}: cannot read MCAP metadata: {type(e).__name__}: {e}") from None


def _trajectory(samples: list[dict]) -> Trajectory:
    bodies = tuple(tr["child_frame_id"] for tr in samples[0]["transforms"])
    n = len(samples)
    t0 = samples[0]["_t0"]
    ts = np.array([(s["_ns"] - t0) / 1e9 for s in samples])
    pos = np.empty((len(bodies), n, 3))
    quat = np.empty((len(bodies), n, 4))
    for i, s in enumerate(samples):
        for b, tr in enumerate(s["transforms"]):
            p, q = tr["translation"], tr["rotation"]
            pos[b, i] = (p["x"], p["y"], p["z"])
            quat[b, i] = (q["x"], q["y"], q["z"], q["w"])
    return Trajectory(bodies=bodies, t=ts, positions=pos, quaternions=quat)


def read_recording(path: str | Path, trajectories: bool = True) -> Recording:
    """Every trial (and, if asked, trajectory) of one MCAP file, CRCs validated."""
    path = Path(path)
    trials: list[dict[str, Any]] = []
    samples: dict[int, list[dict]] = {}
    topics = [schema.TRIAL_TOPIC] + ([schema.TRAJECTORY_TOPIC] if trajectories else [])
    try:
        with open(path, "rb") as f:
            reader = make_reader(f, validate_crcs=True)
            metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
            for _sch, channel, message in reader.iter_messages(topics=topics, log_time_order=False):
                if channel.topic == schema.TRIAL_TOPIC:
                    trials.append(json.loads(message.data))
                else:
                    d = json.loads(message.data)
                    d["_ns"] = message.log_time
                    samples.setdefault(message.sequence, []).append(d)
    except (McapError, struct.error, ValueError, OSError) as e:
        raise RecordingError(f"{path}: damaged or unreadable MCAP: {type(e).__name__}: {e}") from None
    trajs: dict[str, Trajectory] = {}
    for index, trial in enumerate(trials):
        s = samples.get(index)
        if trial.get("has_trajectory") and s:
            s.sort(key=lambda d: d["_ns"])
            s[0]["_t0"] = trial["t_start_ns"]
            trajs[trial["trial_id"]] = _trajectory(s)
    return Recording(path=path, metadata=metadata, trials=trials, trajectories=trajs)
