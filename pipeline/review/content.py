"""What a review holds and which trials it shows: the review's types, picking the trials,
joining their rows, trajectories and explanation records, and the values at the closest
solution. No rerun here (pipeline.review.log draws it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np

from pipeline.errors import ReviewError, SpecError, WhyfailError  # noqa: F401 - ReviewError is named here too
from pipeline.tasks import TaskSpec, get_task
from pipeline.tasks.views import BodyView
from pipeline.trajectory import Trajectory

# Where the 3D view's camera starts when the task's geometry sets no `EYE`: (eye, target), m.
# Task geometries put the eye on the robot's side (-y) looking along +y, so +x reads right
# and +y away ("front").
DEFAULT_EYE = ((0.0, -0.7, 0.5), (0.0, 0.0, 0.1))


@dataclass(frozen=True)
class TrialReview:
    """Everything shown for one trial: its row, trajectory (or None) and explanation record."""

    trial_id: str
    values: Mapping[str, Any]
    source: str = "sim"
    robot: str | None = None
    trajectory: Trajectory | None = None
    explanation: Mapping[str, Any] | None = None
    # Values at the closest solution (changed variables at their intervals' midpoints).
    solution_values: Mapping[str, Any] | None = None
    outcome: bool | None = None
    # The trial's row of the trials table (seed, profile, recording, sim_seconds...).
    row: Mapping[str, Any] | None = None
    # Re-simulation (`with_replays`): the trial to rest, and the corrected trial (the closest
    # solution realized with the same random stream), each with its outcome.
    replay: "Replay | None" = None
    fix: "Replay | None" = None


@dataclass(frozen=True)
class Review:
    """A whole review: the task, its trials, the outcome's CPT and the model's intervals
    (duck-typed: `.labels`, `.bounds(i)`, `.midpoint(i)`, `.unit`, as pipeline.causal has them)."""

    spec: TaskSpec
    trials: tuple[TrialReview, ...]
    cpt: Any = None  # a pipeline.review.cpt.OutcomeCPT
    intervals: Mapping[str, Any] = field(default_factory=dict)
    # Most search-tree nodes drawn per trial (None: all).
    max_tree_nodes: int | None = None


def _eye(spec: TaskSpec):
    """The task geometry's camera start (eye, look target), else DEFAULT_EYE."""
    try:
        return getattr(get_task(spec.name).geometry(), "EYE", DEFAULT_EYE)
    except SpecError:
        return DEFAULT_EYE


def action_bodies(spec: TaskSpec) -> dict[int, str]:
    """Action index -> the body that action releases, for a multi-action task whose geometry
    names them (`ACTION_BODIES`, in action order); empty otherwise."""
    if not spec.actions:
        return {}
    try:
        names = getattr(get_task(spec.name).geometry(), "ACTION_BODIES", ())
    except SpecError:
        return {}
    return {a.index: b for a, b in zip(spec.actions, names) if b in spec.bodies}


def release_index(traj: Trajectory, ends: Sequence[float], action: int | None) -> int:
    """Index of the first pose of `traj` after action `action` was released (action 1, or no
    action: the first pose; action i > 1 is released when action i-1 ends)."""
    if not action or action <= 1 or len(ends) < action - 1 or len(traj) == 0:
        return 0
    return min(int(np.searchsorted(np.asarray(traj.t, dtype=float), ends[action - 2], side="right")), len(traj) - 1)


def corrected_actions(spec: TaskSpec, explanation: Mapping[str, Any]) -> list[int]:
    """The actions whose variables the explanation's solution changes, in time order."""
    out = set()
    for v in explanation.get("changed") or ():
        try:
            a = spec.action_of(v)
        except (KeyError, ValueError, AttributeError):
            a = None
        if a is not None:
            out.add(a)
    return sorted(out)


def scene_bodies(spec: TaskSpec, values: Mapping[str, Any]) -> list[BodyView]:
    """The bodies of `spec`'s scene at the setup given by `values` (missing values: neutral)."""
    try:
        make = get_task(spec.name).geometry().bodies
    except SpecError as e:
        raise ReviewError(f"task {spec.name!r}: no review geometry ({e})") from None
    return make(values)


def _columns(table) -> dict[str, np.ndarray]:
    """Columns of a pyarrow Table or pandas DataFrame as numpy arrays."""
    if hasattr(table, "column_names"):  # pyarrow (via lists: its to_numpy imports pandas)
        return {c: np.asarray(table.column(c).to_pylist()) for c in table.column_names}
    return {c: table[c].to_numpy() for c in table.columns}


def _records(table) -> list[dict[str, Any]]:
    """Rows of a pyarrow Table, a pandas DataFrame or a list of dicts, as dicts."""
    if table is None:
        return []
    if hasattr(table, "to_pylist"):
        return table.to_pylist()
    if hasattr(table, "to_dict"):
        return table.to_dict("records") if len(table) else []
    return [dict(r) for r in table]


def trajectories_from_frame(df, bodies: Sequence[str] | None = None) -> dict[str, Trajectory]:
    """Trajectories by trial id from rows of the trajectories table (TRAJECTORIES_SCHEMA), a
    pyarrow Table or a pandas DataFrame.

    Bodies are ordered as `bodies` (the task spec's) when given; a body sampled at other times
    than the others is held at its last pose on the union of the sample times.
    """
    out: dict[str, Trajectory] = {}
    if df is None or len(df) == 0:
        return out
    cols = _columns(df)
    tid_all = cols["trial_id"].astype(str)
    body_all = cols["body"].astype(str)
    t_all = cols["t"].astype(float)
    xyz = np.column_stack([cols[c].astype(float) for c in ("x", "y", "z")])
    q = np.column_stack([cols[c].astype(float) for c in ("qx", "qy", "qz", "qw")])
    order = np.lexsort((t_all, body_all, tid_all))
    tids = tid_all[order]
    starts = np.flatnonzero(np.r_[True, tids[1:] != tids[:-1]])
    for s, e in zip(starts, np.r_[starts[1:], len(order)]):
        idx = order[s:e]
        present = set(body_all[idx])
        names = [b for b in (bodies or []) if b in present]
        names += sorted(present - set(names))
        t = np.unique(t_all[idx])
        pos = np.empty((len(names), len(t), 3))
        quat = np.empty((len(names), len(t), 4))
        for i, b in enumerate(names):
            ib = idx[body_all[idx] == b]
            tb = t_all[ib]
            k = np.clip(np.searchsorted(tb, t, side="right") - 1, 0, len(tb) - 1)
            pos[i] = xyz[ib][k]
            quat[i] = q[ib][k]
        out[str(tids[s])] = Trajectory(tuple(names), t, pos, quat)
    return out


def downsample(traj: Trajectory, rate_hz: float | None) -> Trajectory:
    """At most one pose per 1/rate_hz seconds (the first of each period, and the last pose)."""
    if not rate_hz or len(traj) < 3:
        return traj
    slot = np.floor(np.asarray(traj.t) * rate_hz + 1e-9).astype(np.int64)
    keep = np.flatnonzero(np.r_[True, slot[1:] != slot[:-1]])
    if keep[-1] != len(traj) - 1:
        keep = np.r_[keep, len(traj) - 1]
    return Trajectory(traj.bodies, traj.t[keep], traj.positions[:, keep], traj.quaternions[:, keep])


def select_trials(
    explanations: Sequence[Mapping[str, Any]],
    trial_ids: Sequence[str] | None = None,
    failures: int | None = None,
    sources: Sequence[str] | None = None,
) -> list[str]:
    """Trial ids to review: the given ids in their order, else the first `failures` explained
    failures whose source is in `sources`: those that kept their search tree first (the explain
    stage keeps it for real trials and trials with a trajectory), each group in file order.

    A record's `tree` may be the tree itself or just its node count."""
    if trial_ids:
        return list(dict.fromkeys(str(t) for t in trial_ids))
    ok = [e for e in explanations if e.get("trial_id") is not None and (not sources or e.get("source") in sources)]
    ok.sort(key=lambda e: not e.get("tree"))  # stable: file order within each group
    picked = [str(e["trial_id"]) for e in ok]
    picked = list(dict.fromkeys(picked))
    return picked if failures is None else picked[: max(failures, 0)]


def clean_record(record: Mapping[str, Any]) -> dict[str, Any]:
    """An explanation record read from Parquet made like its JSON line: the variables a struct
    leaves null (not in that record) dropped from `values`, `intervals`, the solution's, the
    other solutions' and the tree nodes' intervals."""

    def drop_none(d):
        return None if d is None else {k: v for k, v in d.items() if v is not None}

    out = dict(record)
    for key in ("values", "intervals", "solution_intervals"):
        if isinstance(out.get(key), Mapping):
            out[key] = drop_none(out[key])
    out["other_solutions"] = [{**o, "intervals": drop_none(o.get("intervals"))} for o in out.get("other_solutions") or []]
    out["tree"] = [{**n, "intervals": drop_none(n.get("intervals"))} for n in out.get("tree") or []]
    return out


def build_review(
    spec: TaskSpec,
    trial_ids: Sequence[str],
    trials,
    trajectories: Mapping[str, Trajectory],
    explanations: Sequence[Mapping[str, Any]],
    intervals: Mapping[str, Any] | None = None,
    cpt: Any = None,  # a pipeline.review.cpt.OutcomeCPT
    rate_hz: float | None = None,
    max_tree_nodes: int | None = None,
) -> Review:
    """Join the reviewed trials' rows (trials.parquet rows: a pyarrow Table, a DataFrame or
    dicts), their trajectories and explanation records into a Review, in the order of
    `trial_ids`.

    ReviewError names a requested trial found neither in the trials table nor the explanations.
    """
    by_id = {str(e["trial_id"]): e for e in explanations if e.get("trial_id") is not None}
    rows = {str(r["trial_id"]): r for r in _records(trials)}
    names = [v.name for v in spec.variables]
    out = []
    for tid in trial_ids:
        row, e = rows.get(tid), by_id.get(tid)
        if row is None and e is None:
            raise ReviewError(f"trial {tid!r} is in neither the trials table nor the explanations")
        values = {k: row[k] for k in names if row is not None and k in row}
        if e is not None:
            values = {**(e.get("values") or {}), **{k: v for k, v in values.items() if _present(v)}}
        traj = trajectories.get(tid)
        if traj is not None and row is not None and row.get("has_trajectory") is False:
            traj = None
        outcome = row.get(spec.outcome.name) if row is not None else (False if e is not None else None)
        out.append(
            TrialReview(
                trial_id=tid,
                values=values,
                source=next((str(r) for r in ((row or {}).get("source"), (e or {}).get("source")) if _present(r)), "sim"),
                robot=next((str(r) for r in ((row or {}).get("robot"), (e or {}).get("robot")) if _present(r)), None),
                trajectory=downsample(traj, rate_hz) if traj is not None else None,
                explanation=e,
                solution_values=solution_values(spec, values, e, intervals),
                outcome=None if outcome is None else bool(outcome),
                row=row,
            )
        )
    return Review(spec=spec, trials=tuple(out), cpt=cpt, intervals=dict(intervals or {}), max_tree_nodes=max_tree_nodes)


def _present(v: Any) -> bool:
    return v is not None and not (isinstance(v, float) and math.isnan(v))


@dataclass(frozen=True)
class Replay:
    """A trial re-simulated to rest (no early decision) at a fixed recording rate."""

    trajectory: Trajectory
    outcome: bool
    # The sampled values it ran with (for the corrected trial: the solution realized).
    values: Mapping[str, Any]
    # When the simulate stage decided the outcome (s since release; the recorded sim_seconds).
    decided_s: float | None = None
    # Whether the outcome equals the recorded one (None: nothing recorded to compare with).
    matches: bool | None = None
    # Multi-action tasks: when each action ended (s; its outcome decided, the next action
    # released then) and each action's outcome state (the spec's actions' outcome variables).
    action_ends: tuple[float, ...] = ()
    action_outcomes: tuple[Any, ...] = ()


def solution_values(
    spec: TaskSpec,
    values: Mapping[str, Any],
    explanation: Mapping[str, Any] | None,
    intervals: Mapping[str, Any] | None = None,
) -> dict[str, Any] | None:
    """The trial's values moved to the closest solution: each changed continuous variable at its
    solution interval's midpoint, each changed category to the solution's category. None when the
    explanation found no solution or an interval is unknown to the model."""
    e = explanation or {}
    if not e.get("found") or not e.get("changed"):
        return None
    sol = e.get("solution_intervals") or {}
    out = dict(values)
    for var in e["changed"]:
        label = sol.get(var)
        if label is None:
            return None
        try:
            v = spec.variable(var)
        except WhyfailError:
            return None
        if v.is_continuous:
            ivs = (intervals or {}).get(var)
            if ivs is None or str(label) not in tuple(ivs.labels):
                return None
            out[var] = float(ivs.midpoint(tuple(ivs.labels).index(str(label))))
        else:
            out[var] = str(label)
    # Measured variables follow from the setup: when the solution changes one, the cause the
    # experiment drew (a sampled knob) and the other measured values no longer hold.
    if any(spec.variable(v).is_measured for v in e["changed"]):
        for v in spec.variables:
            if v.name not in e["changed"] and (v.is_measured or not v.model):
                out.pop(v.name, None)
    return out

def _each(items, progress):
    """`items`, calling `progress(1)` (if given) as the work on each one is done."""
    for item in items:
        yield item
        if progress:
            progress(1)
