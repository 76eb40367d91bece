"""Declarative task specs: the single source of every variable's name, kind, unit, sampling,
whether the robot can act on it, the outcome and its goal values, and explanation words.

A task is one YAML file beside this module (``<name>.yaml``) plus a scene module
``pipeline.sim.scenes.<scene>``. Nothing else in the pipeline names a task's variables.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from importlib import resources
from typing import TYPE_CHECKING, Any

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
    # Part of the causal model (False for experiment-only knobs like scalingFactor).
    model: bool = True
    # Default number of equal-frequency intervals (continuous variables).
    bins: int | None = None
    # Values outside this range are physically implausible (input validation).
    physical_range: tuple[float, float] | None = None
    # Ordered states of an ordinal or categorical variable.
    categories: tuple[str, ...] = ()
    words: Words = field(default_factory=Words)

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
class TaskSpec:
    name: str
    description: str
    scene: str
    bodies: tuple[str, ...]
    outcome: Outcome
    variables: tuple[Variable, ...]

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
        "physical_range", "categories", "words",
    }
    if unknown:
        raise SpecError(f"task {task!r}, variable {name!r}: unknown keys {sorted(unknown)}")
    pr = raw.get("physical_range")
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
        words=Words(
            subject=words.get("subject", ""),
            up=words.get("up", ""),
            down=words.get("down", ""),
            relation=words.get("relation", ""),
            names={str(k): str(v) for k, v in (words.get("names") or {}).items()},
        ),
    )


def parse_task(raw: dict[str, Any]) -> TaskSpec:
    """Build a TaskSpec from its YAML mapping."""
    name = raw.get("name", "?")
    try:
        out = raw["outcome"]
        spec = TaskSpec(
            name=name,
            description=raw.get("description", ""),
            scene=raw["scene"],
            bodies=tuple(raw["bodies"]),
            outcome=Outcome(
                name=out["name"],
                goal=tuple(bool(g) for g in out.get("goal", [True])),
                success_words=out.get("success_words", ""),
            ),
            variables=tuple(_parse_variable(name, v) for v in raw["variables"]),
        )
    except KeyError as e:
        raise SpecError(f"task {name!r}: missing key {e.args[0]!r}") from None
    names = spec.variable_names
    if len(set(names)) != len(names):
        raise SpecError(f"task {name!r}: duplicate variable names in {names}")
    return spec


def list_tasks() -> list[str]:
    """Names of the tasks that ship with whyfail."""
    files = resources.files(__package__).iterdir()
    return sorted(f.name[: -len(".yaml")] for f in files if f.name.endswith(".yaml"))


def load_task(name: str) -> TaskSpec:
    """The spec of task `name`; SpecError listing the valid names if it is unknown."""
    if name not in list_tasks():
        raise SpecError(f"unknown task {name!r}; valid tasks: {', '.join(list_tasks())}")
    import yaml

    text = resources.files(__package__).joinpath(f"{name}.yaml").read_text()
    # libyaml's safe loader when present (the same documents, ~10x faster than pure Python).
    return parse_task(yaml.load(text, Loader=getattr(yaml, "CSafeLoader", yaml.SafeLoader)))


def sample_values(spec: TaskSpec, rng: np.random.Generator) -> dict[str, Any]:
    """Draw every sampled (not measured) variable, in spec order, from `rng`."""
    values: dict[str, Any] = {}
    for v in spec.sampled_variables:
        if "uniform" in v.sample:
            lo, hi = v.sample["uniform"]
            values[v.name] = float(rng.uniform(lo, hi))
        else:
            choices = v.sample["choice"]
            values[v.name] = str(choices[int(rng.integers(len(choices)))])
    return values


def trial_rng(seed: int, trial_id: int) -> np.random.Generator:
    """The random generator of trial `trial_id` of a run seeded `seed`: depends on both alone."""
    import numpy as np

    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(trial_id,)))
