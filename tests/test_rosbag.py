"""ROS 2 bags written with mcap_ros2.writer, decoded back to the right poses."""

import math

import numpy as np
import pytest
from mcap_ros2.writer import Writer

from pipeline.errors import RecordingError
from pipeline.rosbag import TF_MESSAGE_DEFINITION, TF_MESSAGE_TYPE, read_tf_trajectory, write_tf_bag
from pipeline.trajectory import Trajectory


def _tf(parent, child, sec, nanosec, xyz, q=(0.0, 0.0, 0.0, 1.0)):
    return {
        "header": {"stamp": {"sec": sec, "nanosec": nanosec}, "frame_id": parent},
        "child_frame_id": child,
        "transform": {
            "translation": dict(zip("xyz", xyz)),
            "rotation": dict(zip("xyzw", q)),
        },
    }


def test_tf_tree_composed_to_world(tmp_path):
    """world -> table (static, 0.7 m up, turned 90° about z) -> cube (dynamic)."""
    path = tmp_path / "bag.mcap"
    s = math.sqrt(0.5)
    with open(path, "wb") as f:
        w = Writer(f)
        sch = w.register_msgdef(TF_MESSAGE_TYPE, TF_MESSAGE_DEFINITION)
        w.write_message("/tf_static", sch, {"transforms": [_tf("world", "table", 10, 0, (1.0, 0.0, 0.7), (0, 0, s, s))]}, log_time=0)
        w.write_message("/tf", sch, {"transforms": [_tf("/table", "cube", 10, 0, (0.1, 0.0, 0.05))]}, log_time=10)
        w.write_message("/tf", sch, {"transforms": [_tf("table", "cube", 10, 500_000_000, (0.1, 0.0, 0.0))]}, log_time=11)
        w.finish()
    tr = read_tf_trajectory(path, {"cube_up": "cube"}, "world")
    assert tr.bodies == ("cube_up",)
    np.testing.assert_allclose(tr.t, [0.0, 0.5])
    # (0.1, 0, z) in the table frame, turned 90° about z -> (0, 0.1, z), plus the table's origin
    np.testing.assert_allclose(tr.positions[0], [[1.0, 0.1, 0.75], [1.0, 0.1, 0.7]], atol=1e-12)
    np.testing.assert_allclose(tr.quaternions[0], [[0, 0, s, s], [0, 0, s, s]], atol=1e-12)


def test_round_trip_with_a_static_body(tmp_path):
    t = np.linspace(0.0, 1.0, 21)
    pos = np.zeros((2, 21, 3))
    pos[0] = [0.01, -0.02, 0.025]
    pos[1, :, 2] = 0.2 - 0.1 * t
    quat = np.tile([0.0, 0.0, 0.0, 1.0], (2, 21, 1))
    quat[1, :, 0] = np.sin(0.2 * t)
    quat[1, :, 3] = np.cos(0.2 * t)
    tr = Trajectory(("container", "sphere"), t, pos, quat)
    frames = {"container": "bowl_link", "sphere": "ball"}
    path = tmp_path / "b.mcap"
    with open(path, "wb") as f:
        write_tf_bag(f, tr, frames, "map", start_ns=1_700_000_000_000_000_000, static_bodies=("container",))
    back = read_tf_trajectory(path, frames, "map")
    assert back.bodies == ("container", "sphere")
    np.testing.assert_allclose(back.t, t, atol=1e-9)
    np.testing.assert_allclose(back.positions, pos, atol=1e-12)
    np.testing.assert_allclose(back.quaternions, quat, atol=1e-12)


def test_bad_bags(tmp_path):
    t = np.array([0.0, 0.1])
    tr = Trajectory(("cube_up",), t, np.zeros((1, 2, 3)), np.tile([0.0, 0, 0, 1], (1, 2, 1)))
    path = tmp_path / "b.mcap"
    with open(path, "wb") as f:
        write_tf_bag(f, tr, {"cube_up": "cube_up"})
    with pytest.raises(RecordingError, match=r"no transform for frame 'gripper' \(body 'cube_down'\); frames in the bag: cube_up"):
        read_tf_trajectory(path, {"cube_down": "gripper"})
    with pytest.raises(RecordingError, match=r"frame 'world' has no transform to a parent, so no path to 'map'"):
        read_tf_trajectory(path, {"cube_up": "cube_up"}, "map")
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all")
    with pytest.raises(RecordingError, match="junk.mcap: not a readable ROS 2 MCAP bag"):
        read_tf_trajectory(junk, {"cube_up": "cube_up"})
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[:-40])
    with pytest.raises(RecordingError, match="cut.mcap"):
        read_tf_trajectory(cut, {"cube_up": "cube_up"})
