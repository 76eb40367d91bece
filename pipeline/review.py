"""Review failures in the rerun viewer: the one module that imports rerun.

One recording holds every reviewed trial, each under its own entity `trials/<trial_id>/`:

  world/table, world/axes, world/robot  the table top (z = 0) and labelled axis arrows (static)
  trials/<id>/world/<body>           the body's shape (static) and its pose over `sim_time`
                                     (seconds since release): the trial re-simulated to rest
                                     (`with_replays`), else the recorded trajectory, else the setup
  trials/<id>/world/ghost/<body>     the fix: translucent magenta bodies the closest solution
                                     moves, replaying the corrected re-simulation, labelled
                                     "fix: x3 y3, P = 0.86"; world/fix_arrow from the release
                                     pose to the corrected one
  trials/<id>/series/height/*        the moving body's height (cm): this trial, the fix, the
                                     moment it failed; series/outcome/*: the outcome over time
  trials/<id>/explanation            the explanation as markdown (sentence first)
  trials/<id>/tree/*                 the search tree drawn in 2D: edges, the path to the fix,
                                     nodes labelled with their configuration and P, a legend
  model/cpt                          P(outcome in X_goal | parents) as a tensor
  model/cpt_map/*                    its heat map (viridis) with axes and colour scale;
                                     cells/<id>: a trial's cell and its fix's
  model/legend, index                markdown: the CPT's axes; the list of reviewed trials

The default blueprint has an index tab and one tab per trial, each with views of its own.
Everything but the poses, the series and the event log is static.

Frame: world, metres, +x the robot's right, +y away from the robot, +z up; quaternions xyzw.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import re
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence
from urllib.parse import quote

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from pipeline.errors import WhyfailError
from pipeline.schema import RERUN_APP_ID, RERUN_TIMELINE, RERUN_TRIALS, RERUN_WORLD
from pipeline.tasks import TaskSpec
from pipeline.trajectory import Trajectory

MODEL_ROOT = "model"
INDEX_ENTITY = "index"

# --- geometry of the scenes (metres) ------------------------------------------------------
TABLE_HALF_SIZE = (0.3, 0.3, 0.001)

COLORS = {
    "Red": (214, 39, 40),
    "Blue": (31, 119, 180),
    "Green": (44, 160, 44),
    "Orange": (255, 127, 14),
}
NEUTRAL = (170, 170, 170)
GHOST_ALPHA = 70
TABLE_COLOR = (205, 190, 160)
# Where the 3D view's camera starts when the task's geometry sets no `EYE`: (eye, target), m.
# Task geometries put the eye on the robot's side (-y) looking along +y, so +x reads right
# and +y away ("front").
DEFAULT_EYE = ((0.0, -0.7, 0.5), (0.0, 0.0, 0.1))


class ReviewError(WhyfailError):
    """The inputs of a review do not fit together (a trial without a row, a bad record)."""


@dataclass(frozen=True)
class Shape:
    """A body's shape in its own frame: a box, a sphere or a triangle mesh."""

    kind: str  # "box" | "sphere" | "mesh"
    half_size: tuple[float, float, float] = (0.0, 0.0, 0.0)  # box and sphere, metres
    vertices: np.ndarray | None = None  # mesh: (n, 3) metres
    triangles: np.ndarray | None = None  # mesh: (m, 3) vertex indices


@dataclass(frozen=True)
class BodyView:
    """One body of a scene as the viewer draws it, with its pose at the trial's setup."""

    name: str
    shape: Shape
    color: tuple[int, int, int]
    position: tuple[float, float, float]
    quaternion: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)


@dataclass(frozen=True)
class OutcomeCPT:
    """P(outcome in X_goal | parents) over every parent configuration.

    p_goal has one axis per parent, in `parents` order, of length len(parent_states[i]).
    """

    outcome: str
    parents: tuple[str, ...]
    parent_states: tuple[tuple[str, ...], ...]
    p_goal: np.ndarray
    # Training rows per parent configuration (same shape); cells with none are drawn grey.
    support: np.ndarray | None = None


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
    cpt: OutcomeCPT | None = None
    intervals: Mapping[str, Any] = field(default_factory=dict)
    # Most search-tree nodes drawn per trial (None: all).
    max_tree_nodes: int | None = None


# --- scenes ---------------------------------------------------------------------------------
def _color(values: Mapping[str, Any], var: str) -> tuple[int, int, int]:
    return COLORS.get(str(values.get(var)), NEUTRAL)


def _num(values: Mapping[str, Any], var: str) -> float | None:
    try:
        f = float(values.get(var))
    except (TypeError, ValueError):
        return None
    return None if math.isnan(f) else f


def _eye(spec: TaskSpec):
    """The task geometry's camera start (eye, look target), else DEFAULT_EYE."""
    from pipeline.errors import SpecError
    from pipeline.tasks import get_task

    try:
        return getattr(get_task(spec.name).geometry(), "EYE", DEFAULT_EYE)
    except SpecError:
        return DEFAULT_EYE


# Public names for the task folders' geometry modules (`pipeline/tasks/<task>/geometry.py`).
body_color, number = _color, _num


def action_bodies(spec: TaskSpec) -> dict[int, str]:
    """Action index -> the body that action releases, for a multi-action task whose geometry
    names them (`ACTION_BODIES`, in action order); empty otherwise."""
    from pipeline.errors import SpecError
    from pipeline.tasks import get_task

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
    from pipeline.errors import SpecError
    from pipeline.tasks import get_task

    try:
        make = get_task(spec.name).geometry().bodies
    except SpecError as e:
        raise ReviewError(f"task {spec.name!r}: no review geometry ({e})") from None
    return make(values)


# --- inputs -----------------------------------------------------------------------------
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
    cpt: OutcomeCPT | None = None,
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


def outcome_cpt(model: Any) -> OutcomeCPT:
    """The outcome's CPT of a causal model (pipeline.causal.model.CausalModel: `outcome_cpt()`
    -> (parents, P(goal | parents) with one axis per parent), `states(var)`, `cpt(var).support`)."""
    spec = model.spec
    parents, p_goal = model.outcome_cpt()
    parents = tuple(parents)
    pstates = tuple(tuple(str(s) for s in model.states(v)) for v in parents)
    p_goal = np.asarray(p_goal, dtype=float)
    shape = tuple(len(s) for s in pstates)
    if p_goal.shape != shape:
        raise ReviewError(f"outcome CPT of {spec.outcome.name!r}: shape {p_goal.shape}, expected {shape}")
    support = None
    if hasattr(model, "cpt"):
        sup = getattr(model.cpt(spec.outcome.name), "support", None)
        if sup is not None and np.shape(sup) == shape:
            support = np.asarray(sup)
    return OutcomeCPT(spec.outcome.name, parents, pstates, p_goal, support)


# --- replay: the reviewed trials re-simulated to rest ---------------------------------------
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


def trial_number(trial_id: str) -> int | None:
    """k of a simulated trial id ``<task>-<profile>-s<seed>-<k:07d>`` (None if it has none)."""
    from pipeline.explain.closed_loop import trial_number as number

    try:
        return number(trial_id)
    except ValueError:
        return None


def with_replays(review: Review, rate_hz: float, physics_for=None, progress=None) -> Review:
    """The review with every simulated trial re-simulated in pybullet to rest, recording at
    `rate_hz`, from its row (sampled values, seed, physics of its recording or profile): the
    trial as run (its outcome checked against the recorded one) and, when the explanation has a
    solution, the corrected trial (the changed variables at their solution intervals' midpoints,
    measured ones through their knobs, as the closed loop does) with the same random stream.

    Deterministic: the same inputs give the same poses. Real trials and trials without a
    row, seed or trial number are left as they are. `physics_for(row, task)` defaults to the
    closed loop's (the run's physics from the recording, else the named profile).
    `progress(1)` is called as each trial is done (re-simulated or left as it is).
    """
    from pipeline.explain import closed_loop
    from pipeline.sim import Simulator
    from pipeline.sim.simulator import load_scene_module
    from pipeline.tasks import sample_values, trial_rng

    spec = review.spec
    physics_for = physics_for or closed_loop._physics_for
    scene_module = None
    sims: dict[str, Any] = {}
    out = []
    try:
        for t in _each(review.trials, progress):
            row, k = t.row, trial_number(t.trial_id)
            if t.source != "sim" or row is None or k is None or not _present(row.get("seed")):
                out.append(t)
                continue
            # The trial's own draws (the simulate stage's stream): they fill the values of
            # actions that were not attempted (null in the row), which a fix may reach.
            drawn = sample_values(spec, trial_rng(int(row["seed"]), k))
            if any(v.name not in drawn and (v.name not in row or not _present(row[v.name])) for v in spec.sampled_variables):
                out.append(t)
                continue
            physics = physics_for(row, spec.name)
            key = physics.model_dump_json()
            if key not in sims:
                sims[key] = Simulator(spec, physics, record_hz=rate_hz, early_exit=False)
            sim = sims[key]
            seed = int(row["seed"])

            def run(values: Mapping[str, Any]):
                rng = trial_rng(seed, k)
                sample_values(spec, rng)  # past the value draws, as the simulate stage
                return sim.run_trial(dict(values), rng, record=True)

            sampled = {v.name: row[v.name] if v.name in row and _present(row[v.name]) else drawn[v.name]
                       for v in spec.sampled_variables}
            res = run(sampled)
            recorded = row.get(spec.outcome.name)
            decided = float(row["sim_seconds"]) if _present(row.get("sim_seconds")) else None
            replay = Replay(
                res.trajectory, bool(res.outcome), sampled, decided,
                None if recorded is None else bool(res.outcome) == bool(recorded),
                tuple(res.action_end_seconds), tuple(res.values.get(a.outcome) for a in spec.actions),
            )
            fix = None
            e = t.explanation or {}
            if e.get("found") and e.get("changed") and e.get("solution_intervals"):
                if scene_module is None:
                    scene_module = load_scene_module(spec.scene)
                try:
                    new = closed_loop.realize(
                        spec, review.intervals, {**row, **sampled}, e["solution_intervals"], e["changed"], "midpoint",
                        np.random.default_rng(0), scene_module,
                    )
                except (KeyError, ValueError):  # an interval the model does not know
                    new = None
                if new is not None:
                    fr = run(new)
                    fix = Replay(fr.trajectory, bool(fr.outcome), new, action_ends=tuple(fr.action_end_seconds),
                                 action_outcomes=tuple(fr.values.get(a.outcome) for a in spec.actions))
            out.append(dataclasses.replace(t, replay=replay, fix=fix))
    finally:
        for s in sims.values():
            s.close()
    return dataclasses.replace(review, trials=tuple(out))


def moving_body(traj: Trajectory) -> int:
    """Index of the body that moves most (largest range of height) in a trajectory."""
    z = np.asarray(traj.positions)[:, :, 2]
    return int(np.argmax(z.max(axis=1) - z.min(axis=1))) if len(traj) else 0


# --- text ---------------------------------------------------------------------------------
def _fmt_value(spec: TaskSpec, var: str, value: Any) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "not recorded"
    try:
        v = spec.variable(var)
    except WhyfailError:
        return str(value)
    if v.is_continuous and v.unit == "m":
        return f"{float(value) * 100:.2f} cm"
    if v.is_continuous:
        return f"{float(value):.3g}"
    return str(value)


def _fmt_p(p: Any) -> str:
    try:
        return f"{float(p):.3f}"
    except (TypeError, ValueError):
        return "–"


def _fmt_interval(var: str, iv: Any, intervals: Mapping[str, Any] | None = None) -> str:
    """An interval label as the paper prints it, with its range when the model's intervals are
    known: "z4 (3.2, 4.6] cm"; a category prints as itself."""
    if iv is None:
        return "–"
    label = str(iv)
    ivs = (intervals or {}).get(var)
    if ivs is None or label not in tuple(ivs.labels):
        return label
    i = tuple(ivs.labels).index(label)
    lo, hi = ivs.bounds(i)
    factor, unit = (100.0, "cm") if getattr(ivs, "unit", "m") == "m" else (1.0, getattr(ivs, "unit", ""))
    opening = "[" if i == 0 else "("
    return f"{label} {opening}{lo * factor:.1f}, {hi * factor:.1f}] {unit}".rstrip()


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


def short_id(trial_id: str) -> str:
    """The short name of a trial: its number (`0000007` of `<task>-default-s0-0000007`),
    else the id's last 12 characters."""
    m = re.search(r"(\d+)$", str(trial_id))
    return m.group(1) if m else str(trial_id)[-12:]


def tab_name(trial: TrialReview) -> str:
    """A tab's title: `#0000007 P0.43` (the trial's number and P(success) now), short enough
    for 20 tabs in a row."""
    p = (trial.explanation or {}).get("p_now")
    return f"#{short_id(trial.trial_id)}" + (f" P{float(p):.2f}" if p is not None else "")


def configuration(states: Mapping[str, Any], order: Sequence[str] | None = None) -> str:
    """A configuration as its states in a row: `x3 y3` (in `order`, then the rest)."""
    keys = [k for k in (order or []) if k in states] + [k for k in states if k not in set(order or [])]
    return " ".join(str(states[k]) for k in keys if states.get(k) is not None)


def _relevant(spec: TaskSpec, e: Mapping[str, Any]) -> list[str]:
    """The variables a record's search moved over (its tree root's), in spec order."""
    tree = e.get("tree") or []
    keys = set((tree[0].get("intervals") or {}) if tree else (e.get("changed") or []))
    return [v.name for v in spec.model_variables if v.name in keys] or list(e.get("changed") or [])


def fix_label(spec: TaskSpec, e: Mapping[str, Any]) -> str | None:
    """The ghost's label: `fix: x3 y3, P = 0.86` (the closest solution's configuration of the
    variables the search moved, and its P(success)); None without a solution."""
    if not e.get("found") or not e.get("solution_intervals"):
        return None
    sol = e["solution_intervals"]
    names = _relevant(spec, e)
    return f"fix: {configuration({k: sol.get(k) for k in names}, names)}, P = {float(e.get('p_solution') or 0):.2f}"


def outcome_text(spec: TaskSpec, trial: TrialReview) -> str:
    """What the outcome was, in words: the goal, whether it was reached, when it was decided and
    where the moving body came to rest (from the re-simulation)."""
    o = spec.outcome
    goal = " or ".join(str(g) for g in o.goal)
    words = getattr(o, "success_words", None) or f"{o.name} = {goal}"
    if trial.outcome is None:
        text = f"Outcome not recorded (the goal is {o.name} = {goal}: {words})."
    elif bool(trial.outcome) in set(o.goal):
        text = f"**Succeeded**: {words} ({o.name} = {trial.outcome})."
    else:
        text = f"**Failed**: {o.name} = {trial.outcome}; the goal was {o.name} = {goal}, i.e. *{words}*, and it did not happen."
    r = trial.replay
    if r is not None:
        if r.decided_s is not None and trial.outcome is not None:
            text += f" The simulation decided it {r.decided_s:.2f} s after release."
        b = moving_body(r.trajectory)
        z0, z1 = r.trajectory.positions[b, 0, 2], r.trajectory.positions[b, -1, 2]
        text += (
            f" Re-simulated to rest ({r.trajectory.duration:.2f} s): {r.trajectory.bodies[b]} fell from "
            f"{z0 * 100:.1f} cm to {z1 * 100:.1f} cm above the table"
        )
        text += (
            "; the same outcome as recorded." if r.matches
            else ("." if r.matches is None else f"; **outcome {r.outcome} differs from the recorded one**.")
        )
    return text


def explanation_markdown(spec: TaskSpec, trial: TrialReview, intervals: Mapping[str, Any] | None = None) -> str:
    """The explanation of one trial as markdown, most important first: the sentence (a
    heading), P(success) now and at the solution, the other minimal solutions, the outcome
    in words; then the values and intervals and the search statistics."""
    e = trial.explanation or {}
    who = f"{trial.source}" + (f", robot {trial.robot}" if trial.robot else "")
    outcome = {True: "succeeded", False: "failed", None: "outcome unknown"}[trial.outcome]
    sentence = e.get("sentence") or ""
    if not sentence and e and not e.get("found", True):
        sentence = f"No parametrization reaches epsilon; the best P(success) found was {_fmt_p(e.get('best_p'))}."
    lines = [f"# {sentence}" if sentence else f"# Trial {short_id(trial.trial_id)} {outcome}", ""]
    if e:
        changed = list(e.get("changed") or [])
        sol = e.get("solution_intervals") or {}
        ivals = e.get("intervals") or {}
        if e.get("found") and changed:
            moves = ", ".join(f"**{v}** {ivals.get(v, '–')} → {sol.get(v, '–')}" for v in changed)
            lines += [f"**P(success) {_fmt_p(e.get('p_now'))} → {_fmt_p(e.get('p_solution'))}** by moving {moves}.", ""]
        else:
            lines += [f"**P(success) now {_fmt_p(e.get('p_now'))}**; no solution.", ""]
        lines += [
            f"- P(success) now: **{_fmt_p(e.get('p_now'))}**",
            f"- P(success) at the closest solution: **{_fmt_p(e.get('p_solution'))}**",
        ]
        if trial.fix is not None:
            lines.append(
                f"- The fix re-simulated (same release, the changed variables at their intervals' midpoints): "
                f"**{'succeeded' if bool(trial.fix.outcome) in set(spec.outcome.goal) else 'failed'}** (the ghost)."
            )
        others = e.get("other_solutions") or []
        lines += ["", f"**Other minimal solutions ({len(others)})**" + (":" if others else ": none"), ""]
        for o in others:
            ch = ", ".join(
                f"{v} → {_fmt_interval(v, (o.get('intervals') or {}).get(v), intervals)}" for v in (o.get("changed") or [])
            )
            lines.append(f"- P = {_fmt_p(o.get('p'))}: {ch}. {o.get('sentence') or ''}".rstrip())
        lines.append("")
    lines += [outcome_text(spec, trial), ""]
    if trial.trajectory is None and trial.replay is None:
        lines += ["_No recorded trajectory: the 3D view shows the setup._", ""]
    lines += [f"Trial `{trial.trial_id}` ({who}): **{spec.name}**, {outcome}.", ""]
    if not e:
        lines += ["_No explanation record for this trial._"]
        return "\n".join(lines) + "\n"
    values = e.get("values") or trial.values
    ivals = e.get("intervals") or {}
    sol = e.get("solution_intervals") or {}
    changed = set(e.get("changed") or [])
    outside = set(e.get("outside_range") or [])
    lines += ["| variable | value | interval | closest solution |", "|---|---|---|---|"]
    for var in [v.name for v in spec.model_variables]:
        if var not in values and var not in ivals:
            continue
        val = _fmt_value(spec, var, values.get(var))
        if var in outside:
            val += " (outside the trained range)"
        now = _fmt_interval(var, ivals.get(var), intervals)
        then = _fmt_interval(var, sol.get(var), intervals) if var in sol else now
        if var in changed:
            now, then = f"**{now}**", f"**{then}** (changed)"
        lines.append(f"| {var} | {val} | {now} | {then} |")
    if e.get("nodes_expanded") is not None:
        ms = e.get("search_ms")
        tree = e.get("tree") or []
        lines += [
            "",
            f"Search: {e['nodes_expanded']} nodes expanded"
            + (f" in {float(ms):.2f} ms" if ms is not None else "")
            + (f", {len(tree)} in the tree" if tree else "")
            + ".",
        ]
    return "\n".join(lines) + "\n"


def index_markdown(spec: TaskSpec, trials: Sequence[TrialReview]) -> str:
    """The reviewed trials, one full sentence each, their ids linking to their entities."""
    lines = [
        f"# {spec.name}: {len(trials)} trial(s) under review",
        "",
        "Each trial has its own tab (named by its number and P(success) now); the ids below select "
        "the trial's entities. Press play on the timeline (`sim_time`) to replay a trial.",
        "",
    ]
    for t in trials:
        e = t.explanation or {}
        link = f"[#{short_id(t.trial_id)}](recording://{trial_root(t.trial_id)})"
        p = f"P {_fmt_p(e.get('p_now'))} → {_fmt_p(e.get('p_solution'))}" if e.get("found") else f"P {_fmt_p(e.get('p_now'))}"
        lines.append(f"- {link} ({t.source}, `{t.trial_id}`), {p}: {e.get('sentence') or 'no explanation record.'}")
    return "\n".join(lines) + "\n"


# --- the search tree ------------------------------------------------------------------------
# Okabe-Ito colours (told apart with every common colour-vision deficiency).
TREE_COLORS = {
    "failure": (213, 94, 0),
    "path": (230, 159, 0),
    "fix": (0, 158, 115),
    "solution": (86, 180, 233),
    "expanded": (0, 114, 178),
    "unsupported": (160, 160, 160),
}
TREE_LEGEND = (
    ("failure", "the failure (root)"),
    ("path", "on the path to the fix"),
    ("fix", "closest solution (the fix)"),
    ("solution", "other solution"),
    ("expanded", "expanded"),
    ("unsupported", "too little training data"),
)
# Tree drawing units: horizontal distance of neighbouring leaves, vertical of depths.
TREE_DX, TREE_DY = 170.0, 80.0


def tree_layout(tree: Sequence[Mapping[str, Any]]) -> dict[str, tuple[float, float]]:
    """A tidy top-down layout: depth on y (down, TREE_DY a level); leaves side by side
    TREE_DX apart in depth-first order; a parent centred over its first and last child, so
    children sit under their parent and no edges cross."""
    ids = [str(n["id"]) for n in tree]
    known = set(ids)
    children: dict[str, list[str]] = {i: [] for i in ids}
    roots = []
    for n in tree:
        p = None if n.get("parent") is None else str(n["parent"])
        if p is None or p not in known or p == str(n["id"]):
            roots.append(str(n["id"]))
        else:
            children[p].append(str(n["id"]))
    pos: dict[str, tuple[float, float]] = {}
    next_leaf = 0

    def place(i: str, depth: int) -> float:
        nonlocal next_leaf
        kids = [c for c in children[i] if c not in pos]
        pos[i] = (0.0, depth * TREE_DY)  # claimed: guards against cycles
        if not kids:
            x = next_leaf * TREE_DX
            next_leaf += 1
        else:
            xs = [place(c, depth + 1) for c in kids]
            x = (xs[0] + xs[-1]) / 2
        pos[i] = (x, depth * TREE_DY)
        return x

    for r in roots:
        place(r, 0)
    for i in ids:  # unreachable nodes (a cycle without a root): a row of their own
        if i not in pos:
            place(i, 0)
    return {i: pos[i] for i in ids}


def closest_solution_node(explanation: Mapping[str, Any]) -> str | None:
    """Id of the tree node that is the explanation's closest solution: the solution node whose
    states match the solution intervals, else the first solution node in breadth-first order."""
    tree = list(explanation.get("tree") or [])
    sol = explanation.get("solution_intervals") or {}
    changed = list(explanation.get("changed") or [])
    for n in tree:
        states = n.get("intervals") or {}
        if n.get("solution") and changed and all(str(states.get(v)) == str(sol.get(v)) for v in changed):
            return str(n["id"])
    return next((str(n["id"]) for n in tree if n.get("solution")), None)


def path_to(tree: Sequence[Mapping[str, Any]], node: str | None) -> list[str]:
    """Ids from the root to `node` (empty if it is not in the tree)."""
    by_id = {str(n["id"]): n for n in tree}
    path: list[str] = []
    cur = by_id.get(str(node)) if node is not None else None
    while cur is not None and str(cur["id"]) not in path:
        path.append(str(cur["id"]))
        p = cur.get("parent")
        cur = by_id.get(str(p)) if p is not None else None
    return path[::-1]


def prune_tree(tree: Sequence[Mapping[str, Any]], max_nodes: int | None) -> list[Mapping[str, Any]]:
    """At most `max_nodes` nodes of a search tree for drawing: the first ones in breadth-first
    (id) order, plus every solution node and its ancestors, so the path to each solution stays."""
    tree = list(tree)
    if max_nodes is None or len(tree) <= max_nodes:
        return tree
    by_id = {str(n["id"]): n for n in tree}
    keep = {str(n["id"]) for n in tree[:max_nodes]}
    for n in tree:
        if not n.get("solution"):
            continue
        cur: Mapping[str, Any] | None = n
        # A parent's id is below its children's (breadth-first), so a kept node's path is kept.
        while cur is not None and str(cur["id"]) not in keep:
            keep.add(str(cur["id"]))
            parent = cur.get("parent")
            cur = by_id.get(str(parent)) if parent is not None else None
    return [n for n in tree if str(n["id"]) in keep]


@dataclass(frozen=True)
class TreeDrawing:
    """A search tree ready to draw in 2D: nodes, edges, the path to the fix, bounds."""

    ids: list[str]
    positions: list[tuple[float, float]]
    labels: list[str]
    kinds: list[str]  # keys of TREE_COLORS
    edges: list[tuple[str, str]]
    path: list[str]  # root .. closest solution
    x_range: tuple[float, float]
    y_range: tuple[float, float]


def tree_drawing(spec: TaskSpec, explanation: Mapping[str, Any], max_nodes: int | None = None) -> TreeDrawing | None:
    """The tree of a record laid out (`tree_layout`), each node labelled with its full
    configuration and P, coloured by its kind, with the path from the failure to the closest
    solution; bounds that fit the tree and its legend. None without a tree."""
    tree = prune_tree(explanation.get("tree") or [], max_nodes)
    if not tree:
        return None
    ids = [str(n["id"]) for n in tree]
    known = set(ids)
    fix = closest_solution_node(explanation)
    path = path_to(tree, fix)
    on_path = set(path)
    names = _relevant(spec, explanation)
    pos = tree_layout(tree)
    labels, kinds = [], []
    for n in tree:
        i = str(n["id"])
        root = n.get("parent") is None or str(n.get("parent")) not in known
        conf = configuration(n.get("intervals") or {}, names)
        labels.append(f"{'failure ' if root else ('fix ' if i == fix else '')}{conf} P={_fmt_p(n.get('p'))[:4]}")
        if root:
            kinds.append("failure")
        elif i == fix:
            kinds.append("fix")
        elif i in on_path:
            kinds.append("path")
        elif n.get("solution"):
            kinds.append("solution")
        elif n.get("supported") is False:
            kinds.append("unsupported")
        else:
            kinds.append("expanded")
    edges = [(str(n["parent"]), str(n["id"])) for n in tree if n.get("parent") is not None and str(n["parent"]) in known]
    xs = [p[0] for p in pos.values()]
    ys = [p[1] for p in pos.values()]
    # The legend: two columns under the tree (labels are drawn at a fixed size on screen).
    rows = -(-len(TREE_LEGEND) // 2)
    x_range = (min(xs) - 0.75 * TREE_DX, max(max(xs), min(xs) + 3.0 * TREE_DX) + 0.75 * TREE_DX)
    y_range = (min(ys) - 0.6 * TREE_DY, max(ys) + (0.9 + 0.45 * rows) * TREE_DY)
    return TreeDrawing(ids, [pos[i] for i in ids], labels, kinds, edges, path, x_range, y_range)


def log_tree(rec: rr.RecordingStream, root: str, drawing: TreeDrawing) -> None:
    """A tree drawing under `root` (a 2D space, y down): edges, the path, nodes, the legend."""
    pos = dict(zip(drawing.ids, drawing.positions))
    rec.log(
        f"{root}/edges",
        rr.LineStrips2D([[pos[a], pos[b]] for a, b in drawing.edges] or [[(0, 0), (0, 0)]],
                        colors=[(150, 150, 150)], radii=[1.2], draw_order=1.0),
        static=True,
    )
    steps = list(zip(drawing.path[:-1], drawing.path[1:]))
    if steps:
        rec.log(
            f"{root}/path",
            rr.LineStrips2D([[pos[a], pos[b]] for a, b in steps], colors=[TREE_COLORS["path"]], radii=[4.0], draw_order=2.0),
            static=True,
        )
    radius = {"failure": 11.0, "fix": 12.0, "path": 9.0, "solution": 9.0, "expanded": 7.0, "unsupported": 6.0}
    rec.log(
        f"{root}/nodes",
        rr.Points2D(
            drawing.positions,
            radii=[radius[k] for k in drawing.kinds],
            colors=[TREE_COLORS[k] for k in drawing.kinds],
            labels=drawing.labels,
            show_labels=True,
            draw_order=3.0,
        ),
        static=True,
    )
    rows = -(-len(TREE_LEGEND) // 2)
    x0 = drawing.x_range[0] + 0.8 * TREE_DX  # room for the first column's labels (centred on the point)
    y0 = max(p[1] for p in drawing.positions) + 0.9 * TREE_DY
    rec.log(
        f"{root}/legend",
        rr.Points2D(
            [(x0 + (k // rows) * 1.6 * TREE_DX, y0 + (k % rows) * 0.45 * TREE_DY) for k in range(len(TREE_LEGEND))],
            radii=[7.0],
            colors=[TREE_COLORS[k] for k, _ in TREE_LEGEND],
            labels=[text for _, text in TREE_LEGEND],
            show_labels=True,
            draw_order=3.0,
        ),
        static=True,
    )


# --- CPT ----------------------------------------------------------------------------------
# matplotlib's viridis at 11 even steps (colour-blind safe, monotone in lightness).
VIRIDIS = np.array(
    [(68, 1, 84), (72, 36, 117), (65, 68, 135), (53, 95, 141), (42, 120, 142), (33, 145, 140),
     (34, 168, 132), (68, 191, 112), (122, 209, 81), (189, 223, 38), (253, 231, 37)],
    dtype=float,
)
CPT_CELL = 24  # pixels a cell of the heat map


def viridis(p: np.ndarray) -> np.ndarray:
    """RGB (uint8) of values in [0, 1] on the viridis map (linear between its 11 anchors)."""
    p = np.clip(np.nan_to_num(np.asarray(p, dtype=float), nan=0.0), 0.0, 1.0)
    x = np.linspace(0.0, 1.0, len(VIRIDIS))
    rgb = np.stack([np.interp(p, x, VIRIDIS[:, c]) for c in range(3)], axis=-1)
    return np.rint(rgb).astype(np.uint8)


def _cpt_grid(cpt: OutcomeCPT) -> tuple[np.ndarray, np.ndarray]:
    """P and 'unseen' as 2D grids: rows the configurations of all parents but the last (first
    parent slowest), columns the last parent's states."""
    p = np.asarray(cpt.p_goal, dtype=float)
    p2 = p.reshape(1, 1) if p.ndim == 0 else p.reshape(-1, p.shape[-1])
    unseen = np.isnan(p2)
    if cpt.support is not None:
        unseen |= np.asarray(cpt.support).reshape(p2.shape) == 0
    return p2, unseen


def cpt_heatmap(cpt: OutcomeCPT, cell: int = CPT_CELL) -> np.ndarray:
    """An RGB image of P(goal | parents) (`_cpt_grid`'s rows and columns, `cell` pixels each)
    on the viridis map; configurations never seen in training grey."""
    p2, unseen = _cpt_grid(cpt)
    rgb = viridis(p2)
    rgb[unseen] = NEUTRAL
    return np.repeat(np.repeat(rgb, cell, axis=0), cell, axis=1)


def cpt_cell(cpt: OutcomeCPT, states: Mapping[str, Any]) -> tuple[int, int] | None:
    """(row, column) of the heat map holding the parents' `states` (None if one is unknown)."""
    if not cpt.parents:
        return (0, 0)
    idx = []
    for par, sts in zip(cpt.parents, cpt.parent_states):
        s = states.get(par)
        if s is None or str(s) not in sts:
            return None
        idx.append(sts.index(str(s)))
    row = 0
    for i, sts in zip(idx[:-1], cpt.parent_states[:-1]):
        row = row * len(sts) + i
    return row, idx[-1]


def _row_labels(cpt: OutcomeCPT) -> list[str]:
    import itertools

    if len(cpt.parents) <= 1:
        return [cpt.outcome if not cpt.parents else ""]
    return [" ".join(c) for c in itertools.product(*cpt.parent_states[:-1])]


def cpt_bounds(cpt: OutcomeCPT, cell: int = CPT_CELL) -> tuple[tuple[float, float], tuple[float, float]]:
    """2D bounds (x, y) that fit the heat map, its axis labels and the colour scale."""
    p2, _ = _cpt_grid(cpt)
    rows, cols = p2.shape
    return (-3.4 * cell, (cols + 4.2) * cell), (-2.0 * cell, max(rows, 3) * cell + 1.6 * cell)


def log_cpt(rec: rr.RecordingStream, root: str, cpt: OutcomeCPT, cell: int = CPT_CELL) -> None:
    """The heat map with its axes (the parents' states), a colour scale and the grey
    'no data' swatch, under `root` (a 2D space, pixels, y down)."""
    p2, _ = _cpt_grid(cpt)
    rows, cols = p2.shape
    img = cpt_heatmap(cpt, cell)
    rec.log(f"{root}/image", rr.Image(img), static=True)
    # Colour scale: a bar one cell wide, 1 at the top, 0 at the bottom, then the grey swatch.
    h = max(rows, 3) * cell
    bar = viridis(np.linspace(1.0, 0.0, h))[:, None, :].repeat(cell // 2, axis=1)
    bx = (cols + 1) * cell
    rec.log(f"{root}/scale", rr.Image(bar), rr.Transform3D(translation=(bx, 0.0, 0.0)), static=True)
    rec.log(
        f"{root}/no_data",
        rr.Boxes2D(mins=[(bx, h + 0.3 * cell)], sizes=[(cell // 2, cell * 0.6)], colors=[NEUTRAL], labels=["no data"]),
        static=True,
    )
    texts, points = [], []
    last = cpt.parents[-1] if cpt.parents else cpt.outcome
    for c, s in enumerate(cpt.parent_states[-1] if cpt.parents else [""]):
        texts.append(s), points.append(((c + 0.5) * cell, -0.45 * cell))
    texts.append(f"{last} →"), points.append((cols * cell / 2, -1.35 * cell))
    for r, s in enumerate(_row_labels(cpt)):
        texts.append(s), points.append((-0.9 * cell, (r + 0.5) * cell))
    if len(cpt.parents) > 1:
        texts.append(" ".join(cpt.parents[:-1]) + " ↓"), points.append((-2.4 * cell, -0.45 * cell))
    for v in (1.0, 0.5, 0.0):
        texts.append(f"{v:.1f}"), points.append((bx + 1.4 * cell, (1 - v) * h))
    texts.append(f"P({cpt.outcome})"), points.append((bx + 0.25 * cell, -0.45 * cell))
    rec.log(
        f"{root}/labels",
        rr.Points2D(points, radii=[0.01], colors=[(90, 90, 90)], labels=texts, show_labels=True),
        static=True,
    )


def cpt_legend(cpt: OutcomeCPT) -> str:
    """Markdown naming the CPT's axes and the states along each."""
    lines = [f"# P({cpt.outcome} in X_goal | {', '.join(cpt.parents) or '∅'})", ""]
    if cpt.parents:
        lines.append(
            "Heat map: one column per state of the last parent, one row per configuration of the "
            "others (first parent slowest); viridis from 0 (dark purple) to 1 (yellow); grey: never "
            "seen in training. In a trial's tab the white box is the trial's cell, the green one the fix's."
        )
        lines.append("")
    for par, states in zip(cpt.parents, cpt.parent_states):
        lines.append(f"- **{par}**: {', '.join(states)}")
    return "\n".join(lines) + "\n"


# --- logging ------------------------------------------------------------------------------
GHOST_COLOR = (204, 0, 204)  # magenta: unlike any body colour (red, blue, green, orange, table)
GHOST_SOLID_ALPHA = 150  # of the transparent fill's edges; the fill itself is see-through
CPT_ROOT = f"{MODEL_ROOT}/cpt_map"


def trial_root(trial_id: str) -> str:
    """Entity path of one trial: trials/<trial_id> (the id escaped as one path part)."""
    return f"{RERUN_TRIALS}/{rr.escape_entity_path_part(str(trial_id))}"


def _shape_archetype(shape: Shape, color: tuple[int, ...], ghost: bool = False, label: str | None = None):
    """The archetype drawing `shape`: solid and opaque, or for a ghost a translucent fill with
    its edges drawn (a mesh: its outline alone)."""
    if shape.kind == "mesh":
        if ghost:
            return rr.LineStrips3D(mesh_wireframe(shape.vertices), colors=[(*color[:3], 220)], radii=[0.0012],
                                   labels=[label] if label else None, show_labels=bool(label))
        return rr.Mesh3D(
            vertex_positions=shape.vertices,
            triangle_indices=shape.triangles,
            vertex_normals=vertex_normals(shape.vertices, shape.triangles),
            albedo_factor=(*color[:3], 255),
        )
    return _solid(shape.kind, tuple(shape.half_size), (*color[:3], GHOST_SOLID_ALPHA if ghost else 255), ghost, label)


@functools.lru_cache(maxsize=256)
def _solid(kind: str, half_size: tuple[float, float, float], rgba: tuple[int, int, int, int], ghost: bool, label: str | None = None):
    # Building an archetype costs ~1 ms; the few distinct boxes and spheres are made once.
    labels = [label] if label else None
    fill = "transparentfillmajorwireframe" if ghost else "solid"
    if kind == "box":
        return rr.Boxes3D(half_sizes=[half_size], colors=[rgba], fill_mode=fill, radii=[0.0009] if ghost else None,
                          labels=labels, show_labels=bool(label))
    return rr.Ellipsoids3D(half_sizes=[half_size], colors=[rgba], fill_mode=fill, line_radii=[0.0007] if ghost else None,
                           labels=labels, show_labels=bool(label))


def vertex_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Unit vertex normals of a triangle mesh: the area-weighted mean of the faces' normals."""
    v = np.asarray(vertices, dtype=np.float64)
    t = np.asarray(triangles, dtype=np.int64)
    face = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, t[:, k], face)
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    return (n / np.where(norm > 0, norm, 1.0)).astype(np.float32)


def mesh_wireframe(vertices: np.ndarray, rings: int = 4, meridians: int = 8) -> list[np.ndarray]:
    """Line strips outlining a surface of revolution about +z: its widest (rim) circle and a few
    lower circles, and `meridians` profile lines from the axis to the rim."""
    v = np.asarray(vertices, dtype=np.float64)
    r = np.hypot(v[:, 0], v[:, 1])
    rim_r = float(r.max())
    strips = []
    theta = np.linspace(0.0, 2 * math.pi, 49)
    # Profile: the highest vertex at each radius (the inner surface), from the axis out.
    radii = np.unique(np.round(r, 6))
    prof = np.array([[x, v[np.isclose(r, x, atol=1e-6), 2].max()] for x in radii])
    for frac in np.linspace(1.0, 0.25, rings):
        rad = frac * rim_r
        z = float(np.interp(rad, prof[:, 0], prof[:, 1]))
        strips.append(np.column_stack([rad * np.cos(theta), rad * np.sin(theta), np.full_like(theta, z)]))
    for a in np.linspace(0.0, 2 * math.pi, meridians, endpoint=False):
        strips.append(np.column_stack([prof[:, 0] * math.cos(a), prof[:, 0] * math.sin(a), prof[:, 1]]))
    return [s.astype(np.float32) for s in strips]


def log_scene(rec: rr.RecordingStream) -> None:
    """The static world: axes convention, the table top and labelled axis arrows on it."""
    rec.log("/", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    rec.log(
        f"{RERUN_WORLD}/table",
        rr.Boxes3D(
            half_sizes=[TABLE_HALF_SIZE],
            centers=[(0.0, 0.0, -TABLE_HALF_SIZE[2])],
            colors=[TABLE_COLOR],
            fill_mode="solid",
        ),
        static=True,
    )
    h = TABLE_HALF_SIZE[0]
    o = (-0.45 * h, 0.25 * h, 0.0005)  # back left, clear of the bodies and of the camera
    n = 0.2 * h
    rec.log(
        f"{RERUN_WORLD}/axes",
        rr.Arrows3D(
            origins=[o, o, o],
            vectors=[(n, 0, 0), (0, n, 0), (0, 0, n)],
            colors=[(213, 94, 0), (0, 158, 115), (0, 114, 178)],
            radii=[0.0015],
            labels=["+x right", "+y front (away from the robot)", "+z up"],
            show_labels=True,
        ),
        static=True,
    )
    rec.log(
        f"{RERUN_WORLD}/robot",
        rr.Points3D([(0.0, -0.95 * h, 0.002)], radii=[0.003], colors=[(90, 90, 90)], labels=["robot side"], show_labels=True),
        static=True,
    )


def log_trajectory_columns(rec: rr.RecordingStream, root: str, traj: Trajectory, bodies: Sequence[str] | None = None) -> None:
    """All poses of a trajectory with one send_columns call per body (sim_time in seconds);
    only `bodies` when given."""
    t = np.asarray(traj.t, dtype=float)
    for b, body in enumerate(traj.bodies):
        if bodies is not None and body not in bodies:
            continue
        rec.send_columns(
            f"{root}/{rr.escape_entity_path_part(body)}",
            indexes=[rr.TimeColumn(RERUN_TIMELINE, duration=t)],
            columns=rr.Transform3D.columns(
                translation=np.asarray(traj.positions[b], dtype=np.float32),
                quaternion=np.asarray(traj.quaternions[b], dtype=np.float32),
            ),
        )


def log_trajectory_rows(rec: rr.RecordingStream, root: str, traj: Trajectory) -> None:
    """The same poses with one log call per pose (the slow way; kept for the benchmark)."""
    for k, t in enumerate(np.asarray(traj.t, dtype=float)):
        rec.set_time(RERUN_TIMELINE, duration=float(t))
        for b, body in enumerate(traj.bodies):
            rec.log(
                f"{root}/{rr.escape_entity_path_part(body)}",
                rr.Transform3D(
                    translation=traj.positions[b, k],
                    quaternion=rr.Quaternion(xyzw=traj.quaternions[b, k]),
                ),
            )
    rec.reset_time()


def _scalars(rec: rr.RecordingStream, path: str, t: np.ndarray, v: np.ndarray) -> None:
    rec.send_columns(path, indexes=[rr.TimeColumn(RERUN_TIMELINE, duration=np.asarray(t, dtype=float))],
                     columns=rr.Scalars.columns(scalars=np.asarray(v, dtype=float)))


def log_series(rec: rr.RecordingStream, spec: TaskSpec, trial: TrialReview, root: str) -> None:
    """Time series of the trial: the moving body's height (cm) as run and for the fix, and
    the outcome (1 while the goal can still be reached, 0 once it failed) with a marker at
    the moment it failed."""
    traj = trial.replay.trajectory if trial.replay is not None else trial.trajectory
    if traj is None or len(traj) == 0:
        return
    b = moving_body(traj)
    body = traj.bodies[b]
    t = np.asarray(traj.t, dtype=float)
    z = traj.positions[b, :, 2] * 100.0
    rec.log(f"{root}/series/height/actual", rr.SeriesLines(colors=[(0, 114, 178)], names=[f"{body} (this trial)"], widths=[2.0]), static=True)
    _scalars(rec, f"{root}/series/height/actual", t, z)
    if trial.fix is not None and body in trial.fix.trajectory.bodies:
        f = trial.fix.trajectory
        rec.log(f"{root}/series/height/fix", rr.SeriesLines(colors=[GHOST_COLOR], names=[f"{body} (the fix)"], widths=[2.0]), static=True)
        _scalars(rec, f"{root}/series/height/fix", f.t, f.positions[f.bodies.index(body), :, 2] * 100.0)
    name = spec.outcome.name
    failed = trial.outcome is not None and bool(trial.outcome) not in set(spec.outcome.goal)
    decided = trial.replay.decided_s if trial.replay is not None else None
    if decided is None:
        decided = float(t[-1])
    decided = min(max(decided, float(t[0])), float(t[-1]))
    ok = np.where(t < decided, 1.0, 0.0) if failed else np.ones_like(t)
    rec.log(f"{root}/series/outcome/{name}", rr.SeriesLines(colors=[(213, 94, 0)], names=[f"{name} still reachable"], widths=[2.0]), static=True)
    _scalars(rec, f"{root}/series/outcome/{name}", t, ok)
    if failed:
        k = int(np.searchsorted(t, decided))
        k = min(k, len(t) - 1)
        for path, value in ((f"{root}/series/height/failed", z[k]), (f"{root}/series/outcome/failed", 0.0)):
            rec.log(path, rr.SeriesPoints(colors=[(213, 94, 0)], markers=["cross"], marker_sizes=[8.0], names=[f"failed ({t[k]:.2f} s)"]), static=True)
            _scalars(rec, path, t[k : k + 1], np.array([value]))
        rec.send_columns(  # (not `log`: that would stamp the row with the wall time)
            f"{root}/events",
            indexes=[rr.TimeColumn(RERUN_TIMELINE, duration=[float(t[k])])],
            columns=rr.TextLog.columns(text=[f"{name} failed at {t[k]:.2f} s"], level=["WARN"]),
        )


ACTION_MARKER_COLOR = (0, 158, 115)  # Okabe-Ito bluish green: released, stood
ACTION_FAILED_COLOR = (213, 94, 0)  # vermillion: the action failed


def action_events(spec: TaskSpec, replay: Replay) -> list[tuple[float, str, str, int, Any]]:
    """(time s, kind "released"/"decided", text, action index, outcome state) of every action of
    a multi-action trial's replay, in time order: action i is released when action i-1 ends
    (action 1 at 0 s), and its outcome is decided when it ends."""
    out = []
    start = 0.0
    for a, end, state in zip(spec.actions, replay.action_ends, replay.action_outcomes):
        what = a.words or f"action {a.index}"
        out.append((start, "released", f"action {a.index}: {what} released", a.index, None))
        try:
            said = spec.variable(a.outcome).words.names.get(str(state), str(state))
        except (KeyError, ValueError, AttributeError):
            said = str(state)
        out.append((float(end), "decided", f"action {a.index}: {what} {said} ({a.outcome} = {state}, {end:.2f} s)", a.index, state))
        start = float(end)
    return out


def log_action_markers(rec: rr.RecordingStream, spec: TaskSpec, trial: TrialReview, root: str) -> None:
    """Per-action markers on the sim_time timeline of a multi-action trial's replay: a text
    log event when each action was released and when its outcome was decided (WARN if it
    failed), and marker series on the outcome plot (released: at 1; decided: 1 if the action
    succeeded, else 0)."""
    if trial.replay is None or not spec.actions or not trial.replay.action_ends:
        return
    events = action_events(spec, trial.replay)
    from pipeline.tasks import ACTION_SUCCESS

    rec.send_columns(
        f"{root}/events",
        indexes=[rr.TimeColumn(RERUN_TIMELINE, duration=[t for t, *_ in events])],
        columns=rr.TextLog.columns(
            text=[text for _, _, text, _, _ in events],
            level=["WARN" if kind == "decided" and state != ACTION_SUCCESS else "INFO" for _, kind, _, _, state in events],
        ),
    )
    released = [(t, i) for t, kind, _, i, _ in events if kind == "released"]
    decided = [(t, i, state) for t, kind, _, i, state in events if kind == "decided"]
    rec.log(f"{root}/series/outcome/released", rr.SeriesPoints(colors=[ACTION_MARKER_COLOR], markers=["up"], marker_sizes=[6.0],
                                                               names=["action released"]), static=True)
    _scalars(rec, f"{root}/series/outcome/released", np.array([t for t, _ in released]), np.ones(len(released)))
    rec.log(f"{root}/series/outcome/decided", rr.SeriesPoints(colors=[ACTION_MARKER_COLOR], markers=["diamond"], marker_sizes=[6.0],
                                                              names=["action decided (1 stood, 0 failed)"]), static=True)
    _scalars(rec, f"{root}/series/outcome/decided", np.array([t for t, _, _ in decided]),
             np.array([1.0 if state == ACTION_SUCCESS else 0.0 for _, _, state in decided]))


def log_trial(
    rec: rr.RecordingStream,
    spec: TaskSpec,
    trial: TrialReview,
    intervals: Mapping[str, Any] | None = None,
    per_pose: bool = False,
    max_tree_nodes: int | None = None,
    cpt: OutcomeCPT | None = None,
) -> None:
    """Log one trial under trials/<trial_id>/: bodies, their poses over sim_time (re-simulated
    to rest, or recorded, or the setup), the ghost of the fix with its own trajectory and an
    arrow from the release pose to the corrected one, time series, the explanation, the search
    tree and the trial's cells of the CPT."""
    root = trial_root(trial.trial_id)
    world = f"{root}/{RERUN_WORLD}"
    bodies = scene_bodies(spec, trial.values)
    traj = trial.replay.trajectory if trial.replay is not None else trial.trajectory
    moving = set(traj.bodies) if traj is not None else set()
    for body in bodies:
        path = f"{world}/{rr.escape_entity_path_part(body.name)}"
        rec.log(path, _shape_archetype(body.shape, body.color), static=True)
        if body.name not in moving:
            rec.log(
                path,
                rr.Transform3D(translation=body.position, quaternion=rr.Quaternion(xyzw=body.quaternion)),
                static=True,
            )
    if traj is not None:
        (log_trajectory_rows if per_pose else log_trajectory_columns)(rec, world, traj)
    e = trial.explanation or {}
    ghost_values = trial.fix.values if trial.fix is not None else trial.solution_values
    if ghost_values is not None:
        label = fix_label(spec, e)
        fix_traj = trial.fix.trajectory if trial.fix is not None else None
        # A multi-action task: the ghost starts at the earliest action the solution corrects
        # (its body labelled, the arrow at its release), whichever action failed.
        released_by = action_bodies(spec)
        action_of_body = {b: i for i, b in released_by.items()}
        corrected = corrected_actions(spec, e) if released_by else []
        first_corrected = released_by.get(corrected[0]) if corrected else None
        ends = trial.replay.action_ends if trial.replay is not None else ()
        fix_ends = trial.fix.action_ends if trial.fix is not None else ()
        pairs = [(b, g) for b, g in zip(bodies, scene_bodies(spec, ghost_values)) if not _same_setup(b, g)]
        if corrected:  # the bodies of the corrected actions and of those after them
            pairs = [(b, g) for b, g in pairs if action_of_body.get(g.name, 0) >= corrected[0]]
            pairs.sort(key=lambda bg: bg[1].name != first_corrected)
        arrows_o, arrows_v = [], []
        first = True
        for body, ghost in pairs:
            path = f"{world}/ghost/{rr.escape_entity_path_part(ghost.name)}"
            rec.log(path, _shape_archetype(ghost.shape, GHOST_COLOR, ghost=True, label=label if first else None), static=True)
            first = False
            action = action_of_body.get(ghost.name)
            g0 = np.asarray(ghost.position, dtype=float)
            if fix_traj is not None and ghost.name in fix_traj.bodies:
                g0 = fix_traj.positions[fix_traj.bodies.index(ghost.name), release_index(fix_traj, fix_ends, action)]
                log_trajectory_columns(rec, f"{world}/ghost", fix_traj, bodies=[ghost.name])
            else:
                rec.log(path, rr.Transform3D(translation=ghost.position, quaternion=rr.Quaternion(xyzw=ghost.quaternion)), static=True)
            a0 = np.asarray(body.position, dtype=float)
            if traj is not None and body.name in traj.bodies:
                a0 = np.asarray(traj.positions[traj.bodies.index(body.name), release_index(traj, ends, action)], dtype=float)
            if (not corrected or action in corrected) and np.linalg.norm(g0 - a0) > 1e-4:
                arrows_o.append(a0), arrows_v.append(g0 - a0)
        if arrows_o:
            rec.log(
                f"{world}/fix_arrow",
                rr.Arrows3D(origins=arrows_o, vectors=arrows_v, colors=[GHOST_COLOR], radii=[0.0015]),
                static=True,
            )
    log_series(rec, spec, trial, root)
    log_action_markers(rec, spec, trial, root)
    rec.log(
        f"{root}/explanation",
        rr.TextDocument(explanation_markdown(spec, trial, intervals), media_type=rr.MediaType.MARKDOWN),
        static=True,
    )
    drawing = tree_drawing(spec, e, max_tree_nodes)
    if drawing is not None:
        log_tree(rec, f"{root}/tree", drawing)
    if cpt is not None:
        cells = []
        for states, color, text in (
            (e.get("intervals") or {}, (255, 255, 255), f"this trial, P {_fmt_p(e.get('p_now'))[:4]}"),
            (e.get("solution_intervals") or {}, TREE_COLORS["fix"], f"fix, P {_fmt_p(e.get('p_solution'))[:4]}"),
        ):
            cell = cpt_cell(cpt, states) if states else None
            if cell is not None:
                cells.append((cell, color, text))
        if cells:
            rec.log(
                f"{CPT_ROOT}/cells/{rr.escape_entity_path_part(str(trial.trial_id))}",
                rr.Boxes2D(
                    mins=[(c * CPT_CELL, r * CPT_CELL) for (r, c), _, _ in cells],
                    sizes=[(CPT_CELL, CPT_CELL)] * len(cells),
                    colors=[col for _, col, _ in cells],
                    radii=[1.5],
                    labels=[text for _, _, text in cells],
                    show_labels=True,
                    draw_order=10.0,
                ),
                static=True,
            )


def _same_setup(a: BodyView, b: BodyView) -> bool:
    if tuple(a.color) != tuple(b.color):
        return False
    if not np.allclose(a.position, b.position, atol=1e-6) or a.shape.kind != b.shape.kind:
        return False
    if a.shape.kind == "mesh":
        return a.shape.vertices.shape == b.shape.vertices.shape and np.allclose(a.shape.vertices, b.shape.vertices)
    return np.allclose(a.shape.half_size, b.shape.half_size)


def log_model(rec: rr.RecordingStream, cpt: OutcomeCPT | None) -> None:
    """The outcome's CPT as a tensor (one axis per parent), a heat map with axes and colour
    scale, and a legend."""
    if cpt is None:
        return
    p = np.asarray(cpt.p_goal, dtype=np.float32)
    names = list(cpt.parents)
    if p.ndim == 0:  # no parents: P(goal) alone
        p, names = p.reshape(1), [cpt.outcome]
    rec.log(f"{MODEL_ROOT}/cpt", rr.Tensor(p, dim_names=names, value_range=(0.0, 1.0)), static=True)
    log_cpt(rec, CPT_ROOT, cpt)
    rec.log(f"{MODEL_ROOT}/legend", rr.TextDocument(cpt_legend(cpt), media_type=rr.MediaType.MARKDOWN), static=True)


def _cpt_view(review: Review, name: str, trial_id: str | None = None) -> rrb.Spatial2DView:
    x, y = cpt_bounds(review.cpt)
    contents = [f"+ /{CPT_ROOT}/image", f"+ /{CPT_ROOT}/scale", f"+ /{CPT_ROOT}/no_data", f"+ /{CPT_ROOT}/labels"]
    if trial_id is not None:
        contents.append(f"+ /{CPT_ROOT}/cells/{rr.escape_entity_path_part(str(trial_id))}")
    return rrb.Spatial2DView(origin=f"/{CPT_ROOT}", contents=contents, name=name,
                             visual_bounds=rrb.VisualBounds2D(x_range=x, y_range=y))


def review_blueprint(review: Review) -> rrb.Blueprint:
    """One tab per trial after an index tab; every tab has views of its own (a view is never
    placed in two containers): the 3D replay with the height and outcome time series under it;
    the explanation, the search tree and the CPT beside it. The first trial's tab is open and
    the time panel shows `sim_time`."""
    with_cpt = review.cpt is not None
    index_views: list[Any] = [rrb.TextDocumentView(origin=INDEX_ENTITY, name="Trials")]
    if with_cpt:
        index_views.append(
            rrb.Vertical(
                _cpt_view(review, "P(success | parents)"),
                rrb.TextDocumentView(origin=f"{MODEL_ROOT}/legend", name="CPT axes"),
                row_shares=[3, 2],
            )
        )
    tabs: list[Any] = [rrb.Horizontal(*index_views, column_shares=[3, 2] if with_cpt else None, name="Index")]
    eye, target = _eye(review.spec)
    for t in review.trials:
        root = trial_root(t.trial_id)
        name = tab_name(t)
        drawing = tree_drawing(review.spec, t.explanation or {}, review.max_tree_nodes)
        tree_kw = {} if drawing is None else {"visual_bounds": rrb.VisualBounds2D(x_range=drawing.x_range, y_range=drawing.y_range)}
        left = rrb.Vertical(
            rrb.Spatial3DView(
                origin="/",
                contents=[f"+ /{RERUN_WORLD}/**", f"+ /{root}/{RERUN_WORLD}/**"],
                name=f"{name}: replay (magenta: the fix)",
                eye_controls=rrb.EyeControls3D(position=eye, look_target=target, eye_up=(0.0, 0.0, 1.0)),
            ),
            rrb.Horizontal(
                rrb.TimeSeriesView(origin=f"/{root}/series/height", name="height (cm)"),
                rrb.TimeSeriesView(origin=f"/{root}/series/outcome", name="outcome",
                                   axis_y=rrb.ScalarAxis(range=(-0.1, 1.1))),
            ),
            row_shares=[3, 1],
        )
        right = [
            rrb.TextDocumentView(origin=f"/{root}/explanation", name="Explanation"),
            rrb.Spatial2DView(origin=f"/{root}/tree", name="Search tree", **tree_kw),
        ]
        if with_cpt:
            right.append(_cpt_view(review, "P(success | parents)", t.trial_id))
        tabs.append(
            rrb.Horizontal(
                left,
                rrb.Vertical(*right, row_shares=[4, 3, 2] if with_cpt else [1, 1]),
                column_shares=[3, 2],
                name=name,
            )
        )
    return rrb.Blueprint(
        rrb.Tabs(*tabs, active_tab=1 if review.trials else 0),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed", timeline=RERUN_TIMELINE),
        auto_views=False,
    )


def _each(items, progress):
    """`items`, calling `progress(1)` (if given) as the work on each one is done."""
    for item in items:
        yield item
        if progress:
            progress(1)


def log_review(rec: rr.RecordingStream, review: Review, per_pose: bool = False, progress=None) -> None:
    """Log a whole review into `rec`: the scene, the model, the index and every trial
    (`progress(1)` as each trial is logged)."""
    log_scene(rec)
    log_model(rec, review.cpt)
    rec.log(
        INDEX_ENTITY,
        rr.TextDocument(index_markdown(review.spec, review.trials), media_type=rr.MediaType.MARKDOWN),
        static=True,
    )
    for t in _each(review.trials, progress):
        log_trial(rec, review.spec, t, review.intervals, per_pose=per_pose, max_tree_nodes=review.max_tree_nodes, cpt=review.cpt)


def new_recording(spec: TaskSpec, recording_id: str | None = None) -> rr.RecordingStream:
    """A headless recording stream of the whyfail app (the id is stable per task by default, so
    the same review gives the same recording id)."""
    return rr.RecordingStream(
        RERUN_APP_ID,
        recording_id=recording_id or f"{RERUN_APP_ID}-review-{spec.name}",
        send_properties=False,
    )


def save_review(path, review: Review, per_pose: bool = False, progress=None) -> None:
    """Write `review` with its blueprint to the .rrd file `path` (the caller makes it atomic).

    per_pose=True logs the trajectories one pose per call (the slow way, for the benchmark);
    `progress(1)` as each trial is logged."""
    rec = new_recording(review.spec)
    rec.save(str(path), default_blueprint=review_blueprint(review))
    log_review(rec, review, per_pose=per_pose, progress=progress)
    rec.flush()
    rec.disconnect()


def connect_review(url: str, review: Review) -> None:
    """Stream `review` to a running viewer or server at `url` (rerun+http://host:port/proxy)."""
    rec = new_recording(review.spec)
    rec.connect_grpc(url, default_blueprint=review_blueprint(review))
    log_review(rec, review)
    rec.flush()
    rec.disconnect()


# --- serving: the web viewer's files behind a Content-Security-Policy -----------------------
# The files of rerun's web viewer (embedded in the rerun CLI of the rerun-sdk wheel) that the
# page loads: path -> (file name, content type).
VIEWER_FILES = {
    "/": ("index.html", "text/html; charset=utf-8"),
    "/index.html": ("index.html", "text/html; charset=utf-8"),
    "/re_viewer.js": ("re_viewer.js", "text/javascript"),
    "/re_viewer_bg.wasm": ("re_viewer_bg.wasm", "application/wasm"),
    "/favicon.ico": ("favicon.ico", "image/x-icon"),
}


def viewer_url(bind: str, web_port: int, rrd_name: str = "review.rrd") -> str:
    """The address a browser opens to see a review served by `serve_web`: the viewer's page
    with the recording's URL on the same origin."""
    host = "127.0.0.1" if bind in ("0.0.0.0", "::", "") else bind
    host = f"[{host}]" if ":" in host else host
    rrd = quote(f"http://{host}:{web_port}/{quote(rrd_name)}", safe="")
    # persist=0: no viewer state kept in the browser; hide_welcome_screen: no examples list
    # (which the viewer would fetch from rerun's site).
    return f"http://{host}:{web_port}/?url={rrd}&persist=0&notebook=0&hide_welcome_screen"


def _analytics_off_env(config_home: Path) -> dict[str, str]:
    """The environment of a rerun process whose analytics are off, whatever the user's rerun
    config says: a config folder of its own holding rerun/analytics.json disabled."""
    cfg = config_home / "rerun" / "analytics.json"
    cfg.parent.mkdir(parents=True, exist_ok=True)
    cfg.write_text(
        json.dumps(
            {
                "analytics_enabled": False,
                "analytics_id": "0" * 32,
                "metadata": {},
                "config_file_path": str(cfg),
                "data_dir_path": str(config_home / "rerun-data"),
            }
        )
    )
    env = dict(os.environ)
    env["XDG_CONFIG_HOME"] = str(config_home)
    env["RERUN_ANALYTICS"] = "0"
    env.pop("FORCE_RERUN_ANALYTICS", None)
    return env


def rerun_executable() -> str:
    """The rerun CLI binary shipped in the rerun-sdk wheel (run directly, not through its Python
    wrapper, so that stopping it stops the server)."""
    import rerun_cli

    exe = Path(rerun_cli.__file__).with_name("rerun.exe" if os.name == "nt" else "rerun")
    if not exe.exists():
        raise ReviewError(f"the rerun CLI is not installed at {exe} (reinstall rerun-sdk)")
    return str(exe)


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port nothing listens on now."""
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def _die_with_parent() -> None:  # runs in the child between fork and exec
    if _PRCTL is not None:
        _PRCTL(1, signal.SIGTERM)  # PR_SET_PDEATHSIG: SIGTERM when whyfail dies, even by SIGKILL


def _prctl():
    if not sys.platform.startswith("linux"):
        return None
    try:
        import ctypes

        return ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None


_PRCTL = _prctl()


def _start_rerun(args: Sequence[str], workdir: Path, log_name: str) -> tuple[subprocess.Popen, Path]:
    """The rerun CLI with `args`, analytics off, logging to workdir/log_name, in a process group
    of its own and (Linux) told to stop when whyfail dies."""
    workdir.mkdir(parents=True, exist_ok=True)
    log_path = workdir / log_name
    with open(log_path, "w") as log:
        proc = subprocess.Popen(
            [rerun_executable(), *args],
            env=_analytics_off_env(workdir / "config"),
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
            preexec_fn=_die_with_parent if _PRCTL is not None else None,
        )
    return proc, log_path


def _stop_process(proc: subprocess.Popen, timeout_s: float = 5.0) -> None:
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, signal.SIGTERM)
        except ProcessLookupError:
            pass
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def fetch_viewer_assets(dest, timeout_s: float = 30.0) -> Path:
    """Copy rerun's web viewer files (VIEWER_FILES) into the folder `dest`: the rerun CLI embeds
    them, so it is run once, briefly, serving them on a free loopback port; nothing else is
    contacted. Returns `dest`."""
    import urllib.request

    dest = Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    web, grpc = free_port(), free_port()
    proc, log_path = _start_rerun(
        ["--serve-web", "--bind", "127.0.0.1", "--port", str(grpc), "--web-viewer-port", str(web)], dest, "assets.log"
    )
    try:
        _wait_port(proc, log_path, "127.0.0.1", web, timeout_s)
        for name in sorted({f for f, _ in VIEWER_FILES.values()}):
            with urllib.request.urlopen(f"http://127.0.0.1:{web}/{name}", timeout=timeout_s) as r:
                (dest / name).write_bytes(r.read())
    finally:
        _stop_process(proc)
    return dest


def guard_script() -> str:
    """JavaScript run before the viewer: answers any fetch to another origin than the page's
    with a local 403 response (the network is never touched), and refuses such XMLHttpRequests,
    beacons and WebSockets. The web viewer's analytics (tel.rerun.io), update check
    (api.github.com) and examples list (app.rerun.io) have no switch in the web build; this
    stops them before they are sent."""
    return (
        "<script>(function(){"
        "var ok=[location.origin];"
        "function allowed(u){try{return ok.indexOf(new URL(String(u),location.href).origin)>=0}catch(e){return false}}"
        "function refuse(u){return new TypeError('whyfail review: request to '+u+' refused: the review stays on this machine')}"
        "var f=window.fetch.bind(window);"
        "window.fetch=function(i,o){var u=(i&&i.url)?i.url:String(i);if(allowed(u))return f(i,o);"
        "console.info('whyfail review: not sent (offline): '+u);"
        "return Promise.resolve(new Response('',{status:403,statusText:'offline review'}))};"
        "var op=XMLHttpRequest.prototype.open;"
        "XMLHttpRequest.prototype.open=function(m,u){if(!allowed(u))throw refuse(u);return op.apply(this,arguments)};"
        "if(navigator.sendBeacon){navigator.sendBeacon=function(u){return false}}"
        "var WS=window.WebSocket;if(WS){window.WebSocket=function(u,p){throw refuse(u)}}"
        "})();</script>"
    )


def viewer_page(index_html: bytes) -> bytes:
    """rerun's index.html for an offline review: links to other hosts (web fonts) removed,
    `guard_script` first in the head."""
    html = index_html.decode("utf-8")
    html = re.sub(r"<link\b[^>]*\bhref=\"https?://[^\"]*\"[^>]*>", "", html, flags=re.S)
    i = html.find("<head>")
    at = i + len("<head>") if i >= 0 else 0
    return (html[:at] + guard_script() + html[at:]).encode("utf-8")


def content_security_policy() -> str:
    """The page's CSP: scripts, styles, images, workers and connections (the recording) only
    from the page's own origin."""
    return (
        "default-src 'none'; "
        "script-src 'self' 'unsafe-inline' 'wasm-unsafe-eval'; "
        "style-src 'self' 'unsafe-inline'; "
        "img-src 'self' data: blob:; font-src 'self' data:; media-src 'self' blob:; "
        "worker-src 'self' blob:; "
        "connect-src 'self'; "
        "base-uri 'none'; form-action 'none'; frame-ancestors 'self'"
    )


# Signals that stop `whyfail review --serve`: blocked in the server's threads, so that the
# kernel delivers them to the main thread, where Python runs its handlers.
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


def viewer_http_server(assets_dir, bind: str, web_port: int, rrd_path=None):
    """An HTTP server (not started) serving the viewer's files from `assets_dir` at
    VIEWER_FILES' paths and the recording `rrd_path` at /<its name>, every response with
    `content_security_policy`; 404 otherwise."""
    from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

    assets_dir = Path(assets_dir)
    files: dict[str, tuple[bytes, str]] = {}
    for path, (name, ctype) in VIEWER_FILES.items():
        data = (assets_dir / name).read_bytes()
        files[path] = (viewer_page(data) if name == "index.html" else data, ctype)
    if rrd_path is not None:
        files["/" + quote(Path(rrd_path).name)] = (Path(rrd_path).read_bytes(), "application/octet-stream")
    csp = content_security_policy()

    class Handler(BaseHTTPRequestHandler):
        server_version = "whyfail-review"
        sys_version = ""

        def _send(self, body: bool) -> None:
            path = self.path.split("?", 1)[0].split("#", 1)[0]
            entry = files.get(path)
            if entry is None:
                self.send_response(404)
                payload, ctype = b"not found\n", "text/plain"
            else:
                self.send_response(200)
                payload, ctype = entry
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(payload)))
            self.send_header("rerun-final-length", str(len(payload)))  # the viewer's progress bar
            self.send_header("Content-Security-Policy", csp)
            self.send_header("X-Content-Type-Options", "nosniff")
            self.send_header("Referrer-Policy", "no-referrer")
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            if body:
                try:
                    self.wfile.write(payload)
                except (BrokenPipeError, ConnectionResetError):
                    pass

        def do_GET(self):  # noqa: N802 (http.server's names)
            self._send(True)

        def do_HEAD(self):  # noqa: N802
            self._send(False)

        def log_message(self, *args):  # quiet
            pass

    family = socket.AF_INET6 if ":" in bind else socket.AF_INET

    class Server(ThreadingHTTPServer):
        address_family = family
        daemon_threads = True
        block_on_close = False

    return Server((bind, web_port), Handler)


@dataclass
class WebServer:
    """A running review server: the HTTP server of the viewer's files and the recording (a
    thread of this process, stop signals blocked in it) and the page's URL."""

    url: str
    http: Any = None
    thread: Any = None


def _serve_without_stop_signals(http) -> None:
    # Threads started from here (one per request) inherit this mask.
    signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
    http.serve_forever(poll_interval=0.2)


def serve_web(rrd_path, bind: str, web_port: int, workdir) -> WebServer:
    """Serve the recording `rrd_path` to a browser: this process serves rerun's web viewer
    files (copied out of the rerun CLI by `fetch_viewer_assets` into `workdir`) and the
    recording on bind:web_port, behind a Content-Security-Policy that lets the page reach only
    its own origin. No rerun process keeps running. Stop it with `stop_server`."""
    import threading

    workdir = Path(workdir)
    assets = fetch_viewer_assets(workdir / "viewer")
    try:
        http = viewer_http_server(assets, bind, web_port, rrd_path)
    except OSError as e:
        raise ReviewError(f"cannot serve the web viewer on {bind}:{web_port}: {e}") from None
    server = WebServer(viewer_url(bind, web_port, Path(rrd_path).name), http)
    server.thread = threading.Thread(target=_serve_without_stop_signals, args=(http,), name="whyfail-review-http", daemon=True)
    server.thread.start()
    return server


def stop_server(server: WebServer, timeout_s: float = 5.0) -> None:
    """Stop a server started by `serve_web`: the HTTP server's loop ended, its socket closed."""
    if server.http is not None:
        server.http.shutdown()
        server.http.server_close()
        server.http = None
    if server.thread is not None:
        server.thread.join(timeout_s)


def _wait_port(proc, log_path: Path | None, host: str, port: int, timeout_s: float) -> None:
    """Return once host:port accepts TCP connections; ReviewError if `proc` (when given)
    exits first or nothing listens within `timeout_s`."""
    deadline = time.monotonic() + timeout_s
    while True:
        if proc is not None and proc.poll() is not None:
            err = log_path.read_text(errors="replace")[-500:] if log_path and log_path.exists() else ""
            raise ReviewError(f"the rerun process exited ({proc.returncode}): {err.strip()}")
        try:
            with socket.create_connection((host, port), timeout=0.5):
                return
        except OSError:
            if time.monotonic() > deadline:
                raise ReviewError(f"nothing listens on {host}:{port} within {timeout_s:g} s") from None
            time.sleep(0.1)


def wait_listening(server: WebServer, bind: str, timeout_s: float = 20.0) -> None:
    """Return once the server accepts connections; ReviewError (the server stopped) if it
    does not within `timeout_s`."""
    host = "127.0.0.1" if bind in ("0.0.0.0", "::", "") else bind
    try:
        _wait_port(None, None, host, server.http.server_address[1], timeout_s)
    except ReviewError:
        stop_server(server)
        raise
