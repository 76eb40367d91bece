"""A query's values: `name=value` arguments checked against the task spec and the model."""

from __future__ import annotations

import math
from typing import Any, Iterable, Mapping, Sequence

from pipeline.errors import QueryError
from pipeline.tasks import ACTION_SUCCESS, NOT_ATTEMPTED, TaskSpec, match_category


def parse_assignments(spec: TaskSpec, items: Iterable[str]) -> dict[str, Any]:
    """`["a=0.015", "b=Red"]` -> {"a": 0.015, "b": "Red"} for variables a, b of `spec`, validated.

    Continuous values are numbers in the spec's unit (metres); categories are the spec's, in
    any case (`low` is `Low`, as operator sheets are read: `match_category`). QueryError lists
    the valid names or values on any mistake.
    """
    model_vars = {v.name: v for v in spec.model_variables}
    valid = ", ".join(model_vars)
    values: dict[str, Any] = {}
    for item in items:
        name, sep, raw = item.partition("=")
        name, raw = name.strip(), raw.strip()
        if not sep or not name or not raw:
            raise QueryError(f"{item!r}: expected name=value, e.g. {next(iter(model_vars))}=0.01; variables: {valid}")
        if name in values:
            raise QueryError(f"{name!r} is given twice")
        if name not in model_vars:
            hint = ""
            if name in spec.variable_names:
                hint = " (it is not a variable of the causal model)"
            raise QueryError(f"task {spec.name!r} has no model variable {name!r}{hint}; valid: {valid}")
        var = model_vars[name]
        if var.is_continuous:
            try:
                x = float(raw)
            except ValueError:
                raise QueryError(f"{name}={raw!r}: not a number (unit: {var.unit})") from None
            if not math.isfinite(x):
                raise QueryError(f"{name}={raw!r}: not a finite number")
            if var.physical_range and not var.physical_range[0] <= x <= var.physical_range[1]:
                lo, hi = var.physical_range
                raise QueryError(
                    f"{name}={x:g} {var.unit} is outside the physically plausible range [{lo:g}, {hi:g}] {var.unit}"
                )
            values[name] = x
        else:
            category = match_category(var.categories, raw)
            if category is None:
                raise QueryError(f"{name}={raw!r}: not a category of {name}; valid: {', '.join(var.categories)}")
            values[name] = category
    return values


def check_complete(spec: TaskSpec, values: Mapping[str, Any], required: Sequence[str], where: str = "query") -> None:
    """QueryError if a variable the outcome depends on directly (`required`) is missing, or,
    in a multi-action task, if an action's values are given without an earlier action's
    (`check_action_order`); there the outcome's parents that are results of the actions
    (their outcomes and measured states) are not required: they are inferred."""
    if spec.actions:
        check_action_order(spec, values, where)
        required = [v for v in required if not spec.variable(v).is_measured]
    missing = [v for v in required if v not in values]
    if missing:
        optional = [v.name for v in spec.model_variables if v.name not in required]
        raise QueryError(
            f"{where}: missing {', '.join(missing)}; required (the parents of {spec.outcome.name} "
            f"in the model): {', '.join(required)}; optional: {', '.join(optional) or 'none'}"
        )


def check_action_order(spec: TaskSpec, values: Mapping[str, Any], where: str = "query") -> None:
    """QueryError naming what is missing when values of a later action are given but a
    sampled model variable of an earlier action is not (a tower's third cube stands on the
    first two: their placement must be known)."""
    given = [spec.variable(v).action for v in values if v in spec.variable_names and spec.variable(v).action]
    if not given:
        return
    last = max(given)
    missing = [
        v.name for v in spec.model_variables
        if v.action is not None and v.action < last and not v.is_measured and v.name not in values
    ]
    if missing:
        later = [v for v in values if v in spec.variable_names and spec.variable(v).action == last]
        raise QueryError(
            f"{where}: values of action {last} are given ({', '.join(later)}) but not those of the actions "
            f"before it: missing {', '.join(missing)}"
        )
    check_history(spec, values, where)


def check_history(spec: TaskSpec, values: Mapping[str, Any], where: str = "query") -> None:
    """QueryError unless the outcomes of the actions before the latest action given are given
    and successes. Action i is attempted only when every earlier action succeeded, so a value
    of action i without those outcomes would silently assume them (the network's `na` states
    make a given later value imply every earlier success), and one after a failed (or not
    attempted) action describes something that never happens."""
    model_vars = {v.name for v in spec.model_variables}
    outcomes = {a.outcome: a.index for a in spec.actions if a.outcome in model_vars}
    acts = [spec.variable(v).action for v in values if v in spec.variable_names and spec.variable(v).action]
    # An action's own outcome given as a success or failure means the action happened.
    acts += [outcomes[v] for v, x in values.items() if v in outcomes and x != NOT_ATTEMPTED]
    if not acts:
        return
    last = max(acts)
    for a in spec.actions:
        if a.index >= last or a.outcome not in outcomes or a.outcome not in values:
            continue
        if values[a.outcome] != ACTION_SUCCESS:
            later = [v for v in values if v in spec.variable_names and (spec.variable(v).action or 0) > a.index
                     and v != a.outcome]
            raise QueryError(
                f"{where}: impossible history: {a.outcome}={values[a.outcome]}, yet {', '.join(later)} of a later "
                f"action are given; an action after one that did not succeed is never attempted"
            )
    if any(values.get(o) == NOT_ATTEMPTED and i == 1 for o, i in outcomes.items()):
        raise QueryError(f"{where}: impossible history: the first action is always attempted")
    missing = [o for o, i in outcomes.items() if i < last and o not in values]
    if missing:
        later = [v for v in values if v in spec.variable_names and spec.variable(v).action == last]
        raise QueryError(
            f"{where}: values of action {last} are given ({', '.join(later)}) but not the outcome of the actions "
            f"before it; action {last} is attempted only if they succeeded: give "
            f"{' '.join(f'{o}={ACTION_SUCCESS}' for o in missing)} (missing history: {', '.join(missing)})"
        )


def p_model_at(model, states: dict[str, str]) -> tuple[float, str]:
    """(P(goal | states), "evidence"); if those states have probability 0 under the model
    (e.g. a container size never simulated for its type), (P(goal | do(states)), "do")."""
    try:
        return float(model.p_goal(dict(states))), "evidence"
    except QueryError:
        return float(model.p_goal({}, do=dict(states))), "do"


def nearest_inside(x: float, lo: float, hi: float, margin: float) -> float:
    """The point of [lo, hi] nearest to `x`, at least margin * (hi - lo) from both edges."""
    if not 0.0 < margin <= 0.5:
        raise ValueError(f"margin must be in (0, 0.5], got {margin}")
    d = margin * (hi - lo)
    return min(max(float(x), lo + d), hi - d)
