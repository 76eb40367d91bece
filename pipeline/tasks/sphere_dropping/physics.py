"""Physics profiles of sphere dropping: a 6.6 cm, 58 g ball and static containers, and the
family of physics variants the model is learned over (docs/physics.md, "Families")."""

from __future__ import annotations

from pipeline.sim.physics import PhysicsProfile, Variant, make_variant

DEFAULT = PhysicsProfile(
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

# A stand-in for a real robot: a sloppier release, slightly different materials.
REALITY_GAP = DEFAULT.model_copy(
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

# Profile name -> the physics of this task.
PROFILES: dict[str, PhysicsProfile] = {"default": DEFAULT, "reality-gap": REALITY_GAP}


_WHERE = "pipeline/tasks/sphere_dropping/physics.py: VARIANTS"
# Moderate spread of the fields a variant does not target (domain randomization).
MATERIALS = {
    "friction": {"uniform": [0.5, 0.7]},
    "support_friction": {"uniform": [0.42, 0.58]},
    "restitution": {"uniform": [0.75, 0.85]},
    "support_restitution": {"uniform": [0.48, 0.62]},
    "rolling_friction": {"uniform": [0.002, 0.004]},
}
MASS = {"body_mass": {"uniform": [0.056, 0.060]}}
RELEASE = {"lateral_speed_std": {"uniform": [0.015, 0.025]}, "spin_std": {"uniform": [0.7, 1.3]}}
TABLE = {"table_friction": {"uniform": [0.5, 0.7]}}

# Variant name -> variant; resolve_family(FAMILY, task) mixes them with equal weights.
VARIANTS: dict[str, Variant] = {
    # a grippy, damped container (a rubber-lined bowl): high friction, the container's
    # restitution low (the ball stays a ball: 0.7-0.8)
    "grippy": make_variant(DEFAULT, {
        "friction": {"uniform": [0.6, 0.9]}, "support_friction": {"uniform": [0.6, 0.9]},
        "support_restitution": {"uniform": [0.05, 0.3]}, "restitution": {"uniform": [0.7, 0.8]},
        "rolling_friction": {"uniform": [0.002, 0.004]}, **MASS, **RELEASE, **TABLE}, f"{_WHERE}['grippy']"),
    # a smooth, hard container (glazed ceramic, glass): low friction, bouncy
    "slippery": make_variant(DEFAULT, {
        "friction": {"uniform": [0.15, 0.3]}, "support_friction": {"uniform": [0.15, 0.3]},
        "support_restitution": {"uniform": [0.6, 0.85]}, "restitution": {"uniform": [0.8, 0.9]},
        "rolling_friction": {"uniform": [0.001, 0.003]}, **MASS, **RELEASE, **TABLE}, f"{_WHERE}['slippery']"),
    # parallel fingers opening: a lateral push and spin
    "parallel": make_variant(DEFAULT, {
        "lateral_speed_std": {"uniform": [0.01, 0.03]}, "spin_std": {"uniform": [0.1, 0.4]},
        **MATERIALS, **MASS, **TABLE}, f"{_WHERE}['parallel']"),
    # a suction cup: the ball pushed down as the vacuum breaks, hardly any lateral motion
    "suction": make_variant(DEFAULT.model_copy(update={"drop_speed_std": 0.02}), {
        "drop_speed": {"uniform": [0.05, 0.3]},
        "lateral_speed_std": {"uniform": [0.002, 0.01]}, "spin_std": {"uniform": [0.0, 0.2]},
        **MATERIALS, **MASS, **TABLE}, f"{_WHERE}['suction']"),
    # another engine setting
    "coarse": make_variant(DEFAULT.model_copy(update={"time_step": 1.0 / 120.0}), {
        "solver_iterations": {"uniform": [10, 20]},
        **MATERIALS, **MASS, **RELEASE, **TABLE}, f"{_WHERE}['coarse']"),
    # an imperfect ball: mass +-15 %, diameter +-3 %
    "imperfect": make_variant(DEFAULT, {
        "body_mass": {"uniform": [0.0493, 0.0667]}, "body_scale": {"uniform": [0.97, 1.03]},
        **MATERIALS, **RELEASE, **TABLE}, f"{_WHERE}['imperfect']"),
}
