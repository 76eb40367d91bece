"""Predict before acting, and correct (Diehl & Ramirez-Amaro, RAS 2023): the Advisor.

A robot about to execute an action asks for P(success) of its plan given what it has
observed (the history: the values of earlier actions); when P is not above epsilon it gets
the closest successful parametrization (the explain search, `pipeline.explain.search`) as
concrete values to execute.

Which variables the robot can change now is derived from the spec alone:
  * a variable's action is `Variable.action` when the spec gives one (a multi-action task:
    0 for the first action, 1 for the next, ...), else 0 (a single-action task);
  * the current action is the action of the plan's variables (all of the plan belongs to
    one action); history variables must belong to earlier actions and are evidence: the
    search holds them (`SearchSettings.fixed`), so advice never changes them;
  * of the plan, only variables the spec marks `actionable` can change (the search's rule).

Concrete values: a changed continuous variable gets the point of the solution's interval
nearest to the planned value, moved inside by `margin` times the interval's width (so a
value already inside stays where it is unless it is closer than the margin to an edge);
`margin` 0.5 is the midpoint. A changed categorical or ordinal variable gets the solution's
category. A plan rated above epsilon comes back unchanged; a plan exactly at epsilon is
not above it and is searched, as the explain search treats a tie.

One advisor: the Python API (`Advisor(model)`), `whyfail predict`, `whyfail serve` and the
prevent stage all build it from one `AdviseSettings` (its defaults are the `advise` section
of params.yaml; the params file overrides them), so the same plan gets the same answer
everywhere. An inventory (pipeline/explain/inventory.py; settings, or per request) limits
the corrections to what the lab can carry out.

Promises: when the model object offers `p_interval(states) -> {"p", "low", "high", "level"}`
(of the outcome's parent states), each Advice carries it for the plan (`plan_promise`) and
for what it advises (`promise`); otherwise both are None.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Mapping

from pipeline.errors import ParamsError, QueryError
from pipeline.explain.actions import action_model, per_action
from pipeline.explain.inventory import Allowed, Inventory, parse_inventory, resolve
from pipeline.explain.query import check_complete, nearest_inside, parse_assignments  # noqa: F401 - nearest_inside: the Advisor's rule, named here too
from pipeline.explain.records import explain_states
from pipeline.explain.search import Explainer, SearchSettings
from pipeline.explain.words import plan_sentence, plan_success_sentence
from pipeline.tasks import TaskSpec

# Explainers kept for inventories given per request (serve): beyond, the oldest is dropped.
MAX_REQUEST_INVENTORIES = 32
# Fallback searches kept (one per best rating met; a model has few distinct cell values).
MAX_FALLBACK_EXPLAINERS = 64


RATINGS = ("bound", "estimate")
# The settings a task may hold its own value of (AdviseSettings.tasks).
TASK_SETTINGS = ("epsilon", "min_support", "margin", "max_changes", "max_nodes", "rating", "quantile", "shrink",
                 "neighbours", "fallback_gain", "fallback_depth")


@dataclass(frozen=True)
class AdviseSettings:
    """The Advisor's settings: the one source of its defaults (params.yaml `advise`
    overrides them; `whyfail predict`/`serve` flags override those)."""

    # A plan is executed as it is when P(outcome in X_goal | plan, history) > epsilon.
    # Default: the best of benchmarks/advise_sweep.py (docs/advise.md).
    epsilon: float = 0.95
    # A correction's outcome-parent cell needs at least this many training rows (explain's).
    min_support: int = SearchSettings.min_support
    # A corrected value lies at least margin * (interval width) inside the solution's
    # interval (0.5: the midpoint).
    margin: float = 0.5
    # Search limits, as explain's.
    max_changes: int = SearchSettings.max_changes
    max_nodes: int = SearchSettings.max_nodes
    # Variables tried first, per task; a task not listed: its folder's defaults.explain.priority.
    priority: Mapping[str, tuple[str, ...]] = field(default_factory=dict)
    # Per task, what the lab can carry out (pipeline/explain/inventory.py; raw mappings or
    # parsed Inventory objects); a task not listed: no limit.
    inventory: Mapping[str, Any] = field(default_factory=dict)
    # What a plan is rated by (pipeline/explain/robust.py): "bound", the lower bound of P
    # (the cell's Beta quantile, and the worst physics variant of the training trials shrunk
    # towards the pooled share); "estimate", the point estimate (the paper's advisor).
    rating: str = "bound"
    quantile: float = 0.1
    shrink: float = 10.0
    # 1: a cell is rated by the worst bound of itself and its neighbouring intervals along
    # each actionable continuous variable (robust.py, "neighbours"); 0: the cell alone.
    # Measured on the left-out physics variants (docs/heldout.md, "Rated by the neighbours").
    neighbours: int = 1
    # When no correction within reach is rated above epsilon, the best rated one is advised
    # if its rating beats the plan's rating by at least this much (None: the plan is left as
    # it is, the paper's rule). Its search may go fallback_depth times max_changes deep.
    fallback_gain: float | None = 0.05
    fallback_depth: int = 4
    # Per task, settings in place of the ones above (any of TASK_SETTINGS), e.g.
    # {"<task>": {"epsilon": 0.85}}; a task not listed keeps the ones above.
    tasks: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        check_epsilon(self.epsilon)
        check_margin(self.margin)
        if self.rating not in RATINGS:
            raise ValueError(f"rating must be one of {', '.join(RATINGS)}, got {self.rating!r}")
        if self.neighbours not in (0, 1) or isinstance(self.neighbours, bool):
            raise ValueError(f"neighbours must be 0 or 1, got {self.neighbours!r}")
        if not 0.0 < self.quantile < 0.5 or not self.shrink >= 0.0:
            raise ValueError(f"quantile must be in (0, 0.5) and shrink >= 0; got {self.quantile}, {self.shrink}")
        if self.fallback_gain is not None and not 0.0 <= self.fallback_gain < 1.0:
            raise ValueError(f"fallback_gain must be in [0, 1) or None, got {self.fallback_gain}")
        if self.fallback_depth < 1:
            raise ValueError(f"fallback_depth must be >= 1, got {self.fallback_depth}")
        if self.min_support < 0 or self.max_changes < 1 or self.max_nodes < 1:
            raise ValueError(f"min_support must be >= 0, max_changes and max_nodes >= 1; got {self.min_support}, "
                             f"{self.max_changes}, {self.max_nodes}")
        for task, own in self.tasks.items():
            unknown = sorted(set(own) - set(TASK_SETTINGS))
            if unknown:
                raise ValueError(f"tasks.{task}: unknown setting(s) {', '.join(unknown)}; "
                                 f"a task may set {', '.join(TASK_SETTINGS)}")
            try:
                self.for_task(task)
            except ValueError as e:
                raise ValueError(f"tasks.{task}: {e}") from None

    def for_task(self, task: str) -> "AdviseSettings":
        """These settings with task `task`'s own (`tasks[task]`) in place of the common ones."""
        own = self.tasks.get(task)
        return replace(self, **own, tasks={}) if own else self

    def common_to_all(self, names) -> "AdviseSettings":
        """These settings with `names` dropped from every task's own: a value given for every
        task (a command-line flag, an API keyword) is not replaced by a task's params."""
        names = set(names)
        tasks = {t: {k: v for k, v in own.items() if k not in names} for t, own in self.tasks.items()}
        return replace(self, tasks={t: own for t, own in tasks.items() if own})

    def priority_of(self, spec: TaskSpec) -> tuple[str, ...]:
        """The search priority of `spec`'s task; ParamsError for a name not in the spec."""
        if spec.name in self.priority:
            priority = tuple(self.priority[spec.name])
        else:
            from pipeline.tasks import task_defaults

            priority = tuple(task_defaults("explain", "priority").get(spec.name, ()))
        unknown = [v for v in priority if v not in spec.variable_names]
        if unknown:
            raise ParamsError(f"advise.priority.{spec.name}: unknown variable(s) {', '.join(unknown)}; "
                              f"valid: {', '.join(v.name for v in spec.model_variables)}")
        return priority


def check_epsilon(epsilon: Any, name: str = "epsilon") -> float:
    """`epsilon` as a float in (0, 1); ValueError naming `name` otherwise."""
    if isinstance(epsilon, bool) or not isinstance(epsilon, (int, float)) or not 0.0 < epsilon < 1.0:
        raise ValueError(f"{name} must be a number in (0, 1), got {epsilon!r}")
    return float(epsilon)


def check_margin(margin: Any, name: str = "margin") -> float:
    """`margin` as a float in (0, 0.5]; ValueError naming `name` otherwise."""
    if isinstance(margin, bool) or not isinstance(margin, (int, float)) or not 0.0 < margin <= 0.5:
        raise ValueError(f"{name} must be a number in (0, 0.5], got {margin!r}")
    return float(margin)


def action_of(spec: TaskSpec) -> dict[str, int]:
    """Model variable -> index of the action it belongs to (0 when the spec names none)."""
    out = {}
    for v in spec.model_variables:
        a = getattr(v, "action", None)
        out[v.name] = int(a) if a is not None else 0
    return out


def results_of_actions(spec: TaskSpec) -> set[str]:
    """Model variables measured after their own action (a multi-action task's state that the
    next action inherits): unknown while that action is planned, evidence for later ones. A
    task without actions measures its setup before acting: none of its variables are results."""
    return {v.name for v in spec.model_variables if getattr(v, "action", None) and v.is_measured}


def values_from_json(spec: TaskSpec, raw: Any, where: str) -> dict[str, Any]:
    """A JSON object {name: value} checked exactly as `whyfail predict NAME=VALUE` items are
    (same messages): numbers in metres, categories by name."""
    if raw is None:
        return {}
    if not isinstance(raw, Mapping):
        raise QueryError(f"{where}: expected an object {{name: value}}, got {type(raw).__name__}")
    items = []
    for k, v in raw.items():
        if not isinstance(k, str) or "=" in k:
            raise QueryError(f"{where}: {k!r} is not a variable name")
        if isinstance(v, bool) or not isinstance(v, (int, float, str)):
            raise QueryError(f"{where}: {k}={json_repr(v)} is not a number or a category name")
        items.append(f"{k}={v!r}" if isinstance(v, float) else f"{k}={v}")
    return parse_assignments(spec, items)


def json_repr(v: Any) -> str:
    import json

    try:
        return json.dumps(v)
    except (TypeError, ValueError):
        return repr(v)


@dataclass(frozen=True)
class Advice:
    """The Advisor's answer for one planned action."""

    task: str
    # Index of the action advised (0 for a single-action task).
    action: int
    # P(outcome in X_goal | plan, history) and the threshold; None when no training trial has
    # the plan's outcome-parent configuration ("no support": the model has no estimate there).
    p_success: float | None
    epsilon: float
    # Whether the plan needed a correction (P not above epsilon), and whether one was found.
    correct: bool
    found: bool
    # Values as given (SI units, categories), and their intervals.
    plan: dict[str, Any]
    history: dict[str, Any]
    intervals: dict[str, str]
    outside_range: list[str]
    # Training rows of the plan's outcome-parent configuration (None if not all are given).
    support: int | None
    # What to execute: the plan with the changed variables moved (the plan itself when
    # nothing is changed), its intervals, P there, and its support.
    advised: dict[str, Any]
    advised_intervals: dict[str, str]
    changed: list[str]
    p_advised: float
    support_advised: int | None
    sentence: str
    # Variables the advice was allowed to change (actionable, of the current action).
    changeable: list[str]
    nodes_expanded: int = 0
    stop_reason: str = ""
    other_solutions: list[dict[str, Any]] = field(default_factory=list)
    # The margin used (fraction of an interval's width kept from its edges).
    margin: float = 0.5
    # The lab's object the advice uses (an inventory's object, by name), or None.
    lab_object: str | None = None
    # P with its interval, {"p", "low", "high", "level"}, of what is advised and of the
    # plan, when the model offers `p_interval`; else None.
    promise: dict[str, Any] | None = None
    plan_promise: dict[str, Any] | None = None
    # Whether the correction is the best rated within reach rather than one above epsilon
    # (AdviseSettings.fallback_gain).
    fallback: bool = False

    def to_json(self) -> dict[str, Any]:
        """A plain dict (JSON-ready; floats exact)."""
        return asdict(self)


class Advisor:
    """P(success) before acting, and the closest correction, from a learned model.

    `model` is a model folder (models/<task>, or an adapted models/<task>@<robot>) or a
    loaded CausalModel (anything with the search's model protocol, `to_states` and
    `intervals`). `settings` (AdviseSettings; default: its defaults, those of params.yaml)
    with keyword overrides: `Advisor(m, epsilon=0.9)` is `Advisor(m, AdviseSettings(epsilon=0.9))`.
    """

    def __init__(self, model: str | Path | Any, settings: AdviseSettings | None = None, *, cache: bool = True,
                 **overrides: Any):
        from dataclasses import replace

        if isinstance(model, (str, Path)):
            from pipeline.causal.model import CausalModel

            model = CausalModel.load(model)
        settings = settings or AdviseSettings()
        # The task's own settings (advise.tasks.<task>) in place of the common ones; keyword
        # overrides win over both.
        settings = settings.common_to_all(overrides).for_task(model.spec.name)
        if not isinstance(overrides.get("priority", {}), Mapping):  # a list: this task's priority
            overrides["priority"] = {**settings.priority, model.spec.name: tuple(overrides["priority"])}
        if overrides:
            settings = replace(settings, **overrides)
        from pipeline.causal.model import CausalModel
        from pipeline.explain.robust import RobustModel, RobustSettings, robust

        # A model of another kind (the search's protocol) is rated as it rates itself.
        if settings.rating == "bound" and isinstance(model, CausalModel) and not isinstance(model, RobustModel):
            model = robust(model, settings=RobustSettings(settings.quantile, settings.shrink, settings.neighbours))
        self.model_ = model
        self.spec_: TaskSpec = model.spec
        self.settings = settings
        self.epsilon = settings.epsilon
        self.min_support = settings.min_support
        self.margin = settings.margin
        self.settings_ = SearchSettings(
            epsilon=settings.epsilon, min_support=settings.min_support, max_changes=settings.max_changes,
            max_nodes=settings.max_nodes, priority=settings.priority_of(self.spec_),
        )
        self.actions_ = action_of(self.spec_)
        self.results_ = results_of_actions(self.spec_)
        # cache=False asks the model at every search node (a baseline for benchmarks).
        self.cache = cache
        self._explainers: dict[tuple, Explainer] = {}
        self._request_keys: list[tuple] = []
        self._fallback_keys: list[tuple] = []
        self._parents = list(model.parents(model.outcome))
        # A multi-action task whose action outcomes are nodes: each action is rated by its
        # own outcome (pipeline/explain/actions.py); the views per action, cached.
        self.per_action_ = per_action(model)
        self._views: dict = {}
        # The inventory of the settings for this task, checked against the spec and the model
        # now (InventoryError naming what no correction could satisfy).
        raw = settings.inventory.get(self.spec_.name)
        self.inventory_: Allowed | None = self.allowed(raw, "advise.inventory." + self.spec_.name) if raw else None

    def allowed(self, raw: Any, where: str = "inventory") -> Allowed | None:
        """An inventory (raw mapping or Inventory) parsed and resolved against this model."""
        if raw is None:
            return None
        inv = raw if isinstance(raw, Inventory) else parse_inventory(self.spec_, raw, where)
        if not inv.variables and not inv.objects:
            return None
        return resolve(inv, self.model_, where)

    def model_for(self, action: int):
        """The model whose outcome rates action `action` (the task's model when the actions'
        outcomes are not nodes)."""
        if not self.per_action_:
            return self.model_
        return action_model(self.model_, action, self._views)

    def explainer(self, fixed: tuple[str, ...], action: int | None = None, allowed: Allowed | None = None,
                  per_request: bool = False, epsilon: float | None = None) -> Explainer:
        """The (cached) explainer that never changes `fixed`, rating action `action`, moving
        only within `allowed` (an inventory resolved by `allowed()`); `epsilon` (the
        fallback's search: the best rating within reach) in place of the settings'."""
        key = (fixed, action if self.per_action_ else None, allowed.key if allowed else None, epsilon)
        ex = self._explainers.get(key)
        if ex is None:
            from dataclasses import replace

            model = self.model_for(action) if action is not None else self.model_
            limits = {"allowed": allowed.allowed, "joint": allowed.joint} if allowed else {}
            if epsilon is not None:
                limits.update(epsilon=epsilon, max_changes=self.settings_.max_changes * self.settings.fallback_depth)
            ex = Explainer(model, replace(self.settings_, fixed=fixed, **limits), cache=self.cache)
            if epsilon is not None:
                self._fallback_keys.append(key)
                if len(self._fallback_keys) > MAX_FALLBACK_EXPLAINERS:
                    self._explainers.pop(self._fallback_keys.pop(0), None)
            if per_request:
                self._request_keys.append(key)
                if len(self._request_keys) > MAX_REQUEST_INVENTORIES:
                    self._explainers.pop(self._request_keys.pop(0), None)
            self._explainers[key] = ex
        return ex

    def current_action(self, plan: Mapping[str, Any], history: Mapping[str, Any]) -> int:
        """The action of the plan's variables; QueryError if the plan spans several actions or
        the history holds a variable of this action or a later one."""
        acts = sorted({self.actions_[v] for v in plan})
        if len(acts) != 1:
            raise QueryError(
                "plan: all planned variables must belong to one action; got "
                + ", ".join(f"{v} (action {self.actions_[v]})" for v in plan)
            )
        late = [v for v in history if self.actions_[v] >= acts[0]]
        if late:
            raise QueryError(
                f"history: {', '.join(late)} belong(s) to action {acts[0]} or later; the history holds "
                f"values of earlier actions only (the plan is action {acts[0]})"
            )
        return acts[0]

    def advise(self, plan: Mapping[str, Any], history: Mapping[str, Any] | None = None,
               inventory: Any = None) -> Advice:
        """Advice for executing `plan` (model variable -> value, SI units or category, in
        any case) after `history` (values of earlier actions, evidence). Values are checked
        as in `parse_assignments` (QueryError naming the variable). `inventory` (a mapping as
        in pipeline/explain/inventory.py, or an Inventory) replaces the settings' inventory
        for this call (InventoryError naming what is wrong)."""
        spec, m = self.spec_, self.model_
        plan = values_from_json(spec, plan, "plan")
        history = values_from_json(spec, history, "history")
        allowed = self.inventory_ if inventory is None else self.allowed(inventory)
        both = sorted(set(plan) & set(history))
        if both:
            raise QueryError(f"{', '.join(both)} given in both the plan and the history")
        if not plan:
            raise QueryError("plan: no variables given")
        action = self.current_action(plan, history)
        if early := sorted(set(plan) & self.results_):
            raise QueryError(
                f"plan: {', '.join(early)} is measured after action {action}, not known before it; "
                f"give it in the history of a later action"
            )
        given = {**history, **plan}
        rated = self.model_for(action)
        parents = list(rated.parents(rated.outcome))
        # Parents of the outcome up to the current action must be known; later ones are
        # marginalized (not planned yet).
        required = [p for p in parents if self.actions_.get(p, 0) <= action and p not in self.results_
                    or self.actions_.get(p, 0) < action]
        check_complete(spec, given, required, where="plan")
        states, outside = m.to_states(given)
        fixed = tuple(sorted(v for v in states if v not in plan or self.actions_[v] != action))
        ex = self.explainer(fixed, action, allowed, per_request=inventory is not None and allowed is not None)
        start = {v: s for v, s in states.items() if v in ex.relevant}
        result, sentence = explain_states(ex, start)
        support = self._support(states, rated)
        p_now = result.p_now
        if support == 0:
            # The model's P there is the uniform placeholder of a cell never seen in training.
            p_now = None
        changeable = list(result.searchable)
        correct = not (result.p_now > self.epsilon)
        gain = self.settings.fallback_gain
        fallback = False
        if correct and not result.found and gain is not None and support != 0 and result.best_p >= result.p_now + gain \
                and result.stop_reason != "not_searched":
            # Nothing within reach is rated above epsilon: the closest of the best rated, when
            # its rating beats the plan's by `gain` (ratings: the bounds, by default).
            fb = self.explainer(fixed, action, allowed, per_request=inventory is not None,
                                epsilon=math.nextafter(result.best_p, -math.inf))
            again = fb.search_cached(start)
            if again.found:
                result, fallback = again, True
        advised = dict(plan)
        adv_states = dict(states)
        changed: list[str] = []
        p_adv = result.p_now
        others: list[dict[str, Any]] = []
        used = None
        if correct and result.found:
            sol = result.solution
            changed = list(sol.changed)
            for v in changed:
                adv_states[v] = sol.states[v]
            group = allowed.object_names if allowed else ()
            if any(v in group for v in changed):
                # One of the lab's objects: all of its variables take its values.
                used = allowed.choose_object(m, adv_states, plan)
                if used is None:  # pragma: no cover - the search's goal test chose its states
                    raise AssertionError(f"no object of the inventory has the states {adv_states}")
                for v in group:
                    if v in plan:
                        advised[v] = used.get(v)
                changed += [v for v in group if v in plan and v not in changed and advised[v] != plan[v]]
            for v in sol.changed:
                if v in group:
                    continue
                target = sol.states[v]
                if v in m.intervals:
                    iv = m.intervals[v]
                    lo, hi = iv.bounds(list(iv.labels).index(target))
                    advised[v] = nearest_inside(plan[v], lo, hi, self.margin)
                    if allowed is not None:
                        advised[v] = allowed.value(m, v, target, plan[v], advised[v])
                else:
                    advised[v] = target
            p_adv = sol.p
            check, _ = m.to_states({v: advised[v] for v in changed})
            if any(check[v] != adv_states[v] for v in changed):  # pragma: no cover - an invariant
                raise AssertionError(f"advised values {advised} leave the solution's intervals {sol.states}")
            others = [{"intervals": {v: o.states[v] for v in o.changed}, "p": o.p, "changed": list(o.changed)}
                      for o in result.others]
            # Before acting the words are of the plan (the spec's `plan` words), not the past.
            sizes = {v: abs(advised[v] - plan[v]) for v in sol.changed
                     if isinstance(advised[v], float) and isinstance(plan[v], float)}
            said = plan_sentence(spec, {v: m.states(v) for v in sol.changed}, states, sol.states, list(sol.changed),
                                 sizes, action if spec.actions else None, p_now)
            sentence = said or sentence
            if fallback:
                sentence = (f"No correction within reach is rated above P = {self.epsilon:.2f}; the best rated "
                            f"(P = {sol.p:.2f}): " + sentence)
            if used is not None:
                sentence += f" Use the lab's {used.name}."
        elif not correct:
            sentence = plan_success_sentence(spec, result.p_now, self.epsilon, action if spec.actions else None,
                                             rated.outcome)
        elif allowed is not None:
            sentence += " (Corrections were limited to the lab's inventory.)"
        if support == 0:
            sentence = no_support_sentence(rated, {p: states[p] for p in rated.parents(rated.outcome)}) + (
                " " + sentence if correct and result.found else "")
        return Advice(
            task=spec.name,
            action=action,
            p_success=p_now,
            epsilon=self.epsilon,
            correct=correct,
            found=bool(correct and result.found),
            plan=dict(plan),
            history=dict(history),
            intervals={v: states[v] for v in plan if v in states},
            outside_range=[v for v in plan if v in set(outside)],
            support=support,
            advised=advised,
            advised_intervals={v: adv_states[v] for v in plan if v in adv_states},
            changed=changed,
            p_advised=p_adv,
            support_advised=self._support(adv_states, rated),
            sentence=sentence,
            changeable=changeable,
            nodes_expanded=result.nodes_expanded,
            stop_reason=result.stop_reason,
            other_solutions=others,
            margin=self.margin,
            lab_object=used.name if used is not None else None,
            promise=promise_of(rated, adv_states),
            plan_promise=promise_of(rated, states),
            fallback=fallback,
        )

    def _support(self, states: Mapping[str, str], model=None) -> int | None:
        model = model or self.model_
        parents = list(model.parents(model.outcome))
        if any(p not in states for p in parents):
            return None
        return int(model.support(model.outcome, {p: states[p] for p in parents}))


def promise_of(model, states: Mapping[str, str]) -> dict[str, Any] | None:
    """`model.p_interval` of the outcome's parent states ({"p", "low", "high", "level"}), when
    the model offers it and every parent is known; else None."""
    p_interval = getattr(model, "p_interval", None)
    if p_interval is None:
        return None
    parents = list(model.parents(model.outcome))
    if any(p not in states for p in parents):
        return None
    out = p_interval({p: states[p] for p in parents})
    return None if out is None else dict(out)


def no_support_sentence(model, config: Mapping[str, str]) -> str:
    """What a plan in a cell without training trials reads as (instead of the placeholder P)."""
    cell = ", ".join(f"{k} = {v}" for k, v in config.items())
    return f"No support: no training trial has {cell}; P({model.outcome}) is not estimated there."


def change_size(advice: Advice) -> dict[str, float]:
    """|advised - planned| per changed continuous variable (SI units)."""
    out = {}
    for v in advice.changed:
        a, b = advice.advised[v], advice.plan[v]
        if isinstance(a, float) and isinstance(b, float) and math.isfinite(a - b):
            out[v] = abs(a - b)
    return out
