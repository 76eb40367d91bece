"""Where a trial's 3D view starts: a camera fitted to the trial's bodies.

The camera looks from the task geometry's side (`EYE`: the robot's side, so +x reads right),
raised to at least MIN_ELEVATION_DEG above the table so that a body lying behind another reads as
behind it rather than on it, at the distance where the bodies fit the view's height: their
poses at the moment of failure and at rest, as run and in the fix, each grown by its
shape's extent. A body parked far off the scene (waiting for its action) is left out; the release
height (the sphere falls from 40 cm) is not fitted: the view opens at the failure.

Frame: world, metres, +x the robot's right, +y away from the robot, +z up.
"""

from __future__ import annotations

import math
from typing import Iterable

import numpy as np

from pipeline.review.content import TrialReview, _eye, scene_bodies
from pipeline.review.series import cursor_time
from pipeline.tasks import TaskSpec
from pipeline.tasks.views import Shape
from pipeline.trajectory import Trajectory

FOV_Y_DEG = 55.0  # rerun 0.41's 3D view (re_view_spatial's Eye::DEFAULT_FOV_Y)
MIN_ELEVATION_DEG = 40.0
MIN_RADIUS = 0.06  # m: never closer than a 12 cm scene
MARGIN = 1.1  # of the fitted distance: room for the labels
# Width / height of a trial tab's 3D pane on a 1600 x 1000 page (three fifths of the width, three
# quarters of the left column's height).
ASPECT = 1.4
SCENE_RADIUS = 1.0  # m from the table's centre: farther bodies are parked, not on the scene


def shape_extent(shape: Shape) -> tuple[np.ndarray, np.ndarray]:
    """The (low, high) corners, relative to the body's position, of a box holding the shape
    in any orientation (a mesh: its vertices' box, untilted)."""
    if shape.kind == "mesh" and shape.vertices is not None and len(shape.vertices):
        v = np.asarray(shape.vertices, dtype=float)
        return v.min(axis=0), v.max(axis=0)
    r = float(np.linalg.norm(shape.half_size))
    return np.full(3, -r), np.full(3, r)


def _poses(traj: Trajectory, body: str, times: Iterable[float]) -> list[np.ndarray]:
    """The body's positions in `traj` at the poses nearest after each of `times` (seconds)."""
    if body not in traj.bodies or len(traj) == 0:
        return []
    t = np.asarray(traj.t, dtype=float)
    b = traj.bodies.index(body)
    ks = {min(int(np.searchsorted(t, x)), len(t) - 1) for x in times}
    return [np.asarray(traj.positions[b, k], dtype=float) for k in sorted(ks)]


def fitted_points(spec: TaskSpec, trial: TrialReview) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) corners of the box the camera fits: every body on the scene at the moment of
    failure (`cursor_time`) and at rest, in the trial and in its fix (a body without a
    trajectory: at its setup), grown by its shape's extent."""
    traj = trial.replay.trajectory if trial.replay is not None else trial.trajectory
    fix = trial.fix.trajectory if trial.fix is not None else None
    at = cursor_time(spec, trial)
    lows, highs = [], []
    for body in scene_bodies(spec, trial.values):
        lo, hi = shape_extent(body.shape)
        places = []
        for tr in (traj, fix):
            if tr is not None and len(tr):
                places += _poses(tr, body.name, (at, float(tr.t[-1])))
        if not places:  # not moving: where it stands
            places = [np.asarray(body.position, dtype=float)]
        for p in places:
            if math.hypot(p[0], p[1]) <= SCENE_RADIUS:
                lows.append(p + lo)
                highs.append(p + hi)
    if not lows:
        return np.full(3, -MIN_RADIUS), np.full(3, MIN_RADIUS)
    return np.min(lows, axis=0), np.max(highs, axis=0)


def fit_distance(lo: np.ndarray, hi: np.ndarray, direction: np.ndarray, aspect: float = ASPECT) -> float:
    """The distance from the box's centre (its corners `lo`, `hi` relative to the centre),
    along the unit vector `direction` (towards the eye, not vertical), at which every corner of
    the box is inside a perspective view of FOV_Y_DEG by `aspect` (width / height), times
    MARGIN; at least that of a MIN_RADIUS sphere. A corner at depth a (towards the eye) and at
    offsets x, y across the view needs a distance of a + |y| / tan(fov_y / 2), and of
    a + |x| / (aspect tan(fov_y / 2))."""
    forward = np.asarray(direction, dtype=float)
    right = np.cross(forward, (0.0, 0.0, 1.0))
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    ty = math.tan(math.radians(FOV_Y_DEG) / 2.0)
    need = MIN_RADIUS / math.sin(math.radians(FOV_Y_DEG) / 2.0)
    for corner in np.array(np.meshgrid(*zip(lo, hi), indexing="ij")).reshape(3, -1).T:
        a, x, y = corner @ forward, corner @ right, corner @ up
        need = max(need, a + abs(y) / ty, a + abs(x) / (aspect * ty))
    return MARGIN * need


def fitted_eye(spec: TaskSpec, trial: TrialReview) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """(eye position, look target) of the trial's 3D view, metres: looking at the centre of
    `fitted_points`' box from the task's side, raised to MIN_ELEVATION_DEG at least, at the
    distance where the box fits the view (`fit_distance`)."""
    lo, hi = fitted_points(spec, trial)
    target = (lo + hi) / 2.0
    eye0, target0 = _eye(spec)
    d = np.asarray(eye0, dtype=float) - np.asarray(target0, dtype=float)
    horizontal = math.hypot(d[0], d[1])
    azimuth = math.atan2(d[0], -d[1]) if horizontal > 1e-9 else 0.0  # 0: from the robot's side (-y)
    elevation = max(math.atan2(d[2], horizontal), math.radians(MIN_ELEVATION_DEG))
    direction = np.array([math.sin(azimuth) * math.cos(elevation), -math.cos(azimuth) * math.cos(elevation), math.sin(elevation)])
    eye = target + fit_distance(lo - target, hi - target, direction) * direction
    return tuple(float(x) for x in eye), tuple(float(x) for x in target)
