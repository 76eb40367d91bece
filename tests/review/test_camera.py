"""The 3D view's camera fitted to a trial's bodies (pipeline.review.camera): every fitted corner
in the view, tight, from the robot's side and high enough; the sphere large in the view; parked
bodies left out."""

from __future__ import annotations

import math

import numpy as np
from review_helpers import CUBE, SPHERE  # tests/review/review_helpers.py

from pipeline.review.camera import ASPECT, FOV_Y_DEG, MARGIN, MIN_ELEVATION_DEG, fit_distance, fitted_eye, fitted_points
from pipeline.review.content import DEFAULT_EYE, TrialReview, _eye
from pipeline.trajectory import Trajectory

TY = math.tan(math.radians(FOV_Y_DEG) / 2)


def _frame(eye, target):
    f = np.asarray(eye, float) - np.asarray(target, float)
    f /= np.linalg.norm(f)
    r = np.cross(f, (0, 0, 1.0))
    r /= np.linalg.norm(r)
    return f, r, np.cross(r, f)


def _in_view(p, eye, target) -> tuple[float, float]:
    """The point's offsets across the view as fractions of the half-width and half-height
    (inside: both <= 1)."""
    f, r, u = _frame(eye, target)
    d = np.asarray(p, float) - np.asarray(eye, float)
    depth = -(d @ f)
    assert depth > 0, "behind the camera"
    return abs(d @ r) / (depth * TY * ASPECT), abs(d @ u) / (depth * TY)


def _corners(lo, hi):
    return np.array(np.meshgrid(*zip(lo, hi), indexing="ij")).reshape(3, -1).T


def _sphere_trial(parked: bool = False) -> TrialReview:
    # The sphere fell out of the container: it lies 15 cm right, 10 cm towards the robot.
    n = 5
    t = np.linspace(0.0, 1.0, n)
    pos = np.stack([np.linspace(0.0, 0.15, n), np.linspace(0.0, -0.10, n), np.linspace(0.433, 0.033, n)], axis=1)
    bodies, positions = ("sphere",), [pos]
    quat = np.tile([0.0, 0.0, 0.0, 1.0], (1, n, 1))
    traj = Trajectory(bodies, t, np.asarray(positions), quat)
    values = {"contType": "Bowl", "scalingFactor": 1.0, "xOff": 0.0, "yOff": 0.0, "contColor": "green"}
    return TrialReview("sphere_dropping-default-s0-0000001", values, trajectory=traj, outcome=False)


def test_every_fitted_corner_is_in_view_and_the_fit_is_tight():
    trial = _sphere_trial()
    eye, target = fitted_eye(SPHERE, trial)
    lo, hi = fitted_points(SPHERE, trial)
    fx = [_in_view(c, eye, target) for c in _corners(lo, hi)]
    assert max(max(a, b) for a, b in fx) <= 1.0
    # tight: moved 1/MARGIN closer (minus 2 %), some corner leaves the view
    f = np.asarray(eye) - np.asarray(target)
    closer = np.asarray(target) + f * (0.98 / MARGIN)
    assert max(max(_in_view(c, closer, target)) for c in _corners(lo, hi)) > 1.0
    # the box holds the sphere where it fell (at rest) and the container
    assert lo[0] <= 0.15 - 0.033 and hi[0] >= 0.15 + 0.033 and lo[1] <= -0.10 - 0.033
    assert hi[2] < 0.3  # the release height (43 cm) is not fitted


def test_the_sphere_is_large_in_the_view_unlike_from_the_task_camera():
    trial = _sphere_trial()
    eye, target = fitted_eye(SPHERE, trial)
    rest = np.array([0.15, -0.10, 0.033])

    def height_fraction(eye, target) -> float:  # the sphere's diameter / the view's height
        depth = np.linalg.norm(rest - np.asarray(eye))
        return 2 * 0.033 / (depth * 2 * TY)

    assert height_fraction(eye, target) >= 0.12
    old_eye, old_target = _eye(SPHERE)
    assert height_fraction(old_eye, old_target) < 0.07  # the fixed camera of before


def test_the_camera_looks_from_the_robot_side_and_from_above():
    for spec, trial in ((SPHERE, _sphere_trial()), (CUBE, TrialReview("cube_stacking-default-s0-0000002", {"xOff": 0.01, "yOff": 0.0, "dropOff": 0.05}))):
        eye, target = fitted_eye(spec, trial)
        d = np.asarray(eye) - np.asarray(target)
        assert d[1] < 0  # on the robot's side (-y): +x reads right
        elevation = math.degrees(math.atan2(d[2], math.hypot(d[0], d[1])))
        assert elevation >= MIN_ELEVATION_DEG - 1e-9
    eye, target = fitted_eye(CUBE, TrialReview("cube_stacking-default-s0-0000002", {"xOff": 0.0, "yOff": 0.0, "dropOff": 0.05}))
    assert abs(eye[0] - target[0]) < 1e-9  # the cube task's camera is straight from the robot (no azimuth)


def test_a_parked_body_is_left_out():
    near = _sphere_trial()
    far_traj = near.trajectory
    parked = Trajectory(("sphere", "container"), far_traj.t,
                        np.stack([far_traj.positions[0], np.tile([-10.0, 0.0, 0.5], (len(far_traj), 1))]),
                        np.tile([0.0, 0.0, 0.0, 1.0], (2, len(far_traj), 1)))
    moved = TrialReview(near.trial_id, near.values, trajectory=parked, outcome=False)
    lo, hi = fitted_points(SPHERE, moved)
    assert lo[0] > -1.0 and hi[0] >= 0.15  # the container parked 10 m away is left out, the sphere kept


def test_fit_distance_by_hand():
    # Seen level from -y: a corner at depth a (towards the eye) and height |z| needs
    # a + |z| / tan(27.5 deg). A 2 cm cube: 0.01 + 0.01 / 0.52057 = 0.0292, less than the
    # MIN_RADIUS sphere's 0.06 / sin(27.5 deg) = 0.12996; a 40 cm cube: 0.2 + 0.2 / 0.52057 =
    # 0.5842 (its horizontal need, 0.2 + 0.2 / (1.4 * 0.52057) = 0.4744, is less).
    lo, hi = np.full(3, -0.01), np.full(3, 0.01)
    assert math.isclose(fit_distance(lo, hi, np.array([0.0, -1.0, 0.0])), MARGIN * 0.06 / math.sin(math.radians(27.5)))
    lo, hi = np.full(3, -0.2), np.full(3, 0.2)
    want = 0.2 + 0.2 / math.tan(math.radians(27.5))
    assert math.isclose(fit_distance(lo, hi, np.array([0.0, -1.0, 0.0])), MARGIN * want, rel_tol=1e-12)
    assert DEFAULT_EYE[0][1] < 0
