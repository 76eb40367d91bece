"""A simulate run's plan: everything that decides what it writes (task, profile, seed, trial
count, chunk size, recording settings, physics, sampling ranges, the simulating code), checked
before any simulation.

Trial ids are ``f"{task}-{profile}-s{seed}-{k:07d}"`` (k from 0), e.g.
``<task>-default-s0-0000042``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass
from typing import Any

import numpy as np

from pipeline import schema
from pipeline.errors import ParamsError
from pipeline.tasks import TaskSpec, load_task

# Which trials keep their trajectory in the recording: every trial; failures; a share
# `trajectory_fraction` of all trials ("fraction") or of the failures ("failures"), drawn
# per trial from its own seeded stream; none.
TRAJECTORY_MODES = schema.TRAJECTORY_MODES
EXECUTORS = schema.EXECUTORS


@dataclass(frozen=True)
class RunPlan:
    """Everything that decides what a simulate run writes (but not how it is executed)."""

    # The task, with any sampling ranges overridden by params.
    spec: TaskSpec
    profile: str
    seed: int
    # Number of trials of the run: trials 0 .. trials-1.
    trials: int
    # Trials per MCAP file; the last chunk may hold fewer.
    chunk_size: int
    # Trajectory sample rate, Hz.
    record_hz: float
    # all | failures | fraction | none.
    trajectories: str
    # Share kept of the trials the mode selects ("fraction": all trials; "failures": failures).
    trajectory_fraction: float
    # The resolved physics profile (a pipeline.sim.PhysicsProfile): the profile's, or for a
    # family the first variant's base (the Simulator starts in it).
    physics: Any
    # The simulating code: versions and content hash (pipeline.provenance.simulating_code).
    code: dict[str, str] = dataclasses.field(default_factory=dict)
    # The physics family (pipeline.sim.Family) each trial draws its physics from, None for a
    # plain profile (every trial in `physics`, nothing drawn).
    family: Any = None

    @property
    def task(self) -> str:
        return self.spec.name

    @property
    def n_chunks(self) -> int:
        return -(-self.trials // self.chunk_size)

    def chunk_trials(self, index: int) -> range:
        """Trial numbers k held by chunk `index`."""
        start = index * self.chunk_size
        return range(start, min(start + self.chunk_size, self.trials))

    def trial_id(self, k: int) -> str:
        return f"{self.task}-{self.profile}-s{self.seed}-{k:07d}"

    def content_params(self) -> dict[str, Any]:
        """The params that decide a chunk's content (the trial count is not one of them)."""
        return {
            "task": self.task,
            "profile": self.profile,
            "seed": self.seed,
            "chunk_size": self.chunk_size,
            "record_hz": self.record_hz,
            "trajectories": self.trajectories,
            "trajectory_fraction": (
                self.trajectory_fraction if self.trajectories in ("fraction", "failures") else None
            ),
            "physics": physics_dict(self.physics),
            "ranges": {v.name: list(v.sample_range) for v in self.spec.variables if v.sample_range},
            "code": dict(self.code),
            # a family's variants and spreads (a plain profile's params carry no such key)
            **({"family": self.family.describe()} if self.family is not None else {}),
        }

    def fingerprint(self) -> str:
        """Short hash of content_params(); chunks with another fingerprint are not mixed in."""
        text = json.dumps(self.content_params(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()[:16]


def physics_dict(physics: Any) -> dict[str, Any]:
    """A physics profile as a plain JSON-able dict (for params metadata and fingerprints)."""
    from pipeline.sim.physics import PhysicsProfile, profile_dict

    if isinstance(physics, PhysicsProfile):
        d = profile_dict(physics)  # the knobs that are off left out
    elif dataclasses.is_dataclass(physics):
        d = dataclasses.asdict(physics)
    elif hasattr(physics, "model_dump"):
        d = physics.model_dump()
    elif isinstance(physics, dict):
        d = dict(physics)
    else:
        raise TypeError(f"cannot describe physics profile {physics!r}")
    return json.loads(json.dumps(d, sort_keys=True, default=_jsonable))


def _jsonable(x: Any) -> Any:
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (set, frozenset)):
        return sorted(x)
    raise TypeError(f"not JSON-able: {type(x).__name__}")


def make_plan(
    task: str,
    trials: int,
    seed: int = 0,
    profile: str = "default",
    chunk_size: int = 1000,
    record_hz: float = 30.0,
    trajectories: str = "failures",
    trajectory_fraction: float = 1.0,
    physics_overrides: dict[str, dict[str, dict[str, Any]]] | None = None,
    ranges: dict[str, dict[str, list[float]]] | None = None,
) -> RunPlan:
    """Validate a run's parameters (before any simulation) and resolve its physics profile.

    `profile` is a plain profile, a physics variant, `family` or `family-without-<variant>`
    (`pipeline.sim.resolve_family`). `physics_overrides` maps profile or variant name -> task
    name -> {PhysicsProfile field: value, `spread`, `weight`, `extends`}
    (`pipeline.sim.physics.catalogue`); only the chosen profile's and task's entry is applied,
    every entry is checked. `ranges` maps task name -> {variable:
    [min, max]} and replaces that uniform variable's sampling range. Raises SpecError
    (unknown task or variable) or ParamsError (anything else), naming the bad key.
    """
    from pipeline.sim.physics import catalogue, resolve_family

    spec = load_task(task)
    if isinstance(trials, bool) or not isinstance(trials, (int, np.integer)) or trials <= 0:
        raise ParamsError(f"trials must be a positive integer, got {trials!r}")
    if isinstance(chunk_size, bool) or not isinstance(chunk_size, (int, np.integer)) or chunk_size <= 0:
        raise ParamsError(f"chunk size must be a positive integer, got {chunk_size!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ParamsError(f"seed must be a non-negative integer, got {seed!r}")
    if seed >= 2**63:  # the trials table's seed column is int64 (schema), the message JSON's
        raise ParamsError(f"seed must be below 2**63 (the trials table stores it as a 64-bit integer), got {seed}")
    if not record_hz > 0:
        raise ParamsError(f"record_hz must be > 0 Hz, got {record_hz!r}")
    if trajectories not in TRAJECTORY_MODES:
        raise ParamsError(f"trajectories must be one of {', '.join(TRAJECTORY_MODES)}, got {trajectories!r}")
    if not 0.0 <= trajectory_fraction <= 1.0:
        raise ParamsError(f"trajectory_fraction must lie in [0, 1], got {trajectory_fraction!r}")
    overrides = physics_overrides or {}
    if not isinstance(overrides, dict):
        raise ParamsError(f"physics: expected profile -> task -> fields, got {overrides!r}")
    for t in sorted({t for per_task in overrides.values() for t in (per_task or {})}):
        catalogue(t, overrides)  # every entry checked, not only the run's
    known = catalogue(spec.name)
    for name, per_task in overrides.items():
        if not per_task and name not in known[0] and name not in known[1]:
            raise ParamsError(f"physics: unknown physics profile {name!r}; valid profiles and variants: "
                              f"{', '.join([*known[0], *known[1]])}")
    family = resolve_family(profile, spec.name, overrides)
    physics = family.base
    for t, by_var in (ranges or {}).items():
        narrowed = with_ranges(load_task(t), by_var or {})
        if narrowed.name == spec.name:
            spec = narrowed
    from pipeline.provenance import simulating_code
    from pipeline.tasks import get_task

    return RunPlan(
        spec=spec,
        profile=profile,
        seed=int(seed),
        trials=int(trials),
        chunk_size=int(chunk_size),
        record_hz=float(record_hz),
        trajectories=trajectories,
        trajectory_fraction=float(trajectory_fraction),
        physics=physics,
        code=simulating_code(get_task(spec.name).package),
        family=None if family.plain else family,
    )


def with_ranges(spec: TaskSpec, ranges: dict[str, list[float]]) -> TaskSpec:
    """`spec` with the sampling range of uniform variables replaced ({name: [min, max]})."""
    variables = list(spec.variables)
    for name, rng in ranges.items():
        v = spec.variable(name)
        where = f"ranges.{spec.name}.{name}"
        if v.sample_range is None:
            raise ParamsError(f"{where}: {name!r} is not a uniformly sampled variable ({v.sample})")
        try:
            lo, hi = (float(x) for x in rng)
        except (TypeError, ValueError):
            raise ParamsError(f"{where}: expected [min, max], got {rng!r}") from None
        if not lo < hi:
            raise ParamsError(f"{where}: range min {lo} >= max {hi}")
        if v.physical_range and not (v.physical_range[0] <= lo and hi <= v.physical_range[1]):
            raise ParamsError(f"{where}: [{lo}, {hi}] leaves the physical range {list(v.physical_range)} {v.unit}")
        variables[variables.index(v)] = dataclasses.replace(v, sample={"uniform": [lo, hi]})
    return dataclasses.replace(spec, variables=tuple(variables))


def _chunk_range(plan: RunPlan, index: int) -> str:
    ks = plan.chunk_trials(index)
    return f"chunk {index} (trials {ks.start}-{ks.stop - 1}, {plan.trial_id(ks.start)} to {plan.trial_id(ks.stop - 1)})"
