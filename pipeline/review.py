"""Review failures in the rerun viewer: the one module that imports rerun.

One recording holds every reviewed trial, each under its own entity `trials/<trial_id>/`:

  world/table                        the table top (static), z = 0
  trials/<id>/world/<body>           the body's shape (static) and its pose over `sim_time`
                                     (seconds since release; from the recorded trajectory, or
                                     the trial's setup when it has none)
  trials/<id>/world/ghost/<body>     translucent wireframes of the bodies the closest successful
                                     parametrization moves (solution intervals' midpoints)
  trials/<id>/explanation            the explanation as markdown
  trials/<id>/tree                   the breadth-first search tree (GraphNodes, GraphEdges)
  model/cpt, model/cpt_image         P(outcome in X_goal | parents) as a tensor and a heat map
  model/legend, index                markdown: the CPT's axes; the list of reviewed trials

The default blueprint has one tab per trial (3D view, explanation, search tree, CPT), after an
index tab: moving between trials is clicking a tab. Everything but the poses is static.

Frame: world, metres, +x the robot's right, +y away from the robot, +z up; quaternions xyzw.
"""

from __future__ import annotations

import functools
import json
import math
import os
import signal
import socket
import subprocess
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
DEFAULT_EYE = ((0.5, -0.7, 0.5), (0.0, 0.0, 0.1))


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
def trajectories_from_frame(df, bodies: Sequence[str] | None = None) -> dict[str, Trajectory]:
    """Trajectories by trial id from rows of the trajectories table (TRAJECTORIES_SCHEMA).

    Bodies are ordered as `bodies` (the task spec's) when given; a body sampled at other times
    than the others is held at its last pose on the union of the sample times.
    """
    out: dict[str, Trajectory] = {}
    if len(df) == 0:
        return out
    df = df.assign(body=df["body"].astype(str)).sort_values(["trial_id", "body", "t"], kind="stable")
    for tid, g in df.groupby("trial_id", sort=False):
        names = [b for b in (bodies or []) if b in set(g["body"])]
        names += sorted(set(g["body"]) - set(names))
        t = np.unique(g["t"].to_numpy(dtype=float))
        pos = np.empty((len(names), len(t), 3))
        quat = np.empty((len(names), len(t), 4))
        for i, b in enumerate(names):
            gb = g[g["body"] == b]
            tb = gb["t"].to_numpy(dtype=float)
            k = np.clip(np.searchsorted(tb, t, side="right") - 1, 0, len(tb) - 1)
            pos[i] = gb[["x", "y", "z"]].to_numpy(dtype=float)[k]
            quat[i] = gb[["qx", "qy", "qz", "qw"]].to_numpy(dtype=float)[k]
        out[str(tid)] = Trajectory(tuple(names), t, pos, quat)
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
    stage keeps it for real trials and trials with a trajectory), each group in file order."""
    if trial_ids:
        return list(dict.fromkeys(str(t) for t in trial_ids))
    ok = [e for e in explanations if e.get("trial_id") is not None and (not sources or e.get("source") in sources)]
    ok.sort(key=lambda e: not e.get("tree"))  # stable: file order within each group
    picked = [str(e["trial_id"]) for e in ok]
    picked = list(dict.fromkeys(picked))
    return picked if failures is None else picked[: max(failures, 0)]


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
    """Join the reviewed trials' rows (a DataFrame of trials.parquet rows), their trajectories
    and explanation records into a Review, in the order of `trial_ids`.

    ReviewError names a requested trial found neither in the trials table nor the explanations.
    """
    by_id = {str(e["trial_id"]): e for e in explanations if e.get("trial_id") is not None}
    rows = {str(r["trial_id"]): r for r in trials.to_dict("records")} if len(trials) else {}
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


def explanation_markdown(spec: TaskSpec, trial: TrialReview, intervals: Mapping[str, Any] | None = None) -> str:
    """The explanation of one trial as markdown: values, intervals, P now and at the solution,
    the sentence, and the other minimal solutions."""
    e = trial.explanation or {}
    lines = [f"# Trial `{trial.trial_id}`", ""]
    who = f"{trial.source}" + (f", robot {trial.robot}" if trial.robot else "")
    outcome = {True: "succeeded", False: "failed", None: "outcome unknown"}[trial.outcome]
    lines += [f"**{spec.name}** ({who}): {outcome}.", ""]
    if trial.trajectory is None:
        lines += ["_No recorded trajectory: the 3D view shows the setup._", ""]
    if not e:
        lines += ["_No explanation record for this trial._"]
        return "\n".join(lines) + "\n"
    sentence = e.get("sentence") or ""
    if sentence:
        lines += [f"> {sentence}", ""]
    elif not e.get("found", True):
        lines += [
            f"> No parametrization reaches epsilon; the best P(success) found was {_fmt_p(e.get('best_p'))}.",
            "",
        ]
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
    lines += [
        "",
        f"- P(success) now: **{_fmt_p(e.get('p_now'))}**",
        f"- P(success) at the closest solution: **{_fmt_p(e.get('p_solution'))}**",
    ]
    if e.get("nodes_expanded") is not None:
        ms = e.get("search_ms")
        tree = e.get("tree") or []
        lines.append(
            f"- search: {e['nodes_expanded']} nodes expanded"
            + (f" in {float(ms):.2f} ms" if ms is not None else "")
            + (f", {len(tree)} in the tree" if tree else "")
        )
    others = e.get("other_solutions") or []
    lines += ["", f"## Other minimal solutions ({len(others)})", ""]
    if not others:
        lines.append("none")
    for o in others:
        ch = ", ".join(
            f"{v} → {_fmt_interval(v, (o.get('intervals') or {}).get(v), intervals)}" for v in (o.get("changed") or [])
        )
        lines.append(f"- P = {_fmt_p(o.get('p'))}: {ch}. {o.get('sentence') or ''}".rstrip())
    return "\n".join(lines) + "\n"


def index_markdown(spec: TaskSpec, trials: Sequence[TrialReview]) -> str:
    """A table of the reviewed trials: one tab each in the viewer."""
    lines = [
        f"# {spec.name}: {len(trials)} trial(s) under review",
        "",
        "Each trial has its own tab (and entity `trials/<trial_id>/`); scrub `sim_time` to replay it.",
        "",
        "| trial | source | P now | P solution | explanation |",
        "|---|---|---|---|---|",
    ]
    for t in trials:
        e = t.explanation or {}
        lines.append(
            f"| {t.trial_id} | {t.source} | {_fmt_p(e.get('p_now'))} | {_fmt_p(e.get('p_solution'))} | "
            f"{(e.get('sentence') or '').replace('|', '/')} |"
        )
    return "\n".join(lines) + "\n"


# --- the search tree ------------------------------------------------------------------------
def _node_label(spec: TaskSpec, node: Mapping[str, Any], root: bool) -> str:
    p = _fmt_p(node.get("p"))
    if root:
        return f"failure\nP={p}"
    var = node.get("changed_var") or "?"
    iv = (node.get("intervals") or {}).get(var)
    return f"{var}={_fmt_interval(var, iv)}\nP={p}"


def tree_layout(tree: Sequence[Mapping[str, Any]]) -> dict[str, tuple[float, float]]:
    """Positions of a tree's nodes drawn top-down: depth on y (down), siblings side by side."""
    ids = [str(n["id"]) for n in tree]
    parent = {str(n["id"]): (None if n.get("parent") is None else str(n["parent"])) for n in tree}
    depth: dict[str, int] = {}
    for i in ids:
        d, cur, seen = 0, parent.get(i), {i}
        while cur is not None and cur in parent and cur not in seen:
            seen.add(cur)
            d += 1
            cur = parent[cur]
        depth[i] = d
    by_depth: dict[int, list[str]] = {}
    for i in ids:
        by_depth.setdefault(depth[i], []).append(i)
    pos = {}
    for d, row in by_depth.items():
        w = len(row)
        for k, i in enumerate(row):
            pos[i] = ((k - (w - 1) / 2) * 160.0, d * 120.0)
    return pos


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


def tree_graph(
    spec: TaskSpec, explanation: Mapping[str, Any], max_nodes: int | None = None
) -> tuple[rr.GraphNodes, rr.GraphEdges] | None:
    """The BFS tree as rerun graph archetypes: the failure (red), expanded nodes with their P
    (blue; grey when unsupported by data), solutions (pale green), the closest one (green).
    Trees larger than `max_nodes` are pruned by `prune_tree`."""
    tree = prune_tree(explanation.get("tree") or [], max_nodes)
    if not tree:
        return None
    ids = [str(n["id"]) for n in tree]
    known = set(ids)
    first_solution = closest_solution_node(explanation)
    pos = tree_layout(tree)
    labels, colors, radii = [], [], []
    for n in tree:
        i = str(n["id"])
        root = n.get("parent") is None
        labels.append(_node_label(spec, n, root))
        if root:
            colors.append((214, 39, 40)), radii.append(14.0)
        elif i == first_solution:
            colors.append((20, 170, 60)), radii.append(16.0)
        elif n.get("solution"):
            colors.append((150, 220, 150)), radii.append(12.0)
        elif n.get("supported") is False:
            colors.append((160, 160, 160)), radii.append(8.0)
        else:
            colors.append((31, 119, 180)), radii.append(10.0)
    edges = [(str(n["parent"]), str(n["id"])) for n in tree if n.get("parent") is not None and str(n["parent"]) in known]
    nodes = rr.GraphNodes(
        ids,
        labels=labels,
        colors=colors,
        radii=radii,
        positions=[pos[i] for i in ids],
        show_labels=True,
    )
    return nodes, rr.GraphEdges(edges, graph_type="directed")


# --- CPT ----------------------------------------------------------------------------------
def cpt_heatmap(cpt: OutcomeCPT, cell: int = 24) -> np.ndarray:
    """An RGB image of P(goal | parents): rows are the configurations of all parents but the
    last, columns the last parent's states; red = 0, yellow = 0.5, green = 1."""
    p = np.asarray(cpt.p_goal, dtype=float)
    if p.ndim == 0:
        p2 = p.reshape(1, 1)
    else:
        p2 = p.reshape(-1, p.shape[-1])
    unseen = np.isnan(p2)
    if cpt.support is not None:
        unseen |= np.asarray(cpt.support).reshape(p2.shape) == 0
    p2 = np.nan_to_num(p2, nan=0.0).clip(0.0, 1.0)
    r = np.where(p2 < 0.5, 1.0, 2 * (1 - p2))
    g = np.where(p2 < 0.5, 2 * p2, 1.0)
    rgb = np.rint(np.stack([r, g, np.zeros_like(p2)], axis=-1) * 220).astype(np.uint8)
    rgb[unseen] = NEUTRAL
    return np.repeat(np.repeat(rgb, cell, axis=0), cell, axis=1)


def cpt_legend(cpt: OutcomeCPT) -> str:
    """Markdown naming the CPT's axes and the states along each."""
    lines = [f"# P({cpt.outcome} in X_goal | {', '.join(cpt.parents) or '∅'})", ""]
    if cpt.parents:
        lines.append(
            "Heat map: one column per state of the last parent, one row per configuration of the "
            "others (first parent slowest); red 0, yellow 0.5, green 1; grey: never seen in training."
        )
        lines.append("")
    for par, states in zip(cpt.parents, cpt.parent_states):
        lines.append(f"- **{par}**: {', '.join(states)}")
    return "\n".join(lines) + "\n"


# --- logging ------------------------------------------------------------------------------
def trial_root(trial_id: str) -> str:
    """Entity path of one trial: trials/<trial_id> (the id escaped as one path part)."""
    return f"{RERUN_TRIALS}/{rr.escape_entity_path_part(str(trial_id))}"


def _shape_archetype(shape: Shape, color: tuple[int, ...], ghost: bool = False):
    """The archetype drawing `shape`: solid and opaque, or for a ghost a wireframe in a
    translucent colour (the viewer does not blend solid surfaces reliably, lines read as a
    ghost in any case)."""
    if shape.kind == "mesh":
        if ghost:
            return rr.LineStrips3D(mesh_wireframe(shape.vertices), colors=[(*color[:3], 200)], radii=[0.0008])
        return rr.Mesh3D(
            vertex_positions=shape.vertices,
            triangle_indices=shape.triangles,
            vertex_normals=vertex_normals(shape.vertices, shape.triangles),
            albedo_factor=(*color[:3], 255),
        )
    return _solid(shape.kind, tuple(shape.half_size), (*color[:3], GHOST_ALPHA if ghost else 255), ghost)


@functools.lru_cache(maxsize=256)
def _solid(kind: str, half_size: tuple[float, float, float], rgba: tuple[int, int, int, int], ghost: bool):
    # Building an archetype costs ~1 ms; the few distinct boxes and spheres are made once.
    fill = "densewireframe" if ghost else "solid"
    line = [0.0008] if ghost else None  # metres
    if kind == "box":
        return rr.Boxes3D(half_sizes=[half_size], colors=[rgba], fill_mode=fill, radii=line)
    return rr.Ellipsoids3D(half_sizes=[half_size], colors=[rgba], fill_mode=fill, line_radii=line)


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
    """The static world: axes convention and the table top."""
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


def log_trajectory_columns(rec: rr.RecordingStream, root: str, traj: Trajectory) -> None:
    """All poses of a trajectory with one send_columns call per body (sim_time in seconds)."""
    t = np.asarray(traj.t, dtype=float)
    for b, body in enumerate(traj.bodies):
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


def log_trial(
    rec: rr.RecordingStream,
    spec: TaskSpec,
    trial: TrialReview,
    intervals: Mapping[str, Any] | None = None,
    per_pose: bool = False,
    max_tree_nodes: int | None = None,
) -> None:
    """Log one trial under trials/<trial_id>/: bodies, their poses over sim_time (or the setup),
    the ghost of the closest solution, the explanation and the search tree."""
    root = trial_root(trial.trial_id)
    world = f"{root}/{RERUN_WORLD}"
    bodies = scene_bodies(spec, trial.values)
    moving = set(trial.trajectory.bodies) if trial.trajectory is not None else set()
    for body in bodies:
        path = f"{world}/{rr.escape_entity_path_part(body.name)}"
        rec.log(path, _shape_archetype(body.shape, body.color), static=True)
        if body.name not in moving:
            rec.log(
                path,
                rr.Transform3D(translation=body.position, quaternion=rr.Quaternion(xyzw=body.quaternion)),
                static=True,
            )
    if trial.trajectory is not None:
        (log_trajectory_rows if per_pose else log_trajectory_columns)(rec, world, trial.trajectory)
    if trial.solution_values is not None:
        for body, ghost in zip(bodies, scene_bodies(spec, trial.solution_values)):
            if _same_setup(body, ghost):
                continue
            path = f"{world}/ghost/{rr.escape_entity_path_part(ghost.name)}"
            rec.log(path, _shape_archetype(ghost.shape, ghost.color, ghost=True), static=True)
            rec.log(
                path,
                rr.Transform3D(translation=ghost.position, quaternion=rr.Quaternion(xyzw=ghost.quaternion)),
                static=True,
            )
    rec.log(
        f"{root}/explanation",
        rr.TextDocument(explanation_markdown(spec, trial, intervals), media_type=rr.MediaType.MARKDOWN),
        static=True,
    )
    graph = tree_graph(spec, trial.explanation or {}, max_tree_nodes)
    if graph is not None:
        rec.log(f"{root}/tree", *graph, static=True)


def _same_setup(a: BodyView, b: BodyView) -> bool:
    if tuple(a.color) != tuple(b.color):
        return False
    if not np.allclose(a.position, b.position, atol=1e-6) or a.shape.kind != b.shape.kind:
        return False
    if a.shape.kind == "mesh":
        return a.shape.vertices.shape == b.shape.vertices.shape and np.allclose(a.shape.vertices, b.shape.vertices)
    return np.allclose(a.shape.half_size, b.shape.half_size)


def log_model(rec: rr.RecordingStream, cpt: OutcomeCPT | None) -> None:
    """The outcome's CPT as a tensor (one axis per parent) and a heat map, with a legend."""
    if cpt is None:
        return
    p = np.asarray(cpt.p_goal, dtype=np.float32)
    names = list(cpt.parents)
    if p.ndim == 0:  # no parents: P(goal) alone
        p, names = p.reshape(1), [cpt.outcome]
    rec.log(f"{MODEL_ROOT}/cpt", rr.Tensor(p, dim_names=names, value_range=(0.0, 1.0)), static=True)
    rec.log(f"{MODEL_ROOT}/cpt_image", rr.Image(cpt_heatmap(cpt)), static=True)
    rec.log(f"{MODEL_ROOT}/legend", rr.TextDocument(cpt_legend(cpt), media_type=rr.MediaType.MARKDOWN), static=True)


def review_blueprint(review: Review) -> rrb.Blueprint:
    """One tab per trial (3D replay, explanation, search tree, CPT) after an index tab; the
    first trial's tab is open and the time panel shows `sim_time`."""
    with_cpt = review.cpt is not None
    side_model = [rrb.TensorView(origin=f"{MODEL_ROOT}/cpt", name="CPT")] if with_cpt else []
    index_views: list[Any] = [rrb.TextDocumentView(origin=INDEX_ENTITY, name="Trials")]
    if with_cpt:
        index_views.append(
            rrb.Vertical(
                rrb.Spatial2DView(origin=f"{MODEL_ROOT}/cpt_image", name="P(success | parents)"),
                rrb.TextDocumentView(origin=f"{MODEL_ROOT}/legend", name="CPT axes"),
            )
        )
    tabs: list[Any] = [rrb.Horizontal(*index_views, name="Index")]
    eye, target = _eye(review.spec)
    for t in review.trials:
        root = trial_root(t.trial_id)
        view3d = rrb.Spatial3DView(
            origin="/",
            contents=[f"+ /{RERUN_WORLD}/**", f"+ /{root}/{RERUN_WORLD}/**"],
            name=f"{t.trial_id}: replay",
            eye_controls=rrb.EyeControls3D(position=eye, look_target=target),
        )
        right = rrb.Vertical(
            rrb.TextDocumentView(origin=f"{root}/explanation", name="Explanation"),
            rrb.GraphView(origin=f"{root}/tree", name="Search tree"),
            *side_model,
            row_shares=[3, 3, 2] if with_cpt else [1, 1],
        )
        tabs.append(rrb.Horizontal(view3d, right, column_shares=[3, 2], name=str(t.trial_id)))
    return rrb.Blueprint(
        rrb.Tabs(*tabs, active_tab=1 if review.trials else 0),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed", timeline=RERUN_TIMELINE),
        auto_views=False,
    )


def log_review(rec: rr.RecordingStream, review: Review, per_pose: bool = False) -> None:
    """Log a whole review into `rec`: the scene, the model, the index and every trial."""
    log_scene(rec)
    log_model(rec, review.cpt)
    rec.log(
        INDEX_ENTITY,
        rr.TextDocument(index_markdown(review.spec, review.trials), media_type=rr.MediaType.MARKDOWN),
        static=True,
    )
    for t in review.trials:
        log_trial(rec, review.spec, t, review.intervals, per_pose=per_pose, max_tree_nodes=review.max_tree_nodes)


def new_recording(spec: TaskSpec, recording_id: str | None = None) -> rr.RecordingStream:
    """A headless recording stream of the whyfail app (the id is stable per task by default, so
    the same review gives the same recording id)."""
    return rr.RecordingStream(
        RERUN_APP_ID,
        recording_id=recording_id or f"{RERUN_APP_ID}-review-{spec.name}",
        send_properties=False,
    )


def save_review(path, review: Review, per_pose: bool = False) -> None:
    """Write `review` with its blueprint to the .rrd file `path` (the caller makes it atomic).

    per_pose=True logs the trajectories one pose per call (the slow way, for the benchmark)."""
    rec = new_recording(review.spec)
    rec.save(str(path), default_blueprint=review_blueprint(review))
    log_review(rec, review, per_pose=per_pose)
    rec.flush()
    rec.disconnect()


def connect_review(url: str, review: Review) -> None:
    """Stream `review` to a running viewer or server at `url` (rerun+http://host:port/proxy)."""
    rec = new_recording(review.spec)
    rec.connect_grpc(url, default_blueprint=review_blueprint(review))
    log_review(rec, review)
    rec.flush()
    rec.disconnect()


# --- serving ------------------------------------------------------------------------------
def viewer_url(bind: str, web_port: int, grpc_port: int) -> str:
    """The address a browser opens to see a review served by `serve_web`."""
    host = "127.0.0.1" if bind in ("0.0.0.0", "::", "") else bind
    host = f"[{host}]" if ":" in host else host
    proxy = quote(f"rerun+http://{host}:{grpc_port}/proxy", safe="")
    return f"http://{host}:{web_port}/?url={proxy}"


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


@dataclass
class WebServer:
    """A running `rerun --serve-web` process and where it logs."""

    proc: subprocess.Popen
    log_path: Path
    url: str


def serve_web(rrd_path, bind: str, web_port: int, grpc_port: int, workdir) -> WebServer:
    """Start the rerun CLI serving the web viewer on bind:web_port and the recording `rrd_path`
    over gRPC on bind:grpc_port, analytics off (config under `workdir`), logging to
    workdir/rerun.log, in a process group of its own. Stop it with `stop_server`."""
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    cmd = [
        rerun_executable(), "--serve-web", "--bind", bind,
        "--port", str(grpc_port), "--web-viewer-port", str(web_port), str(rrd_path),
    ]
    log_path = workdir / "rerun.log"
    with open(log_path, "w") as log:
        proc = subprocess.Popen(
            cmd,
            env=_analytics_off_env(workdir / "config"),
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
    return WebServer(proc, log_path, viewer_url(bind, web_port, grpc_port))


def stop_server(server: WebServer, timeout_s: float = 5.0) -> None:
    """Stop a server started by `serve_web` (its whole process group), waiting for it."""
    proc = server.proc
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


def wait_listening(server: WebServer, bind: str, ports: Sequence[int], timeout_s: float = 20.0) -> None:
    """Return once every port accepts TCP connections; ReviewError if the server exits first or
    does not listen within `timeout_s`."""
    host = "127.0.0.1" if bind in ("0.0.0.0", "::", "") else bind
    deadline = time.monotonic() + timeout_s
    pending = list(ports)
    while pending:
        if server.proc.poll() is not None:
            err = server.log_path.read_text(errors="replace")[-500:] if server.log_path.exists() else ""
            raise ReviewError(f"the rerun web viewer exited ({server.proc.returncode}): {err.strip()}")
        try:
            with socket.create_connection((host, pending[0]), timeout=0.5):
                pending.pop(0)
        except OSError:
            if time.monotonic() > deadline:
                stop_server(server)
                raise ReviewError(f"the rerun web viewer did not listen on {host}:{pending[0]} within {timeout_s:g} s")
            time.sleep(0.1)
