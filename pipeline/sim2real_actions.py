"""sim2real for a multi-action task (the tower): points follow the spec's actions.

A trial of a sequence task is a series of attempts: action i happens only when every
earlier action succeeded. A pooled point ("every trial with this first offset") would mix
trials whose later actions never happened (their rate is 0 by construction) with trials
where they did, and plans that differ in a later offset. So here:

  * a trial gives one *scored row per attempted action* i: the plan of actions 1..i (the
    offsets it did execute; the later ones blanked) and whether action i succeeded;
  * an evaluation point is the plan of actions 1..i shared by some trials: every planned
    model variable of those actions is part of the point (none is pooled), and `action` = i;
  * P_real = the share of those trials in which action i succeeded (action i was attempted
    in every one of them, by construction);
  * P_model = P(action i succeeds | the plan's intervals, every earlier action succeeded),
    the model read with action i's own outcome (`pipeline.explain.actions.action_model`);
  * a re-simulated reference trial at the point counts only if action i was attempted in it
    (the earlier cubes stayed); otherwise it is discarded and counted.

A task without actions keeps the single-outcome points of `pipeline.sim2real`.
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np
import pandas as pd

from pipeline.tasks import ACTION_SUCCESS, NOT_ATTEMPTED, TaskSpec

# Column of the scored rows: the action scored, and whether it succeeded.
ACTION = "action"
SUCCESS = "_success"


def sequence_task(model) -> bool:
    """Whether sim2real scores the task's actions one by one: a multi-action task whose
    action outcomes are model nodes (else: the task's outcome, as for one action)."""
    from pipeline.explain.actions import per_action

    return bool(model.spec.actions) and per_action(model)


def planned_variables(spec: TaskSpec, nodes: Sequence[str]) -> list[str]:
    """The planned (sampled) model variables of every action, in spec order: what a point of
    a sequence task holds."""
    return [v.name for v in spec.model_variables
            if v.action is not None and not v.is_measured and v.name in nodes and v.name not in
            {a.outcome for a in spec.actions}]


def with_planned(spec: TaskSpec, nodes: Sequence[str], point_vars: Sequence[str]) -> list[str]:
    """`point_vars` plus every planned model variable of the actions it lacks (a point keeps
    every planned offset the model uses), in spec order."""
    want = set(point_vars) | set(planned_variables(spec, nodes))
    return [v.name for v in spec.model_variables if v.name in want]


def action_success(frame: pd.DataFrame, spec: TaskSpec, index: int) -> np.ndarray:
    """Per row: 1 if action `index` succeeded, 0 if it failed, -1 if it was not attempted.
    The last action's outcome falls back to the task's outcome when its own column is absent
    (it succeeded exactly when the task did, given it was attempted)."""
    out = spec.action(index).outcome
    if out in frame:
        col = frame[out].astype(object)
        ok = col.eq(ACTION_SUCCESS).to_numpy(bool)
        absent = (col.isna() | col.eq(NOT_ATTEMPTED)).to_numpy(bool)
        return np.where(absent, -1, ok.astype(int))
    # Attempted iff the previous action succeeded.
    prev = action_success(frame, spec, index - 1) if index > 1 else np.ones(len(frame), int)
    ok = frame[spec.outcome.name].isin(list(spec.outcome.goal)).to_numpy(bool)
    return np.where(prev == 1, ok.astype(int), -1)


def scored_rows(trials: pd.DataFrame, spec: TaskSpec, point_vars: Sequence[str]) -> pd.DataFrame:
    """One row per (trial, attempted action i): the trial's columns with the point variables
    of later actions blanked, `action` = i and `_success` = whether action i succeeded.
    Rows in (trial order, action) order."""
    parts = []
    for a in spec.actions:
        s = action_success(trials, spec, a.index)
        rows = trials[s >= 0].copy()
        for v in point_vars:
            if (spec.variable(v).action or 0) > a.index:
                rows[v] = None if rows[v].dtype == object else np.nan
        rows[ACTION] = a.index
        rows[SUCCESS] = s[s >= 0] == 1
        rows["_order"] = np.flatnonzero(s >= 0)
        parts.append(rows)
    if not parts:
        return trials.assign(**{ACTION: 0, SUCCESS: False}).iloc[:0]
    out = pd.concat(parts, ignore_index=True)
    return out.sort_values(["_order", ACTION], kind="stable").drop(columns="_order").reset_index(drop=True)


def earlier_successes(spec: TaskSpec, model, index: int) -> dict[str, str]:
    """The outcome states of the actions before `index` that are model nodes, all success:
    the condition under which action `index` is attempted."""
    return {a.outcome: ACTION_SUCCESS for a in spec.actions if a.index < index and a.outcome in model.nodes}


def action_rate(model, views: dict, index: int, states: Mapping[str, str]) -> tuple[float, str]:
    """P(action `index` succeeds | `states` of the plan, every earlier action succeeded),
    with how it was read (see `pipeline.explain.query.p_model_at`)."""
    from pipeline.explain.actions import action_model
    from pipeline.explain.query import p_model_at

    view = action_model(model, index, views)
    return p_model_at(view, {**states, **earlier_successes(model.spec, model, index)})


def simulated_score(spec: TaskSpec, index: int, values: Mapping[str, Any], outcome: Any) -> bool | None:
    """Whether action `index` succeeded in a simulated trial (its values and outcome); None
    when it was not attempted (an earlier cube fell: the trial does not count there)."""
    frame = pd.DataFrame([{**values, spec.outcome.name: outcome}])
    s = int(action_success(frame, spec, index)[0])
    return None if s < 0 else bool(s)
