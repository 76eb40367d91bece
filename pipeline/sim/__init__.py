"""pybullet scenes and physics: `Simulator(spec, physics).run_trial(values, rng)`.

Scenes live in the task folders (`pipeline/tasks/<task>/scene.py`, the spec's `scene`);
only `pipeline/sim/bullet.py` imports pybullet.
"""

from pipeline.sim.physics import (
    FAMILY,
    Draw,
    Family,
    PhysicsProfile,
    Variant,
    default_profiles,
    family_names,
    resolve_family,
    resolve_profile,
)
from pipeline.sim.simulator import Simulator, TrialResult

__all__ = ["default_profiles", "Draw", "FAMILY", "Family", "family_names", "PhysicsProfile", "resolve_family",
           "resolve_profile", "Simulator", "TrialResult", "Variant"]
