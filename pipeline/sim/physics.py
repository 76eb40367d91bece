"""Physics profiles and families: every knob of the simulated world, typed and frozen, and
distributions of them drawn per trial.

A profile is a name ("default", "reality-gap") mapping each task to a `PhysicsProfile`; each
task folder's `physics.py` holds its own (`PROFILES`), collected by `default_profiles()`.
The simulate stage picks one with `resolve_profile(name, task)`; its fields can be
overridden from params.yaml (`PhysicsProfile.model_copy(update=...)` after validation).

A *family* is a mixture of *variants*; a variant is a base `PhysicsProfile` plus a `spread`:
field -> distribution (`{"friction": {"uniform": [0.3, 0.5]}}`, `normal: [mean, std]`
truncated at the field's bounds, `loguniform: [lo, hi]`). Trial k of a run seeded s draws its
variant and its values from `physics_rng(s, k)`, a stream of its own (never the trial's
`trial_rng(s, k)`, so its plan and release draws do not move). A plain profile is a family of
one variant with no spread, which draws nothing. Each task folder's `physics.py` holds its
`VARIANTS`; `resolve_family(name, task)` resolves a plain profile, a variant, `family` (the
mixture of them all) or `family-without-<variant>` (leave one out).

Units: seconds, metres, kilograms, radians per second; tilt in degrees.
Bullet combines two touching bodies' materials by multiplying their friction coefficients
and their restitutions, so each surface below has its own coefficient.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from statistics import NormalDist
from typing import Any

from pydantic import NonNegativeFloat, PositiveFloat, PositiveInt

from pipeline.errors import ParamsError, SpecError
from pipeline.params import StrictModel
from pipeline.schema import PHYSICS_PREFIX, PHYSICS_VARIANT


class PhysicsProfile(StrictModel):
    """The physics of one task in one profile."""

    # Simulation time step (s); 1/240 is Bullet's default.
    time_step: PositiveFloat = 1.0 / 240.0
    # Sequential-impulse solver iterations per step (fixed: outcomes depend on it).
    solver_iterations: PositiveInt = 50
    # Gravity (m/s^2, pointing down).
    gravity: PositiveFloat = 9.81

    # Mass of the released body (CubeUp, the sphere) in kg.
    body_mass: PositiveFloat = 0.025
    # Mass of the supporting body (CubeDown) in kg; containers are static.
    support_mass: PositiveFloat = 0.025

    # Lateral (Coulomb) friction of the released body, the support and the table.
    friction: NonNegativeFloat = 0.4
    support_friction: NonNegativeFloat = 0.4
    table_friction: NonNegativeFloat = 0.6
    # Rolling and spinning friction of the released body (Bullet's torsional models, m).
    rolling_friction: NonNegativeFloat = 0.0
    spinning_friction: NonNegativeFloat = 0.0
    # Restitution of the released body, the support and the table (multiplied pairwise).
    restitution: NonNegativeFloat = 0.0
    support_restitution: NonNegativeFloat = 0.0
    table_restitution: NonNegativeFloat = 0.0
    # Impacts slower than this (m/s, normal relative speed) do not bounce: real materials are
    # nearly inelastic at low speed. Bullet's default is 0.2.
    restitution_threshold: NonNegativeFloat = 0.2
    # Velocity damping of moving bodies (1/s, Bullet's defaults are 0.04).
    linear_damping: NonNegativeFloat = 0.04
    angular_damping: NonNegativeFloat = 0.04

    # Release perturbation, the gripper opening (each drawn from a normal of this std):
    # tilt about the horizontal axes (degrees),
    tilt_std_deg: NonNegativeFloat = 0.0
    # yaw about the vertical axis (degrees),
    yaw_std_deg: NonNegativeFloat = 0.0
    # horizontal release velocity per axis (m/s),
    lateral_speed_std: NonNegativeFloat = 0.0
    # angular release velocity per axis (rad/s).
    spin_std: NonNegativeFloat = 0.0
    # Downward release velocity (m/s): a suction cup pushes the part off as it lets go; mean,
    # and the std of a normal drawn per trial from its own stream after the release normals
    # (only when the std is above 0; never upward). 0 and 0: released at rest (no draw).
    drop_speed: NonNegativeFloat = 0.0
    drop_speed_std: NonNegativeFloat = 0.0

    # Size tolerance: scale factor of the released body's and the support's geometry (1: the
    # nominal part). The task's measured variables keep their nominal definitions.
    body_scale: PositiveFloat = 1.0
    support_scale: PositiveFloat = 1.0

    # Rest: every moving body slower than rest_speed (m/s) and rest_spin (rad/s) ...
    rest_speed: PositiveFloat = 0.01
    rest_spin: PositiveFloat = 0.2
    # ... at rest_checks consecutive checks made check_hz times per simulated second.
    rest_checks: PositiveInt = 12
    check_hz: PositiveFloat = 60.0
    # Give up after this much simulated time (s); such trials are flagged `capped`.
    time_cap_s: PositiveFloat = 4.0


def default_profiles() -> dict[str, dict[str, PhysicsProfile]]:
    """Profile name -> task -> physics, from the `PROFILES` of every registered task folder."""
    from pipeline.tasks import registry

    out: dict[str, dict[str, PhysicsProfile]] = {}
    for name, task in registry().items():
        for profile, physics in task.profiles().items():
            out.setdefault(profile, {})[name] = physics
    return out


def resolve_profile(
    name: str, task: str, profiles: dict[str, dict[str, PhysicsProfile]] | None = None
) -> PhysicsProfile:
    """The physics of `task` in profile `name` (from the task folders' profiles unless
    `profiles` is given); ParamsError listing the valid names otherwise."""
    if profiles is None:
        profiles = default_profiles()
    if name not in profiles:
        hint = ""
        try:
            if name in family_names(task):
                hint = (f" ({name!r} is a family of physics, drawn per trial: "
                        "pipeline.sim.resolve_family(name, task) and Family.draw(seed, k))")
        except (ParamsError, SpecError):  # an unknown task: the message below names the profiles
            pass
        raise ParamsError(f"unknown physics profile {name!r}; valid profiles: {', '.join(sorted(profiles))}{hint}")
    by_task = profiles[name]
    if task not in by_task:
        raise ParamsError(
            f"physics profile {name!r} has no physics for task {task!r}; it covers: {', '.join(sorted(by_task))}"
        )
    return by_task[task]


# --- families of physics ------------------------------------------------------------------
# The profile name of the mixture of a task's variants, and the prefix of leave-one-out names.
FAMILY = "family"
WITHOUT = "family-without-"
DISTRIBUTIONS = ("uniform", "normal", "loguniform")
# Drawn values are rounded to these steps (the scenes reuse shapes per size; solver
# iterations are whole): the recorded value is the one simulated.
_RESOLUTION = {"body_scale": 1e-3, "support_scale": 1e-3}
# The new knobs' "off" values: a profile's description leaves them out when off, so profiles
# that use none of them describe themselves as before.
KNOBS_OFF = {"drop_speed": 0.0, "drop_speed_std": 0.0, "body_scale": 1.0, "support_scale": 1.0}


@functools.cache
def _field_bounds(name: str) -> tuple[float, float, bool, bool]:
    """(lower, upper, lower excluded, integer) of PhysicsProfile field `name`."""
    info = PhysicsProfile.model_fields[name]
    lo, strict = -math.inf, False
    for m in info.metadata:
        if getattr(m, "gt", None) is not None:
            lo, strict = float(m.gt), True
        elif getattr(m, "ge", None) is not None:
            lo, strict = float(m.ge), False
    return lo, math.inf, strict, info.annotation is int


def _numeric_fields() -> list[str]:
    return [n for n, f in PhysicsProfile.model_fields.items() if f.annotation in (int, float)]


def check_spread(spread: Any, where: str) -> dict[str, tuple[str, tuple[float, float]]]:
    """A spread ({field: {distribution: [a, b]}}) checked: known numeric fields, one known
    distribution each, two finite numbers inside the field's bounds, min <= max (uniform,
    loguniform), std >= 0 (normal). ParamsError naming `where`, the key and the value."""
    if not isinstance(spread, dict):
        raise ParamsError(f"{where}: spread must map fields to distributions, got {spread!r}")
    fields = _numeric_fields()
    out: dict[str, tuple[str, tuple[float, float]]] = {}
    for name, dist in spread.items():
        key = f"{where}.{name}"
        if name not in fields:
            raise ParamsError(f"{key}: unknown physics field {name!r}; valid fields: {', '.join(fields)}")
        if not isinstance(dist, dict) or len(dist) != 1:
            raise ParamsError(f"{key}: expected one distribution ({', '.join(DISTRIBUTIONS)}) and its two "
                              f"numbers, e.g. {{uniform: [lo, hi]}}, got {dist!r}")
        (kind, args), = dist.items()
        if kind not in DISTRIBUTIONS:
            raise ParamsError(f"{key}: unknown distribution {kind!r}; valid: {', '.join(DISTRIBUTIONS)}")
        try:
            a, b = (float(x) for x in args)
        except (TypeError, ValueError):
            raise ParamsError(f"{key}.{kind}: expected two numbers, got {args!r}") from None
        if not (math.isfinite(a) and math.isfinite(b)):
            raise ParamsError(f"{key}.{kind}: {args!r} is not finite")
        lo, _, strict, _ = _field_bounds(name)
        below = (lambda x: x <= lo) if strict else (lambda x: x < lo)
        bound = f"{'>' if strict else '>='} {lo:g}"
        if kind == "normal":
            if b < 0:
                raise ParamsError(f"{key}.normal: std {b} is negative")
            if below(a):
                raise ParamsError(f"{key}.normal: mean {a} is outside the field's bounds ({name} {bound})")
        else:
            if a > b:
                raise ParamsError(f"{key}.{kind}: min {a} is above max {b}")
            if below(a):
                raise ParamsError(f"{key}.{kind}: min {a} is outside the field's bounds ({name} {bound})")
            if kind == "loguniform" and a <= 0:
                raise ParamsError(f"{key}.loguniform: min {a} must be > 0")
        out[name] = (kind, (a, b))
    return out


@dataclass(frozen=True)
class Variant:
    """A base profile and the distributions of some of its fields (checked on creation;
    `where` names the file and key in error messages)."""

    base: PhysicsProfile
    # field -> (distribution, (a, b)), in drawing order.
    spread: dict[str, tuple[str, tuple[float, float]]] = field(default_factory=dict)
    # Mixture weight in a family (relative).
    weight: float = 1.0
    where: str = "a physics variant"

    def __post_init__(self) -> None:
        raw = {k: ({v[0]: list(v[1])} if isinstance(v, tuple) else v) for k, v in dict(self.spread).items()}
        object.__setattr__(self, "spread", check_spread(raw, f"{self.where}.spread"))
        if not (isinstance(self.weight, (int, float)) and math.isfinite(self.weight) and self.weight > 0):
            raise ParamsError(f"{self.where}.weight: must be a positive number, got {self.weight!r}")

    def draw(self, rng) -> dict[str, float]:
        """The spread fields drawn from `rng`, one uniform each, in the spread's order."""
        out: dict[str, float] = {}
        for name, (kind, (a, b)) in self.spread.items():
            u = float(rng.random())
            if kind == "uniform":
                x = a + u * (b - a)
            elif kind == "loguniform":
                x = math.exp(math.log(a) + u * (math.log(b) - math.log(a)))
            else:
                x = _truncated_normal(a, b, _field_bounds(name), u)
            lo, _, strict, integer = _field_bounds(name)
            if integer:
                x = float(max(round(x), math.floor(lo) + 1 if strict else math.ceil(lo)))
            elif name in _RESOLUTION:
                step = _RESOLUTION[name]
                x = round(round(x / step) * step, 12)
            if strict and x <= lo:
                x = math.nextafter(lo, math.inf)
            out[name] = x
        return out

    def describe(self) -> dict[str, Any]:
        return {"weight": self.weight, "base": profile_dict(self.base),
                "spread": {k: {kind: list(args)} for k, (kind, args) in self.spread.items()}}


def _truncated_normal(mean: float, std: float, bounds: tuple, u: float) -> float:
    """The u-quantile of N(mean, std) truncated to the field's bounds (inverse CDF)."""
    lo = bounds[0]
    if std == 0:
        return mean
    d = NormalDist(mean, std)
    a = d.cdf(lo) if math.isfinite(lo) else 0.0
    p = a + u * (1.0 - a)
    p = min(max(p, 1e-12), 1 - 1e-12)
    return max(d.inv_cdf(p), lo)


@dataclass(frozen=True)
class Draw:
    """Trial k's physics: the variant drawn, the physics simulated, and the drawn fields."""

    variant: str
    physics: PhysicsProfile
    values: dict[str, float]


@dataclass(frozen=True)
class Family:
    """Named variants with mixture weights (relative; equal by default)."""

    name: str
    variants: dict[str, Variant]

    def __post_init__(self) -> None:
        if not self.variants:
            raise ParamsError(f"physics family {self.name!r} has no variants")

    @property
    def plain(self) -> bool:
        """One variant with no spread: every trial has the same physics and draws nothing."""
        return len(self.variants) == 1 and not next(iter(self.variants.values())).spread

    @property
    def fields(self) -> tuple[str, ...]:
        """Every field some variant spreads, sorted (the trials table's physics_<field> columns)."""
        return tuple(sorted({f for v in self.variants.values() for f in v.spread}))

    @property
    def base(self) -> PhysicsProfile:
        """The first variant's base profile."""
        return next(iter(self.variants.values())).base

    def draw(self, seed: int, k: int) -> Draw:
        """Trial k's physics in a run seeded `seed`, from `physics_rng(seed, k)` alone: the
        variant (one uniform, by the weights, when there are several), then its spread."""
        names = list(self.variants)
        if self.plain:
            return Draw(names[0], self.variants[names[0]].base, {})
        from pipeline.seeding import physics_rng

        rng = physics_rng(seed, k)
        name = names[0]
        if len(names) > 1:
            total = sum(v.weight for v in self.variants.values())
            u, acc = float(rng.random()) * total, 0.0
            for name in names:
                acc += self.variants[name].weight
                if u < acc:
                    break
        variant = self.variants[name]
        values = variant.draw(rng)
        return Draw(name, with_values(variant.base, values), values)

    def recorded(self, draw: Draw) -> dict[str, Any]:
        """A draw as the trial records it: physics_variant and physics_<field> for every field
        of `fields` (the value simulated, drawn or the variant's base value)."""
        out: dict[str, Any] = {PHYSICS_VARIANT: draw.variant}
        for f in self.fields:
            out[PHYSICS_PREFIX + f] = float(getattr(draw.physics, f))
        return out

    def without(self, name: str) -> "Family":
        """This family less variant `name` (leave one out): named "family-without-<name>"
        ("+"-joined when several are left out)."""
        if name not in self.variants:
            raise ParamsError(f"physics family {self.name!r} has no variant {name!r}; its variants: "
                              f"{', '.join(self.variants)}")
        rest = {k: v for k, v in self.variants.items() if k != name}
        if self.name.startswith(WITHOUT):
            label = f"{self.name}+{name}"
        elif self.name == FAMILY:
            label = WITHOUT + name
        else:
            label = f"{self.name}-without-{name}"
        return Family(label, rest)

    def physics_of(self, recorded: dict[str, Any]) -> PhysicsProfile:
        """The physics a trial recorded (physics_variant and physics_<field> keys, as in a
        trials table row) ran in: its variant's base with the recorded values."""
        name = recorded.get(PHYSICS_VARIANT)
        if name is None and len(self.variants) == 1:
            name = next(iter(self.variants))
        if name not in self.variants:
            raise ParamsError(f"physics family {self.name!r} has no variant {name!r}")
        update = {}
        for f in self.fields:
            x = recorded.get(PHYSICS_PREFIX + f)
            if x is not None:
                update[f] = x
        return with_values(self.variants[name].base, update)

    def describe(self) -> dict[str, Any]:
        """JSON-able: the variants, their weights, bases and spreads (for the run's params)."""
        return {"name": self.name, "variants": {k: v.describe() for k, v in self.variants.items()}}


def with_values(base: PhysicsProfile, values: dict[str, float]) -> PhysicsProfile:
    """`base` with the drawn `values` (whole-number fields as ints)."""
    return base.model_copy(update={k: int(x) if _field_bounds(k)[3] else float(x) for k, x in values.items()})




def profile_dict(physics: PhysicsProfile) -> dict[str, Any]:
    """A profile as a plain dict, the knobs that are off left out."""
    d = physics.model_dump()
    for k, off in KNOBS_OFF.items():
        if d.get(k) == off:
            del d[k]
    return d


def _task_file(task: str) -> str:
    from pipeline.tasks import get_task

    return get_task(task).package.replace(".", "/") + "/physics.py"


def task_variants(task: str) -> dict[str, Variant]:
    """The variants of `task`'s folder (its physics.py's VARIANTS; none if it has no such name)."""
    from pipeline.tasks import get_task

    return dict(getattr(get_task(task).module("physics"), "VARIANTS", {}))


def make_variant(base: PhysicsProfile, spread: dict, where: str, weight: float = 1.0) -> Variant:
    """`Variant(base, spread, weight, where)`, for the task folders' physics.py."""
    return Variant(base=base, spread=spread, weight=weight, where=where)


def catalogue(task: str, overrides: dict | None = None,
              where: str = "params.yaml simulate.physics") -> tuple[dict[str, Variant], dict[str, Variant]]:
    """`task`'s plain profiles and its variants (each as a Variant; a plain profile has no
    spread unless params give it one), with params overrides applied. `overrides` maps a
    profile or variant name -> task -> {PhysicsProfile field: value, and optionally `spread`
    (replaces the distributions of the fields it names), `weight`, and for a new variant of
    the family `extends` (the profile or variant its base starts from)}. ParamsError naming
    the key and the value otherwise."""
    from pipeline.params import parse_params
    from pipeline.tasks import get_task, load_task

    tname = load_task(task).name
    here = _task_file(tname)
    profiles = {n: Variant(ph, {}, where=f"{here}: PROFILES[{n!r}]") for n, ph in get_task(tname).profiles().items()}
    variants = task_variants(tname)
    for name, per_task in (overrides or {}).items():
        for t, raw in (per_task or {}).items():
            if load_task(t).name != tname:
                continue
            key = f"{where}.{name}.{t}"
            if raw is not None and not isinstance(raw, dict):
                raise ParamsError(f"{key}: expected {{field: value, spread: ..., weight: ...}}, got {raw!r}")
            raw = dict(raw or {})
            extends = raw.pop("extends", None)
            spread = raw.pop("spread", None)
            weight = raw.pop("weight", None)
            if name == FAMILY or name.startswith(WITHOUT):
                raise ParamsError(f"{key}: {name!r} is the mixture of the variants; override a variant instead")
            if extends is not None:
                if name in profiles or name in variants:
                    raise ParamsError(f"{key}.extends: {name!r} already exists; `extends` makes a new variant")
                start = profiles.get(extends) or variants.get(extends)
                if start is None:
                    raise ParamsError(f"{key}.extends: unknown profile or variant {extends!r}; valid: "
                                      f"{', '.join([*profiles, *variants])}")
                target = variants
            elif name in variants:
                start, target = variants[name], variants
            elif name in profiles:
                start, target = profiles[name], profiles
                if weight is not None:
                    raise ParamsError(f"{key}.weight: {name!r} is a plain profile, not a variant of the family")
            else:
                raise ParamsError(f"{key}: unknown physics profile {name!r}; valid profiles and variants: "
                                  f"{', '.join([*profiles, *variants])} (a new variant needs `extends`)")
            merged = parse_params(PhysicsProfile, {**start.base.model_dump(), **raw}, key)
            new_spread = {k: {kind: list(args)} for k, (kind, args) in start.spread.items()}
            if spread is not None:
                if not isinstance(spread, dict):
                    raise ParamsError(f"{key}.spread: must map fields to distributions, got {spread!r}")
                new_spread.update(spread)
            target[name] = Variant(merged, new_spread, start.weight if weight is None else weight, where=key)
    return profiles, variants


def resolve_family(name: str, task: str, overrides: dict | None = None) -> Family:
    """The physics family `name` of `task`: a plain profile ("default", "reality-gap": one
    variant, no spread), one variant ("suction"), FAMILY (every variant, by their weights) or
    "family-without-<variant>[+<variant>...]" (leave out). `overrides`: params.yaml's
    simulate.physics (`catalogue`). ParamsError listing the valid names otherwise."""
    profiles, variants = catalogue(task, overrides)
    if name in profiles:
        return Family(name, {name: profiles[name]})
    if name in variants:
        return Family(name, {name: variants[name]})
    if name == FAMILY or name.startswith(WITHOUT):
        if not variants:
            raise ParamsError(f"task {task!r} has no physics variants: no {name!r} profile")
        out = Family(FAMILY, variants)
        if name.startswith(WITHOUT):
            for left in name[len(WITHOUT):].split("+"):
                out = out.without(left)
        return out
    valid = [*profiles, *variants, FAMILY] + [WITHOUT + v for v in variants]
    raise ParamsError(f"unknown physics profile {name!r} for task {task!r}; valid profiles: {', '.join(valid)}")


def family_names(task: str) -> list[str]:
    """Every profile name `resolve_family` takes for `task` (without params overrides)."""
    profiles, variants = catalogue(task)
    return [*profiles, *variants, *([FAMILY] + [WITHOUT + v for v in variants] if variants else [])]
