"""Typed parameters of learning one task's causal model (params.yaml `learn.tasks.<task>`)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, field_validator

from pipeline.errors import ParamsError
from pipeline.params import StrictModel
from pipeline.tasks import TaskSpec

Arc = tuple[str, str]


class CVParams(StrictModel):
    # Number of folds (bnlearn bn.cv's default 10); 0 skips cross-validation.
    folds: int = 10
    # Seed of the fold assignment.
    seed: int = 1

    @field_validator("folds")
    @classmethod
    def _folds(cls, v: int) -> int:
        if v == 1 or v < 0:
            raise ValueError("folds must be 0 (no CV) or at least 2")
        return v


class LearnParams(StrictModel):
    """How one task's network is learned. Variable names are checked against the spec."""

    # Equal-frequency intervals per continuous variable; default: the spec's `bins`.
    bins: dict[str, int] = Field(default_factory=dict)
    # Interval label prefix per continuous variable (the paper: z for the drop height, s for
    # the container size, h for its height); default: the name's first letter, lower case.
    labels: dict[str, str] = Field(default_factory=dict)
    # Structure learning: gs (Grow-Shrink, bnlearn's gs: the paper's) or pc (PC-stable, from
    # the same counts, for comparison).
    algorithm: Literal["gs", "pc"] = "gs"
    # Significance level of the conditional-independence tests.
    alpha: float = Field(0.05, gt=0, lt=1)
    # Background knowledge from the task spec (the outcome has no children, randomized
    # variables no parents); false: a pure data run (params' required/forbidden/orient
    # still apply when given).
    knowledge: bool = True
    # Arcs the data cannot orient, directed by hand: [[from, to], ...].
    orient: list[Arc] = Field(default_factory=list)
    # Arcs that must be in the network.
    required: list[Arc] = Field(default_factory=list)
    # Arcs that must not be (forbid both directions to forbid the edge).
    forbidden: list[Arc] = Field(default_factory=list)
    # Parameter estimator: mle (maximum likelihood) or bdeu (Bayesian, BDeu prior).
    estimator: Literal["mle", "bdeu"] = "mle"
    # Equivalent sample size of the BDeu prior.
    ess: float = Field(1.0, gt=0)
    cv: CVParams = Field(default_factory=CVParams)
    # Rows with a missing model value: fail (default) or drop them and report the count.
    missing: Literal["fail", "drop"] = "fail"
    # Rows per Parquet batch read.
    batch_size: int = 262_144



    @field_validator("bins")
    @classmethod
    def _bins(cls, v: dict[str, int]) -> dict[str, int]:
        for name, k in v.items():
            if k < 2:
                raise ValueError(f"bins.{name} must be at least 2")
        return v

    def check_against(self, spec: TaskSpec, where: str = "learn") -> None:
        """ParamsError naming each key that names no model variable of `spec`."""
        nodes = set(spec.model_nodes)
        continuous = {v.name for v in spec.model_variables if v.is_continuous}
        problems = []
        for key in ("bins", "labels"):
            for name in getattr(self, key):
                if name not in continuous:
                    problems.append(f"{key}.{name}: not a continuous model variable of {spec.name}")
        for key in ("orient", "required", "forbidden"):
            for a, b in getattr(self, key):
                for n in (a, b):
                    if n not in nodes:
                        problems.append(f"{key}: {[a, b]}: {n!r} is not a node (nodes: {', '.join(sorted(nodes))})")
                if a == b:
                    problems.append(f"{key}: {[a, b]}: an arc needs two different nodes")
        if problems:
            raise ParamsError(f"{where}: " + "; ".join(problems))

    def bins_of(self, spec: TaskSpec, name: str) -> int:
        k = self.bins.get(name, spec.variable(name).bins)
        if k is None:
            raise ParamsError(f"no bins for continuous variable {name!r}: set learn.tasks.{spec.name}.bins.{name}")
        return int(k)

    def label_of(self, name: str) -> str:
        return self.labels.get(name, name[0].lower())
