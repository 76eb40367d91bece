"""Tasks: the registry of task folders and their declarative specs.

A task is one folder (a Python package), found through `registry()` like Gymnasium finds its
environments:

  <package>/task.yaml    the spec: every variable's name, kind, unit, sampling, whether the
                         robot can act on it, the action it belongs to, the outcome and its goal
                         values, explanation words, measured-variable knobs, and `defaults`
                         (per stage: trial count, explain priority, sim2real points, ...)
  <package>/scene.py     the pybullet scene (`Scene(world, physics)`, see pipeline.sim.scene)
  <package>/physics.py   its physics profiles (`PROFILES`: profile name -> PhysicsProfile)
  <package>/geometry.py  how the review draws its bodies (`bodies(values)`, `EYE`)

The folders under this package are registered by themselves; a lab's own task can live in
its own package and register through the entry point group ``whyfail.tasks`` (name = task
name, value = the package, e.g. ``pouring = "mylab.pouring"``) or by calling `register`.
Nothing outside the task folders names a task or its variables.
"""

from __future__ import annotations

import functools
import importlib
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import resources
from typing import TYPE_CHECKING, Any, Sequence

from pipeline.errors import SpecError

if TYPE_CHECKING:  # numpy and yaml are imported where used: listing the tasks needs neither
    import numpy as np

KINDS = ("continuous", "ordinal", "categorical")


@dataclass(frozen=True)
class Words:
    """Words for sentences. `up` reads when the failure's interval lies above the solution's."""

    # Start of the sentence, e.g. "The upper cube was stacked".
    subject: str = ""
    # Phrase when the failed value was higher than the solution's ("too high").
    up: str = ""
    # Phrase when the failed value was lower than the solution's ("too low").
    down: str = ""
    # Words closing the sentence ("of the lower cube"), if any.
    relation: str = ""
    # Category -> noun phrase ("Glass" -> "a glass").
    names: dict[str, str] = field(default_factory=dict)
    # The same words before acting (the Advisor speaks of the plan): "Place the first cube",
    # "further to the left" (`up`: the correction moves the value up), "would fall"; None: the
    # task has no plan words for this variable (the Advisor then uses the words above).
    plan: "Words | None" = None


def _words(words: dict) -> Words:
    """A variable's `words` mapping of task.yaml (with its optional `plan` words)."""
    plan = words.get("plan")
    return Words(
        subject=words.get("subject", ""),
        up=words.get("up", ""),
        down=words.get("down", ""),
        relation=words.get("relation", ""),
        names={str(k): str(v) for k, v in (words.get("names") or {}).items()},
        plan=_words(plan) if isinstance(plan, dict) else None,
    )


@dataclass(frozen=True)
class Variable:
    """One variable of a task."""

    name: str
    # continuous, ordinal or categorical.
    kind: str
    # SI unit ("m"); "" for categories.
    unit: str = ""
    # {"uniform": [lo, hi]}, {"choice": [...]}, or {"measured": "how"}.
    sample: dict[str, Any] = field(default_factory=dict)
    # Drawn independently at random by the experiment: nothing can cause it.
    randomized: bool = False
    # The robot (or operator) can set it before acting.
    actionable: bool = False
    # Part of the causal model (False for experiment-only knobs, such as a scale drawn to
    # build a container whose sizes are then measured).
    model: bool = True
    # Default number of equal-frequency intervals (continuous variables).
    bins: int | None = None
    # Values outside this range are physically implausible (input validation).
    physical_range: tuple[float, float] | None = None
    # Ordered states of an ordinal or categorical variable.
    categories: tuple[str, ...] = ()
    words: Words = field(default_factory=Words)
    # The action (1, 2, ...) of a multi-action task this variable belongs to; None: the task's.
    action: int | None = None
    # A measured variable set through a sampled knob: (knob variable, variable selecting the
    # scene's inverse, name of the inverse function in the scene module), else None.
    knob: tuple[str, str, str] | None = None
    # A fixed relation to another categorical variable: (parent, {parent category: this
    # variable's category}), e.g. a container type that always has one curvature.
    determined_by: tuple[str, dict[str, str]] | None = None

    @property
    def is_continuous(self) -> bool:
        return self.kind == "continuous"

    @property
    def is_measured(self) -> bool:
        return "measured" in self.sample

    @property
    def sample_range(self) -> tuple[float, float] | None:
        if "uniform" in self.sample:
            lo, hi = self.sample["uniform"]
            return float(lo), float(hi)
        return None


@dataclass(frozen=True)
class Outcome:
    name: str
    # Outcome values that count as success (X_goal).
    goal: tuple[bool, ...] = (True,)
    success_words: str = ""


@dataclass(frozen=True)
class Action:
    """One action of a multi-action task: its index (1, 2, ...) and its own outcome variable."""

    index: int
    # A categorical variable of the spec with states `ACTION_STATES`.
    outcome: str
    # Noun phrase naming the action's body in sentences ("the third cube").
    words: str = ""


# States of an action's outcome variable: an action after a failed one is not attempted.
ACTION_SUCCESS, ACTION_FAILURE, NOT_ATTEMPTED = "success", "failure", "not_attempted"
ACTION_STATES = (ACTION_SUCCESS, ACTION_FAILURE, NOT_ATTEMPTED)
# Model state of an action's continuous variable that was not recorded because the action was
# not attempted (sampled variables) or did not leave a standing result (measured ones).
ABSENT = "na"


@dataclass(frozen=True)
class TaskSpec:
    name: str
    description: str
    # The scene module, importable (e.g. "<package>.scene").
    scene: str
    bodies: tuple[str, ...]
    outcome: Outcome
    variables: tuple[Variable, ...]
    # The actions of a multi-action task, in time order (empty: one action).
    actions: tuple[Action, ...] = ()

    def action_of(self, name: str) -> int | None:
        """The action index of variable `name` (None: not tied to an action; the task's
        outcome comes after every action)."""
        if name == self.outcome.name:
            return None
        return self.variable(name).action

    def action(self, index: int) -> Action:
        return self.actions[index - 1]

    def tier(self, name: str) -> int:
        """Time order of a variable for learning: 0 before any action, i for action i, and
        after every action for the task's outcome."""
        if name == self.outcome.name:
            return len(self.actions) + 1
        a = self.variable(name).action
        return 0 if a is None else a

    def absent_when(self, name: str) -> tuple[str, tuple[str, ...]] | None:
        """(action outcome variable, its states) under which variable `name` is legitimately
        null: a variable of action i > 1 (sampled or measured) when action i was not
        attempted. None if it must always be recorded."""
        var = self.variable(name)
        if var.action is None or var.action < 2 or name == self.action(var.action).outcome:
            return None
        return self.action(var.action).outcome, (NOT_ATTEMPTED,)

    def gate_of(self, name: str) -> str | None:
        """The previous action's outcome for a sampled variable of action i > 1 (whether the
        action happens at all depends on it), else None."""
        var = self.variable(name)
        if var.action is None or var.action < 2 or var.is_measured or name == self.action(var.action).outcome:
            return None
        return self.action(var.action - 1).outcome

    @property
    def measured_knobs(self) -> dict[str, tuple[str, str, str]]:
        """Measured variable -> (sampled knob, selector variable, inverse function name)."""
        return {v.name: v.knob for v in self.variables if v.knob is not None}

    def variable(self, name: str) -> Variable:
        for v in self.variables:
            if v.name == name:
                return v
        raise SpecError(
            f"task {self.name!r} has no variable {name!r}; valid: {', '.join(self.variable_names)}"
        )

    @property
    def variable_names(self) -> list[str]:
        return [v.name for v in self.variables]

    @property
    def model_variables(self) -> list[Variable]:
        """Variables that are nodes of the causal model (the outcome excluded)."""
        return [v for v in self.variables if v.model]

    @property
    def model_nodes(self) -> list[str]:
        """Every node of the causal model, the outcome last."""
        return [v.name for v in self.model_variables] + [self.outcome.name]

    @property
    def sampled_variables(self) -> list[Variable]:
        return [v for v in self.variables if not v.is_measured]


def _parse_variable(task: str, raw: dict[str, Any]) -> Variable:
    try:
        name = raw["name"]
        kind = raw["kind"]
    except KeyError as e:
        raise SpecError(f"task {task!r}: a variable lacks {e.args[0]!r}: {raw}") from None
    if kind not in KINDS:
        raise SpecError(f"task {task!r}, variable {name!r}: kind {kind!r} not in {KINDS}")
    sample = dict(raw.get("sample") or {})
    if len(sample) != 1 or next(iter(sample)) not in ("uniform", "choice", "measured"):
        raise SpecError(f"task {task!r}, variable {name!r}: sample must be one of uniform/choice/measured")
    if "uniform" in sample:
        lo, hi = sample["uniform"]
        if not lo < hi:
            raise SpecError(f"task {task!r}, variable {name!r}: range min {lo} >= max {hi}")
    cats = tuple(str(c) for c in raw.get("categories", ()))
    if kind != "continuous" and not cats:
        raise SpecError(f"task {task!r}, variable {name!r}: a {kind} variable needs categories")
    words = raw.get("words") or {}
    unknown = set(raw) - {
        "name", "kind", "unit", "sample", "randomized", "actionable", "model", "bins",
        "physical_range", "categories", "words", "action", "knob", "determined_by",
    }
    if unknown:
        raise SpecError(f"task {task!r}, variable {name!r}: unknown keys {sorted(unknown)}")
    pr = raw.get("physical_range")
    knob = raw.get("knob")
    if knob is not None and set(knob) != {"variable", "selector", "inverse"}:
        raise SpecError(f"task {task!r}, variable {name!r}: knob needs exactly variable, selector, inverse")
    det = raw.get("determined_by")
    if det is not None:
        if not isinstance(det, dict) or len(det) != 1 or not isinstance(next(iter(det.values())), dict):
            raise SpecError(f"task {task!r}, variable {name!r}: determined_by must be {{parent: {{parent category: category}}}}")
        parent, mapping = next(iter(det.items()))
        det = (str(parent), {str(k): str(v) for k, v in mapping.items()})
    return Variable(
        name=name,
        kind=kind,
        unit=str(raw.get("unit", "")),
        sample=sample,
        randomized=bool(raw.get("randomized", False)),
        actionable=bool(raw.get("actionable", False)),
        model=bool(raw.get("model", True)),
        bins=raw.get("bins"),
        physical_range=(float(pr[0]), float(pr[1])) if pr else None,
        categories=cats,
        words=_words(words),
        action=int(raw["action"]) if raw.get("action") is not None else None,
        knob=(str(knob["variable"]), str(knob["selector"]), str(knob["inverse"])) if knob else None,
        determined_by=det,
    )


def _check_determined(spec: TaskSpec) -> None:
    """A determined_by relation maps every category of a categorical parent to one of ours."""
    for v in spec.variables:
        if v.determined_by is None:
            continue
        parent, mapping = v.determined_by
        where = f"task {spec.name!r}, variable {v.name!r}: determined_by"
        if parent not in spec.variable_names or spec.variable(parent).is_continuous or v.is_continuous:
            raise SpecError(f"{where}: {parent!r} must be a categorical variable of the task, and so must {v.name!r}")
        if set(mapping) != set(spec.variable(parent).categories):
            raise SpecError(f"{where}: must map each of {parent}'s categories {list(spec.variable(parent).categories)}, got {list(mapping)}")
        if bad := sorted(set(mapping.values()) - set(v.categories)):
            raise SpecError(f"{where}: {bad} are not categories of {v.name!r} {list(v.categories)}")


def parse_task(raw: dict[str, Any], package: str | None = None) -> TaskSpec:
    """Build a TaskSpec from its YAML mapping; `scene` is a module of `package` if given."""
    name = raw.get("name", "?")
    try:
        out = raw["outcome"]
        actions = tuple(
            Action(index=int(a["index"]), outcome=str(a["outcome"]), words=str(a.get("words", "")))
            for a in raw.get("actions") or ()
        )
        spec = TaskSpec(
            name=name,
            description=raw.get("description", ""),
            scene=f"{package}.{raw['scene']}" if package else raw["scene"],
            bodies=tuple(raw["bodies"]),
            outcome=Outcome(
                name=out["name"],
                goal=tuple(bool(g) for g in out.get("goal", [True])),
                success_words=out.get("success_words", ""),
            ),
            variables=tuple(_parse_variable(name, v) for v in raw["variables"]),
            actions=actions,
        )
    except KeyError as e:
        raise SpecError(f"task {name!r}: missing key {e.args[0]!r}") from None
    names = spec.variable_names
    if len(set(names)) != len(names):
        raise SpecError(f"task {name!r}: duplicate variable names in {names}")
    _check_actions(spec)
    _check_determined(spec)
    return spec


def _check_actions(spec: TaskSpec) -> None:
    """SpecError unless actions are numbered 1..n, each with a categorical outcome variable of
    `ACTION_STATES` in its own action, and every variable's action is one of them."""
    if [a.index for a in spec.actions] != list(range(1, len(spec.actions) + 1)):
        raise SpecError(f"task {spec.name!r}: actions must be numbered 1, 2, ... in order")
    indices = {a.index for a in spec.actions}
    for v in spec.variables:
        if v.action is not None and v.action not in indices:
            raise SpecError(f"task {spec.name!r}, variable {v.name!r}: action {v.action} is not declared")
    for a in spec.actions:
        v = spec.variable(a.outcome)
        if v.action != a.index or tuple(v.categories) != ACTION_STATES:
            raise SpecError(
                f"task {spec.name!r}: outcome {a.outcome!r} of action {a.index} must be a variable of "
                f"action {a.index} with categories {list(ACTION_STATES)}"
            )


# --- the registry -------------------------------------------------------------------------
ENTRY_POINT_GROUP = "whyfail.tasks"
SPEC_FILE = "task.yaml"


@dataclass(frozen=True)
class Task:
    """A registered task folder: a package holding task.yaml, scene.py, physics.py, geometry.py."""

    name: str
    package: str

    def _raw(self) -> dict[str, Any]:
        return _read_spec(self.package)

    def spec(self) -> TaskSpec:
        """The task's spec (its `scene` resolved to the folder's module)."""
        spec = parse_task(self._raw(), self.package)
        if spec.name != self.name:
            raise SpecError(f"{self.package}/{SPEC_FILE}: names task {spec.name!r}, registered as {self.name!r}")
        return spec

    def defaults(self, stage: str) -> dict[str, Any]:
        """The folder's defaults for `stage` (task.yaml `defaults.<stage>`), {} if none."""
        return dict((self._raw().get("defaults") or {}).get(stage) or {})

    def module(self, name: str):
        """The folder's module `name` (scene, physics, geometry); SpecError if it has none."""
        full = f"{self.package}.{name}"
        try:
            return importlib.import_module(full)
        except ModuleNotFoundError as e:
            if e.name == full:
                raise SpecError(f"task {self.name!r}: its folder {self.package} has no module {name}.py") from None
            raise

    def profiles(self) -> dict[str, Any]:
        """Physics profile name -> PhysicsProfile (the folder's physics.PROFILES)."""
        return dict(self.module("physics").PROFILES)

    def geometry(self):
        """The folder's review geometry module (`bodies(values)`, `EYE`)."""
        return self.module("geometry")


@functools.lru_cache(maxsize=None)
def _read_spec(package: str) -> dict[str, Any]:
    try:
        text = resources.files(package).joinpath(SPEC_FILE).read_text()
    except (ModuleNotFoundError, FileNotFoundError) as e:
        raise SpecError(f"task package {package!r}: no {SPEC_FILE} ({e})") from None
    import yaml

    # libyaml's safe loader when present (the same documents, ~10x faster than pure Python).
    return yaml.load(text, Loader=getattr(yaml, "CSafeLoader", yaml.SafeLoader))


_REGISTERED: dict[str, str] = {}


def register(name: str, package: str) -> None:
    """Register the task folder `package` (an importable package with task.yaml) as `name`."""
    _REGISTERED[name] = package
    registry.cache_clear()


@functools.lru_cache(maxsize=None)
def registry() -> dict[str, Task]:
    """Every task, by name (sorted): the folders of this package holding task.yaml, the
    ``whyfail.tasks`` entry points, and the `register` calls."""
    found: dict[str, str] = {}
    for entry in resources.files(__package__).iterdir():
        if entry.is_dir() and entry.joinpath(SPEC_FILE).is_file():
            found[entry.name] = f"{__package__}.{entry.name}"
    from importlib.metadata import entry_points

    for ep in entry_points(group=ENTRY_POINT_GROUP):
        found[ep.name] = ep.value
    found.update(_REGISTERED)
    return {name: Task(name, found[name]) for name in sorted(found)}


def get_task(name: str) -> Task:
    """The registered task `name`; SpecError listing the valid names if it is unknown."""
    tasks = registry()
    if name not in tasks:
        raise SpecError(f"unknown task {name!r}; valid tasks: {', '.join(tasks)}")
    return tasks[name]


def list_tasks() -> list[str]:
    """Names of the registered tasks."""
    return list(registry())


def load_task(name: str) -> TaskSpec:
    """The spec of task `name`; SpecError listing the valid names if it is unknown."""
    return get_task(name).spec()


def task_defaults(stage: str, key: str) -> dict[str, Any]:
    """Task name -> its folder's `defaults.<stage>.<key>`, for the tasks that set it."""
    out = {}
    for name, task in registry().items():
        d = task.defaults(stage)
        if key in d:
            out[name] = d[key]
    return out


def sampler(spec: TaskSpec) -> Callable[[np.random.Generator], dict[str, Any]]:
    """`sample_values` for `spec` with the spec read once: call it with each trial's rng.

    A uniform variable is drawn as ``lo + (hi - lo) * rng.random()``: numpy's
    ``rng.uniform(lo, hi)`` computes the same double from the same single 64-bit draw, so the
    values and the stream after them are bit for bit those of ``rng.uniform`` (tested), at a
    third of its call overhead.
    """
    steps: list[tuple[str, float, float, tuple[str, ...] | None]] = []
    for v in spec.sampled_variables:
        if "uniform" in v.sample:
            lo, hi = (float(x) for x in v.sample["uniform"])
            if not math.isfinite(hi - lo):
                raise SpecError(f"task {spec.name!r}, variable {v.name!r}: range [{lo}, {hi}] is not finite")
            steps.append((v.name, lo, hi - lo, None))
        else:
            steps.append((v.name, 0.0, 0.0, tuple(str(c) for c in v.sample["choice"])))

    def draw(rng: np.random.Generator) -> dict[str, Any]:
        values: dict[str, Any] = {}
        random, integers = rng.random, rng.integers
        for name, lo, span, choices in steps:
            if choices is None:
                values[name] = lo + span * random()
            else:
                values[name] = choices[int(integers(len(choices)))]
        return values

    return draw


def sample_values(spec: TaskSpec, rng: np.random.Generator) -> dict[str, Any]:
    """Draw every sampled (not measured) variable, in spec order, from `rng`."""
    return sampler(spec)(rng)


# The per-trial streams live in pipeline.seeding; re-exported here, where the stages find them.
from pipeline.seeding import first_randoms, spawned_seed_state, trial_rng, trial_rngs  # noqa: E402,F401


def match_category(categories: Sequence[str], raw: str) -> str | None:
    """The category of `categories` spelled `raw` in any case (`low` -> `Low`), None if none:
    how operator sheets, `whyfail predict`, `whyfail serve` and inventories read categories."""
    folded = str(raw).strip().casefold()
    for c in categories:
        if c.casefold() == folded:
            return c
    return None
