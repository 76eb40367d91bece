"""A trial's time series as the review plots them: the failing body's height from its release,
as run and for the fix, whether the goal can still be reached, the moment it failed; and where
a plot's legend goes so that it covers neither that moment's marker nor, as far as it can, the
lines (pipeline.review.log logs and places them)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.review.content import TrialReview, action_bodies, release_index
from pipeline.review.replay import trial_failing_body
from pipeline.tasks import TaskSpec

# The legend's box as a fraction of a plot's width and height (two or three series named in
# one line each, on a pane of the 1600 x 1000 layout).
LEGEND_BOX = (0.5, 0.4)
CORNERS = ("RightTop", "LeftTop", "RightBottom", "LeftBottom")  # preferred first, on a tie
OUTCOME_RANGE = (-0.1, 1.1)  # the outcome plot's y axis
# The review's second timeline: a trial's sim_time minus the moment it failed (`cursor_time`),
# so that one cursor, at 0, shows every trial's tab at its own failure. The time panel opens on it.
FAILURE_TIMELINE = "since_failure"


@dataclass(frozen=True)
class TrialSeries:
    """The series of one trial (seconds since release; heights in cm)."""

    body: str
    t: np.ndarray  # the failing body's poses from its release
    height_cm: np.ndarray
    fix_t: np.ndarray | None
    fix_height_cm: np.ndarray | None
    t_all: np.ndarray  # the whole trial
    reachable: np.ndarray  # 1 while the goal can still be reached, then 0
    failed_k: int | None  # index into `t` of the moment it failed (None: it did not fail)


def trial_series(spec: TaskSpec, trial: TrialReview) -> TrialSeries | None:
    """The series of a trial (its re-simulation, else its recorded trajectory); None without
    either."""
    shown = trial_failing_body(spec, trial)
    if shown is None:
        return None
    traj, b, k0 = shown
    body = traj.bodies[b]
    t_all = np.asarray(traj.t, dtype=float)
    t, z = t_all[k0:], traj.positions[b, k0:, 2] * 100.0
    fix_t = fix_z = None
    if trial.fix is not None and body in trial.fix.trajectory.bodies:
        f = trial.fix.trajectory
        action = {name: i for i, name in action_bodies(spec).items()}.get(body)
        kf = release_index(f, trial.fix.action_ends, action)
        fix_t, fix_z = np.asarray(f.t, dtype=float)[kf:], f.positions[f.bodies.index(body), kf:, 2] * 100.0
    failed = trial.outcome is not None and bool(trial.outcome) not in set(spec.outcome.goal)
    decided = trial.replay.decided_s if trial.replay is not None else None
    if decided is None:
        decided = float(t_all[-1])
    decided = min(max(decided, float(t[0])), float(t_all[-1]))
    reachable = np.where(t_all < decided, 1.0, 0.0) if failed else np.ones_like(t_all)
    k = min(int(np.searchsorted(t, decided)), len(t) - 1) if failed else None
    return TrialSeries(body, t, z, fix_t, fix_z, t_all, reachable, k)


def cursor_time(spec: TaskSpec, trial: TrialReview) -> float:
    """The moment the review opens a trial at (seconds since release, the `sim_time` of the
    failure's marker): when it failed; a trial that did not fail, at rest (its last pose); 0
    without a trajectory. The review's `since_failure` timeline is `sim_time` minus this."""
    s = trial_series(spec, trial)
    if s is None:
        return 0.0
    if s.failed_k is not None:
        return float(s.t[s.failed_k])
    return float(s.t_all[-1])


def legend_corner(points: np.ndarray, marker: tuple[float, float] | None, x_range: tuple[float, float],
                  y_range: tuple[float, float], box: tuple[float, float] = LEGEND_BOX) -> str:
    """The corner (a rerun Corner2D name) of a plot spanning x_range by y_range whose legend box
    (`box`: fractions of the width and height) holds the fewest of `points` ((n, 2): x, y) and
    never the marker; CORNERS' order breaks ties."""
    (x0, x1), (y0, y1) = x_range, y_range
    w, h = max(x1 - x0, 1e-12), max(y1 - y0, 1e-12)
    p = np.asarray(points, dtype=float).reshape(-1, 2)
    fx, fy = (p[:, 0] - x0) / w, (p[:, 1] - y0) / h  # y up: 1 is the top

    def inside(name: str, x, y):
        right, top = name.startswith("Right"), name.endswith("Top")
        in_x = x >= 1 - box[0] if right else x <= box[0]
        in_y = y >= 1 - box[1] if top else y <= box[1]
        return in_x & in_y

    best, best_cost = CORNERS[0], None
    for name in CORNERS:
        if marker is not None and inside(name, (marker[0] - x0) / w, (marker[1] - y0) / h):
            continue
        cost = int(np.count_nonzero(inside(name, fx, fy)))
        if best_cost is None or cost < best_cost:
            best, best_cost = name, cost
    return best


def legend_corners(series: TrialSeries) -> tuple[str, str]:
    """The corners of the height plot's legend and of the outcome plot's (`legend_corner`, over
    the plotted lines and the failure's marker; the axes' ranges those of the data)."""
    ts = [series.t] + ([series.fix_t] if series.fix_t is not None else [])
    zs = [series.height_cm] + ([series.fix_height_cm] if series.fix_height_cm is not None else [])
    pts = np.column_stack([np.concatenate(ts), np.concatenate(zs)])
    k = series.failed_k
    x_range = (float(min(series.t_all[0], pts[:, 0].min())), float(max(series.t_all[-1], pts[:, 0].max())))
    height = legend_corner(pts, None if k is None else (series.t[k], series.height_cm[k]), x_range,
                           (float(pts[:, 1].min()), float(pts[:, 1].max())))
    outcome = legend_corner(np.column_stack([series.t_all, series.reachable]), None if k is None else (series.t[k], 0.0),
                            x_range, OUTCOME_RANGE)
    return height, outcome
