"""Explanations and advice across the actions of a multi-action task.

When the actions' own outcomes are model nodes (docs/tower.md), a failure is explained, and a
planned action is rated, by the outcome of the action concerned, not by the task's outcome
with every later action left to chance:
  * the failed action of a trial is the first whose outcome is a failure; it is explained by
    P(that action's outcome = success | do(...), evidence) over the variables of that action
    and the earlier ones (the later ones were not attempted); a change of an earlier action's
    setting acts on it through the measured states in between (released and inferred), so
    the search can find that an earlier action caused a later failure;
  * the last action's outcome need not be a node: the task's outcome (success only if every
    action succeeded) plays it;
  * before action i the Advisor rates a plan by P(action i's outcome = success | the history
    measured so far, do(plan)): each later action is advised in turn when it comes.
A task without actions, or whose action outcomes are not model nodes, keeps the task's outcome.
"""

from __future__ import annotations

from typing import Any, Iterable, Mapping

from pipeline.tasks import ACTION_FAILURE, ACTION_SUCCESS, TaskSpec


def per_action(model) -> bool:
    """Whether the model holds the outcome node of some action of a multi-action task."""
    return any(a.outcome in model.nodes for a in model.spec.actions)


def action_target(model, index: int) -> tuple[str, tuple[str, ...]]:
    """(outcome node, its goal states) of action `index`: the action's own outcome when it is
    a node, else the task's outcome."""
    a = model.spec.action(index)
    if a.outcome in model.nodes:
        return a.outcome, (ACTION_SUCCESS,)
    return model.spec.outcome.name, tuple(model.goal_states)


def action_model(model, index: int, cache: dict | None = None):
    """The model read with action `index`'s outcome as the outcome (`action_target`)."""
    key = ("action", index)
    if cache is not None and key in cache:
        return cache[key]
    node, goal = action_target(model, index)
    view = model.for_outcome(node, goal)
    if cache is not None:
        cache[key] = view
    return view


def failed_action(spec: TaskSpec, values: Mapping[str, Any]) -> int | None:
    """The first action whose outcome value is a failure (None: none recorded as failed)."""
    for a in spec.actions:
        if values.get(a.outcome) == ACTION_FAILURE:
            return a.index
    return None


def up_to_action(spec: TaskSpec, values: Mapping[str, Any], index: int, outcome: str) -> dict[str, Any]:
    """The values of the variables of action `index` and earlier (the later ones were not
    attempted), less `outcome` itself and the states measured after action `index` (where its
    cube came to rest is a result of the failure, not evidence about its cause)."""
    out = {}
    for k, v in values.items():
        if k == outcome or k == spec.outcome.name:
            continue
        var = spec.variable(k)
        a = var.action
        if a == index and var.is_measured and k not in {x.outcome for x in spec.actions}:
            continue
        if a is None or a <= index:
            out[k] = v
    return out


def action_of_record(spec: TaskSpec, intervals: Mapping[str, Any] | None) -> int | None:
    """The action an explanation record is about: the latest action among its variables."""
    acts = [spec.variable(v).action for v in (intervals or {}) if v in spec.variable_names]
    acts = [a for a in acts if a is not None]
    return max(acts) if acts else None


def action_counts(spec: TaskSpec, records: Iterable[Mapping[str, Any]]) -> dict[str, Any]:
    """Failures and explained failures per failed action, and the explained ones whose
    solution changes a variable of an earlier action than the one that failed (a
    timely-shifted cause)."""
    failures: dict[str, int] = {str(a.index): 0 for a in spec.actions}
    explained = dict(failures)
    earlier = 0
    for r in records:
        a = action_of_record(spec, r.get("intervals"))
        if a is None:
            continue
        failures[str(a)] += 1
        if r.get("found"):
            explained[str(a)] += 1
            if any((spec.variable(v).action or a) < a for v in r.get("changed") or ()):
                earlier += 1
    return {"failures_by_action": failures, "explained_by_action": explained, "explained_by_an_earlier_action": earlier}


def given_conditions(spec: TaskSpec, values: Mapping[str, Any]) -> dict[str, Any]:
    """The outcomes of earlier actions given in a query (`<outcome>=success`): its conditions."""
    outcomes = {a.outcome for a in spec.actions}
    return {k: v for k, v in values.items() if k in outcomes}


def p_sequence(model, states: Mapping[str, str], cache: dict | None = None) -> list[tuple[str, float]]:
    """The plan's chance action by action: [(outcome node, P(action i succeeds | the planned
    states of actions 1..i, every earlier action succeeded))] up to the latest action with a
    planned state, and last ("all") their product, P(the whole plan succeeds): never above
    the first action's P. Measured states and given outcomes in `states` are not used (the
    plan is what the robot sets; what the actions leave follows from it)."""
    spec = model.spec
    planned = {k: s for k, s in states.items()
               if k in spec.variable_names and spec.variable(k).action and not spec.variable(k).is_measured
               and k not in {a.outcome for a in spec.actions}}
    if not planned:
        return []
    last = max(spec.variable(k).action for k in planned)
    out, total = [], 1.0
    for a in spec.actions:
        if a.index > last:
            break
        view = action_model(model, a.index, cache)
        ev = {k: s for k, s in planned.items() if spec.variable(k).action <= a.index}
        ev.update({b.outcome: ACTION_SUCCESS for b in spec.actions if b.index < a.index and b.outcome in model.nodes})
        p = float(view.p_goal(ev))
        total *= p
        out.append((view.outcome, p))
    out.append(("all", total))
    return out
