"""Physics profiles of sphere dropping: a 6.6 cm, 58 g ball and static containers (docs/physics.md)."""

from __future__ import annotations

from pipeline.sim.physics import PhysicsProfile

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
