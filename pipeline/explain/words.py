"""Sentences from the task spec's words (pipeline/tasks/<task>/task.yaml `words`), as in Table I.

An ordered variable whose failed interval lies above the solution's reads with its `up`
phrase ("too high": the value was higher than what would have worked), below with `down`.
Consecutive changed variables with the same subject share one sentence, joined with "and",
closed by the `relation` of the last of them, if it has one ("of the lower cube"). A categorical change reads
"<subject> <old name>; <new name> would have worked.".
"""

from __future__ import annotations

from typing import Mapping, Sequence

from pipeline.tasks import ACTION_FAILURE, ACTION_SUCCESS, TaskSpec, Variable


def _join(phrases: Sequence[str]) -> str:
    if len(phrases) == 1:
        return phrases[0]
    return ", ".join(phrases[:-1]) + " and " + phrases[-1]


def _name(var: Variable, state: str) -> str:
    return var.words.names.get(state, state)


def _is_ordered_with_words(var: Variable) -> bool:
    return var.kind in ("continuous", "ordinal") and bool(var.words.up or var.words.down)


def direction_phrase(var: Variable, order: Sequence[str], was: str, fix: str) -> str:
    """The `up` phrase if state `was` lies above `fix` in `order`, else the `down` phrase."""
    up = order.index(was) > order.index(fix)
    phrase = var.words.up if up else var.words.down
    return phrase or f"{'too high' if up else 'too low'} in {var.name}"


def contrast_sentence(
    spec: TaskSpec,
    states: Mapping[str, Sequence[str]],
    failure: Mapping[str, str],
    solution: Mapping[str, str],
    changed: Sequence[str],
) -> str:
    """The explanation of moving the `changed` variables from `failure` to `solution`.

    `states[var]` lists the variable's states in order (interval labels low to high);
    `changed` gives the order of the phrases (the search priority order).
    """
    sentences: list[str] = []
    group_subject: str | None = None
    group: list[tuple[str, str]] = []  # (phrase, relation)

    def flush() -> None:
        nonlocal group, group_subject
        if group:
            # The relation of the group's last variable closes the sentence ("too high and
            # too far to the front of the lower cube"); a variable without one ("too high")
            # ends it bare.
            body = " ".join([_join([p for p, _ in group]), group[-1][1]]).strip()
            sentences.append(f"{group_subject} {body}.")
        group, group_subject = [], None

    for name in changed:
        var = spec.variable(name)
        subject = var.words.subject or f"The {name}"
        if _is_ordered_with_words(var):
            if subject != group_subject:
                flush()
                group_subject = subject
            group.append((direction_phrase(var, states[name], failure[name], solution[name]), var.words.relation))
        else:
            flush()
            sentences.append(
                f"{subject} {_name(var, failure[name])}; {_name(var, solution[name])} would have worked."
            )
    flush()
    return _failed_action_prefix(spec, failure, " ".join(sentences))


def _failed_action_prefix(spec: TaskSpec, failure: Mapping[str, str], text: str) -> str:
    """In a multi-action task, name the action that failed: "The third cube fell because the
    first cube was stacked too far to the right of the base cube." (the action's `words`).
    The failed action is the first whose outcome state is a failure, else the last action
    with a given variable (later ones were not attempted, so their values are not given)."""
    if not spec.actions or not text:
        return text
    failed = [a for a in spec.actions if failure.get(a.outcome) == ACTION_FAILURE]
    if failed:
        action = failed[0]
    else:
        given = [spec.variable(v).action for v in failure if v in spec.variable_names and spec.variable(v).action]
        if not given:
            return text
        action = spec.action(max(given))
    if not action.words:
        return text
    who = action.words
    return f"{who[0].upper()}{who[1:]} fell because {text[0].lower()}{text[1:]}"


def no_solution_sentence(epsilon: float, best_p: float, max_changes: int, reason: str = "") -> str:
    """The result when nothing within the search limit reaches epsilon."""
    limit = {
        "max_changes": f" within {max_changes} interval changes",
        "max_nodes": " within the search's node limit",
    }.get(reason, "")
    if reason == "unreachable":
        return (
            f"No parametrization reaches P(success) > {epsilon:g} on enough training data; "
            f"the best possible is {best_p:.3f}."
        )
    return (
        f"No parametrization{limit} reaches P(success) > {epsilon:g} on enough training data; "
        f"the best found is {best_p:.3f}."
    )


def success_words(spec: TaskSpec, outcome: str | None = None) -> str:
    """What success reads as: the task's `success_words`, or for an action's own outcome
    variable its subject and success name ("the first cube stayed on top")."""
    if outcome is None or outcome == spec.outcome.name:
        return spec.outcome.success_words or "success"
    var = spec.variable(outcome)
    name = var.words.names.get(ACTION_SUCCESS, ACTION_SUCCESS)
    text = f"{var.words.subject} {name}".strip() if var.words.subject else f"{outcome} = {name}"
    return text[0].lower() + text[1:]


def success_sentence(spec: TaskSpec, p: float, epsilon: float, outcome: str | None = None) -> str:
    """The result when the given parametrization already reaches epsilon (`outcome`: the
    node rated, default the task's outcome)."""
    return f"Nothing to correct: P({success_words(spec, outcome)}) = {p:.3f} > {epsilon:g}."


# --- before acting: the Advisor speaks of the plan (the variables' `plan` words) ---------------


def _outcome_words(spec: TaskSpec, action: int | None) -> Variable | None:
    """The outcome variable whose words name what action `action` would do (its own outcome
    variable, also when the task's outcome plays it in the model)."""
    if action is None or not spec.actions:
        return None
    return spec.variable(spec.action(action).outcome)


def _amount(var: Variable, size: float | None) -> str:
    """'1.2 cm ' for a length in metres (as the intervals print), '' when no size is known."""
    if size is None:
        return ""
    if var.unit == "m":
        return f"{size * 100:.1f} cm "
    return f"{size:.3g} {var.unit} ".replace("  ", " ") if var.unit else f"{size:.3g} "


def plan_sentence(
    spec: TaskSpec,
    states: Mapping[str, Sequence[str]],
    planned: Mapping[str, str],
    advised: Mapping[str, str],
    changed: Sequence[str],
    sizes: Mapping[str, float],
    action: int | None,
    p_planned: float | None = None,
) -> str | None:
    """The Advisor's correction in the words of the plan: "Place the first cube 1.2 cm further
    to the left: as planned, the first cube would fall with P = 0.38." (`sizes`: |advised -
    planned| per changed continuous variable, SI units; `p_planned`: P(success) of the plan,
    its complement said). None when a changed variable has no `plan` words
    (the caller then uses the explanation's words)."""
    groups: list[tuple[str, list[str]]] = []
    for name in changed:
        var = spec.variable(name)
        pw = var.words.plan
        if pw is None or not pw.subject:
            return None
        if var.kind in ("continuous", "ordinal"):
            order = states[name]
            up = order.index(advised[name]) > order.index(planned[name])
            phrase = (pw.up if up else pw.down) or f"{'higher' if up else 'lower'} in {name}"
            text = f"{_amount(var, sizes.get(name))}{phrase}".strip()
        else:
            text = pw.names.get(advised[name], var.words.names.get(advised[name], advised[name]))
        if groups and groups[-1][0] == pw.subject:
            groups[-1][1].append(text)
        else:
            groups.append((pw.subject, [text]))
    body = "; ".join(f"{subject} {_join(texts)}" for subject, texts in groups)
    out = _outcome_words(spec, action)
    fall = out.words.plan.names.get(ACTION_FAILURE) if out is not None and out.words.plan else None
    if fall:
        chance = f" with P = {1.0 - p_planned:.2f}" if p_planned is not None else ""
        return f"{body}: as planned, {out.words.plan.subject} {fall}{chance}."
    return f"{body}."


def plan_success_sentence(spec: TaskSpec, p: float, epsilon: float, action: int | None, outcome: str | None = None) -> str:
    """A plan rated above epsilon, in the words of the plan: "Go ahead as planned: the first
    cube would stay on top (P = 0.970 > 0.95)."; the explanation's words when the task has no
    plan words for the action's outcome."""
    out = _outcome_words(spec, action)
    stay = out.words.plan.names.get(ACTION_SUCCESS) if out is not None and out.words.plan else None
    if not stay:
        return success_sentence(spec, p, epsilon, outcome)
    return f"Go ahead as planned: {out.words.plan.subject} {stay} (P = {p:.3f} > {epsilon:g})."
