"""The review's words: values, intervals and P as the paper prints them, tab names, the
ghost's label, the outcome in words, a trial's explanation and the index as markdown."""

from __future__ import annotations

import math
import re
from typing import Any, Callable, Mapping, Sequence

from pipeline.errors import WhyfailError
from pipeline.review.content import TrialReview
from pipeline.review.replay import trial_failing_body
from pipeline.tasks import TaskSpec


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
    """The ghost's label: `fix: height → z4, P = 0.86` (each variable the closest solution
    moves, in spec order, with its interval there, and its P(success)); None without a
    solution."""
    if not e.get("found") or not e.get("solution_intervals"):
        return None
    sol = e["solution_intervals"]
    changed = set(e.get("changed") or ())
    names = [v.name for v in spec.variables if v.name in changed] + sorted(changed - {v.name for v in spec.variables})
    moves = ", ".join(f"{k} → {sol[k]}" for k in names if sol.get(k) is not None)
    return f"fix: {moves or 'no change'}, P = {float(e.get('p_solution') or 0):.2f}"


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
        traj, b, k = trial_failing_body(spec, trial) or (r.trajectory, 0, 0)
        z0, z1 = traj.positions[b, k, 2], traj.positions[b, -1, 2]
        text += (
            f" Re-simulated to rest ({r.trajectory.duration:.2f} s): {traj.bodies[b]} fell from "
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


def index_markdown(spec: TaskSpec, trials: Sequence[TrialReview], root_of: Callable[[str], str]) -> str:
    """The reviewed trials, one full sentence each, their ids linking to their entities
    (`root_of(trial_id)`: the trial's entity path)."""
    lines = [
        f"# {spec.name}: {len(trials)} trial(s) under review",
        "",
        "Each trial has its own tab (named by its number and P(success) now); the ids below select "
        "the trial's entities. Press play on the timeline (`sim_time`) to replay a trial.",
        "",
    ]
    for t in trials:
        e = t.explanation or {}
        link = f"[#{short_id(t.trial_id)}](recording://{root_of(t.trial_id)})"
        p = f"P {_fmt_p(e.get('p_now'))} → {_fmt_p(e.get('p_solution'))}" if e.get("found") else f"P {_fmt_p(e.get('p_now'))}"
        lines.append(f"- {link} ({t.source}, `{t.trial_id}`), {p}: {e.get('sentence') or 'no explanation record.'}")
    return "\n".join(lines) + "\n"


# --- the search tree ------------------------------------------------------------------------


def tree_note(explanation: Mapping[str, Any] | None) -> str:
    """Why a trial's tab has no search tree, as markdown (the tree pane shows it instead)."""
    e = explanation or {}
    if not e:
        return "# No search tree\n\nThis trial has no explanation record, so no search to draw.\n"
    n = e.get("nodes_expanded")
    searched = f" This trial's search expanded {n} node(s)." if n is not None else ""
    return (
        "# No search tree kept for this trial\n\n"
        "The explain stage keeps the search trees of real trials and of simulated trials with a "
        "recorded trajectory (params `explain.trees: reviewable`; `all` keeps every tree, for a "
        f"larger explanations file).{searched} The explanation beside it is complete.\n"
    )
