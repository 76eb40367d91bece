"""Physics profiles: every knob of the simulated world, typed and frozen.

A profile is a name ("default", "reality-gap") mapping each task to a `PhysicsProfile`.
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


_CUBE_DEFAULT = PhysicsProfile(
    body_mass=0.025,
    support_mass=0.025,
    friction=0.4,
    support_friction=0.4,
    table_friction=0.6,
    restitution=0.5,
    support_restitution=0.5,
    table_restitution=0.5,
    tilt_std_deg=4.0,
    yaw_std_deg=1.0,
    lateral_speed_std=0.01,
    spin_std=0.1,
    time_cap_s=3.0,
)

_SPHERE_DEFAULT = PhysicsProfile(
    body_mass=0.058,
    friction=0.6,
    support_friction=0.5,
    table_friction=0.6,
    rolling_friction=0.003,
    spinning_friction=0.001,
    restitution=0.8,
    support_restitution=0.55,
    table_restitution=0.5,
    lateral_speed_std=0.02,
    spin_std=1.0,
    time_cap_s=5.0,
)

# A stand-in for a real robot: stiffer, bouncier PLA on PLA, a sloppier gripper, lighter parts.
_CUBE_REALITY_GAP = _CUBE_DEFAULT.model_copy(
    update=dict(
        body_mass=0.022,
        friction=0.3,
        support_friction=0.3,
        restitution=0.6,
        support_restitution=0.6,
        tilt_std_deg=5.0,
        yaw_std_deg=2.0,
        lateral_speed_std=0.02,
        spin_std=0.3,
    )
)

_SPHERE_REALITY_GAP = _SPHERE_DEFAULT.model_copy(
    update=dict(
        body_mass=0.056,
        friction=0.5,
        support_friction=0.4,
        rolling_friction=0.002,
        restitution=0.85,
        support_restitution=0.6,
        lateral_speed_std=0.04,
        spin_std=2.0,
    )
)

DEFAULT_PROFILES: dict[str, dict[str, PhysicsProfile]] = {
    "default": {"cube_stacking": _CUBE_DEFAULT, "sphere_dropping": _SPHERE_DEFAULT},
    "reality-gap": {"cube_stacking": _CUBE_REALITY_GAP, "sphere_dropping": _SPHERE_REALITY_GAP},
}


def resolve_profile(
    name: str, task: str, profiles: dict[str, dict[str, PhysicsProfile]] = DEFAULT_PROFILES
) -> PhysicsProfile:
    """The physics of `task` in profile `name`; ParamsError listing the valid names otherwise."""
    if name not in profiles:
        raise ParamsError(f"unknown physics profile {name!r}; valid profiles: {', '.join(sorted(profiles))}")
    by_task = profiles[name]
    if task not in by_task:
        raise ParamsError(
            f"physics profile {name!r} has no physics for task {task!r}; it covers: {', '.join(sorted(by_task))}"
        )
    return by_task[task]
