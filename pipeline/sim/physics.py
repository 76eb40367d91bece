"""Physics profiles: every knob of the simulated world, typed and frozen.

A profile is a name ("default", "reality-gap") mapping each task to a `PhysicsProfile`; each
task folder's `physics.py` holds its own (`PROFILES`), collected by `default_profiles()`.
The simulate stage picks one with `resolve_profile(name, task)`; its fields can be
overridden from params.yaml (`PhysicsProfile.model_copy(update=...)` after validation).

Units: seconds, metres, kilograms, radians per second; tilt in degrees.
Bullet combines two touching bodies' materials by multiplying their friction coefficients
and their restitutions, so each surface below has its own coefficient.
"""

from __future__ import annotations

from pydantic import NonNegativeFloat, PositiveFloat, PositiveInt

from pipeline.errors import ParamsError
from pipeline.params import StrictModel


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
        raise ParamsError(f"unknown physics profile {name!r}; valid profiles: {', '.join(sorted(profiles))}")
    by_task = profiles[name]
    if task not in by_task:
        raise ParamsError(
            f"physics profile {name!r} has no physics for task {task!r}; it covers: {', '.join(sorted(by_task))}"
        )
    return by_task[task]
