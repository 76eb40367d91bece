"""ROS 2 bags (rosbag2, MCAP storage): `/tf` and `/tf_static` TFMessages <-> Trajectory.

CDR is decoded and encoded by mcap-ros2-support in pure Python (no ROS install). A task body
is found through a frame mapping (body -> TF frame id); its pose in the world frame is the
composition of the TF tree from the body's frame up to `world_frame`, each link taking its
latest transform at or before the sample time (static links: their one transform).
"""

from __future__ import annotations

import bisect
import math
import struct
from pathlib import Path
from typing import IO

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from pipeline.errors import RecordingError
from pipeline.trajectory import Trajectory

TF_TOPIC = "/tf"
TF_STATIC_TOPIC = "/tf_static"
TF_MESSAGE_TYPE = "tf2_msgs/msg/TFMessage"
_TF_TYPES = {TF_MESSAGE_TYPE, "tf2_msgs/TFMessage"}

# The full message definition of tf2_msgs/msg/TFMessage, as rosbag2 stores it.
TF_MESSAGE_DEFINITION = """geometry_msgs/TransformStamped[] transforms
================================================================================
MSG: geometry_msgs/TransformStamped
std_msgs/Header header
string child_frame_id
geometry_msgs/Transform transform
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
================================================================================
MSG: geometry_msgs/Transform
geometry_msgs/Vector3 translation
geometry_msgs/Quaternion rotation
================================================================================
MSG: geometry_msgs/Vector3
float64 x
float64 y
float64 z
================================================================================
MSG: geometry_msgs/Quaternion
float64 x 0
float64 y 0
float64 z 0
float64 w 1
"""


def _qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of quaternions in x, y, z, w order."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ]
    )


def _rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    u, w = q[:3], q[3]
    return v + 2.0 * np.cross(u, np.cross(u, v) + w * v)


class _Link:
    """Transforms of one child frame to its parent, by time (ns)."""

    def __init__(self):
        self.times: list[int] = []
        self.parents: list[str] = []
        self.poses: list[tuple[np.ndarray, np.ndarray]] = []
        self.static: tuple[str, np.ndarray, np.ndarray] | None = None

    def at(self, t: int) -> tuple[str, np.ndarray, np.ndarray] | None:
        if self.static is not None:
            return self.static
        i = bisect.bisect_right(self.times, t) - 1
        if i < 0:
            return None
        return self.parents[i], *self.poses[i]


def _read_links(path: Path) -> dict[str, _Link]:
    links: dict[str, _Link] = {}
    count = 0
    try:
        with open(path, "rb") as f:
            reader = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
            for sch, channel, _msg, decoded in reader.iter_decoded_messages(topics=[TF_TOPIC, TF_STATIC_TOPIC]):
                if sch is None or sch.name not in _TF_TYPES:
                    raise RecordingError(
                        f"{path}: topic {channel.topic} carries {sch.name if sch else 'no schema'}, not {TF_MESSAGE_TYPE}"
                    )
                static = channel.topic == TF_STATIC_TOPIC
                for tr in decoded.transforms:
                    child = tr.child_frame_id.lstrip("/")
                    parent = tr.header.frame_id.lstrip("/")
                    t = int(tr.header.stamp.sec) * 1_000_000_000 + int(tr.header.stamp.nanosec)
                    p = tr.transform.translation
                    q = tr.transform.rotation
                    pos = np.array([p.x, p.y, p.z], dtype=float)
                    quat = np.array([q.x, q.y, q.z, q.w], dtype=float)
                    # Python's float arithmetic, not np.linalg.norm (BLAS's dot kernel is
                    # chosen by the CPU and rounds differently on some): the same bytes anywhere.
                    qx, qy, qz, qw = (float(v) for v in quat)
                    norm = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
                    if not np.isfinite(norm) or norm < 1e-9 or not np.isfinite(pos).all():
                        raise RecordingError(f"{path}: transform {parent} -> {child} at t={t} ns is not finite or has a zero quaternion")
                    link = links.setdefault(child, _Link())
                    if static:
                        link.static = (parent, pos, quat / norm)
                    else:
                        i = bisect.bisect_right(link.times, t)
                        link.times.insert(i, t)
                        link.parents.insert(i, parent)
                        link.poses.insert(i, (pos, quat / norm))
                    count += 1
    except FileNotFoundError:
        raise RecordingError(f"{path}: bag not found") from None
    except (McapError, struct.error, ValueError, OSError, EOFError, KeyError, AttributeError, IndexError) as e:
        raise RecordingError(f"{path}: not a readable ROS 2 MCAP bag: {type(e).__name__}: {e}") from None
    if not count:
        raise RecordingError(f"{path}: no {TF_TOPIC} or {TF_STATIC_TOPIC} transforms in the bag")
    return links


def _world_pose(links: dict[str, _Link], frame: str, world: str, t: int, path: Path) -> tuple[np.ndarray, np.ndarray] | None:
    pos = np.zeros(3)
    quat = np.array([0.0, 0.0, 0.0, 1.0])
    seen = set()
    while frame != world:
        if frame in seen:
            raise RecordingError(f"{path}: the TF tree has a cycle through frame {frame!r}")
        seen.add(frame)
        link = links.get(frame)
        if link is None:
            raise RecordingError(f"{path}: frame {frame!r} has no transform to a parent, so no path to {world!r}")
        got = link.at(t)
        if got is None:
            return None  # not published yet at t
        parent, p, q = got
        # pose_in_parent ∘ pose_so_far
        pos = p + _rotate(q, pos)
        quat = _qmul(q, quat)
        frame = parent
    return pos, quat


def read_tf_trajectory(path: str | Path, frames: dict[str, str], world_frame: str = "world") -> Trajectory:
    """Trajectory of the bodies in `frames` (body -> TF frame id) from a ROS 2 bag.

    Samples are taken at every stamp of a dynamic transform of a mapped frame, from the first
    stamp at which every body's pose is known; t = 0 at the first sample (seconds). Positions
    in metres in `world_frame`, quaternions x, y, z, w.
    """
    path = Path(path)
    links = _read_links(path)
    for body, frame in frames.items():
        if frame not in links:
            raise RecordingError(
                f"{path}: no transform for frame {frame!r} (body {body!r}); frames in the bag: {', '.join(sorted(links))}"
            )
    stamps = sorted({t for frame in frames.values() for t in links[frame].times})
    if not stamps:
        stamps = [0]  # only static transforms: one sample
    bodies = tuple(frames)
    rows_t, rows_p, rows_q = [], [], []
    for t in stamps:
        poses = [_world_pose(links, frames[b], world_frame, t, path) for b in bodies]
        if any(p is None for p in poses):
            continue
        rows_t.append(t)
        rows_p.append([p for p, _ in poses])
        rows_q.append([q for _, q in poses])
    if not rows_t:
        raise RecordingError(f"{path}: the poses of {', '.join(bodies)} are never all known at one time")
    t = (np.array(rows_t, dtype=np.int64) - rows_t[0]) / 1e9
    return Trajectory(
        bodies=bodies,
        t=t,
        positions=np.array(rows_p).transpose(1, 0, 2),
        quaternions=np.array(rows_q).transpose(1, 0, 2),
    )


def write_tf_bag(
    stream: IO[bytes],
    trajectory: Trajectory,
    frames: dict[str, str],
    world_frame: str = "world",
    start_ns: int = 0,
    static_bodies: tuple[str, ...] = (),
) -> None:
    """Write `trajectory` as a ROS 2 bag: one /tf TFMessage a sample with every body (as its
    mapped frame, child of `world_frame`); bodies in `static_bodies` go once to /tf_static."""
    from mcap_ros2.writer import Writer

    writer = Writer(stream)
    tf_schema = writer.register_msgdef(TF_MESSAGE_TYPE, TF_MESSAGE_DEFINITION)

    def transform(b: int, i: int, ns: int) -> dict:
        p = trajectory.positions[b, i]
        q = trajectory.quaternions[b, i]
        return {
            "header": {"stamp": {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}, "frame_id": world_frame},
            "child_frame_id": frames[trajectory.bodies[b]],
            "transform": {
                "translation": {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])},
                "rotation": {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]), "w": float(q[3])},
            },
        }

    static = [b for b, name in enumerate(trajectory.bodies) if name in static_bodies]
    moving = [b for b in range(len(trajectory.bodies)) if b not in static]
    if static:
        writer.write_message(
            TF_STATIC_TOPIC, tf_schema, {"transforms": [transform(b, 0, start_ns) for b in static]}, log_time=start_ns
        )
    for i, t in enumerate(trajectory.t.tolist()):
        ns = start_ns + int(round(t * 1e9))
        writer.write_message(
            TF_TOPIC, tf_schema, {"transforms": [transform(b, i, ns) for b in moving]}, log_time=ns, publish_time=ns
        )
    writer.finish()
