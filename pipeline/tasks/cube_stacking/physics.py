"""Physics profiles of cube stacking: two 5 cm, 25 g PLA-like cubes (docs/physics.md)."""

from __future__ import annotations

from pipeline.sim.physics import PhysicsProfile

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
