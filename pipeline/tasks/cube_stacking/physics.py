"""Physics profiles of cube stacking: two 5 cm, 25 g PLA-like cubes, and the family of
physics variants the model is learned over (docs/physics.md, "Families": every range and
where its numbers come from)."""

from __future__ import annotations

from pipeline.sim.physics import PhysicsProfile, Variant, make_variant

DEFAULT = PhysicsProfile(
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

# A stand-in for a real robot: stiffer, bouncier PLA on PLA, a sloppier gripper, lighter parts.
REALITY_GAP = DEFAULT.model_copy(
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

# Profile name -> the physics of this task.
PROFILES: dict[str, PhysicsProfile] = {"default": DEFAULT, "reality-gap": REALITY_GAP}


_WHERE = "pipeline/tasks/cube_stacking/physics.py: VARIANTS"

# Moderate spread of every field a variant does not target (domain randomization): materials
# +-12 %, masses +-4 %, the release around the default gripper's.
MATERIALS = {
    "friction": {"uniform": [0.35, 0.45]},
    "support_friction": {"uniform": [0.35, 0.45]},
    "restitution": {"uniform": [0.44, 0.56]},
    "support_restitution": {"uniform": [0.44, 0.56]},
}
MASSES = {"body_mass": {"uniform": [0.024, 0.026]}, "support_mass": {"uniform": [0.024, 0.026]}}
RELEASE = {
    "tilt_std_deg": {"uniform": [3.5, 4.5]},
    "yaw_std_deg": {"uniform": [0.8, 1.2]},
    "lateral_speed_std": {"uniform": [0.008, 0.012]},
    "spin_std": {"uniform": [0.08, 0.12]},
}
TABLE = {"table_friction": {"uniform": [0.5, 0.7]}}


def variants(base: PhysicsProfile, where: str) -> dict[str, Variant]:
    """The six variants around `base` (cube stacking's and the tower's), each name also a
    profile of its own; the FAMILY profile is their equal mixture."""
    return {
        # rubber-padded or sticky parts: high friction, dead impacts
        "grippy": make_variant(base, {
            "friction": {"uniform": [0.6, 0.9]}, "support_friction": {"uniform": [0.6, 0.9]},
            "restitution": {"uniform": [0.05, 0.3]}, "support_restitution": {"uniform": [0.05, 0.3]},
            **MASSES, **RELEASE, **TABLE}, f"{where}['grippy']"),
        # smooth, hard, bouncy parts
        "slippery": make_variant(base, {
            "friction": {"uniform": [0.15, 0.3]}, "support_friction": {"uniform": [0.15, 0.3]},
            "restitution": {"uniform": [0.6, 0.85]}, "support_restitution": {"uniform": [0.6, 0.85]},
            **MASSES, **RELEASE, **TABLE}, f"{where}['slippery']"),
        # a parallel-finger gripper opening unevenly: tilt, yaw, a lateral push and spin
        "parallel": make_variant(base, {
            "tilt_std_deg": {"uniform": [3.0, 7.0]}, "yaw_std_deg": {"uniform": [1.0, 3.0]},
            "lateral_speed_std": {"uniform": [0.01, 0.03]}, "spin_std": {"uniform": [0.1, 0.4]},
            **MATERIALS, **MASSES, **TABLE}, f"{where}['parallel']"),
        # a suction cup: hardly any tilt, the part pushed down as the vacuum breaks
        "suction": make_variant(base.model_copy(update={"drop_speed_std": 0.02}), {
            "tilt_std_deg": {"uniform": [0.0, 2.0]}, "yaw_std_deg": {"uniform": [0.0, 1.0]},
            "drop_speed": {"uniform": [0.05, 0.3]},
            "lateral_speed_std": {"uniform": [0.002, 0.01]}, "spin_std": {"uniform": [0.0, 0.05]},
            **MATERIALS, **MASSES, **TABLE}, f"{where}['suction']"),
        # another engine setting: a coarser time step and fewer solver iterations
        "coarse": make_variant(base.model_copy(update={"time_step": 1.0 / 120.0}), {
            "solver_iterations": {"uniform": [10, 20]},
            **MATERIALS, **MASSES, **RELEASE, **TABLE}, f"{where}['coarse']"),
        # imperfect parts: mass +-15 %, size +-3 % (3D-printed tolerance)
        "imperfect": make_variant(base, {
            "body_mass": {"uniform": [0.02125, 0.02875]}, "support_mass": {"uniform": [0.02125, 0.02875]},
            "body_scale": {"uniform": [0.97, 1.03]}, "support_scale": {"uniform": [0.97, 1.03]},
            **MATERIALS, **RELEASE, **TABLE}, f"{where}['imperfect']"),
    }


# Variant name -> variant; resolve_family(FAMILY, task) mixes them with equal weights.
VARIANTS: dict[str, Variant] = variants(DEFAULT, _WHERE)
