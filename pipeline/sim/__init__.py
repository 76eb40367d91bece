"""pybullet scenes and physics: `Simulator(spec, physics).run_trial(values, rng)`.

Scenes live in `pipeline/sim/scenes/<scene>.py` (chosen by the task spec's `scene`);
only `pipeline/sim/bullet.py` imports pybullet.
"""

from pipeline.sim.physics import DEFAULT_PROFILES, PhysicsProfile, resolve_profile
from pipeline.sim.simulator import Simulator, TrialResult

__all__ = ["DEFAULT_PROFILES", "PhysicsProfile", "resolve_profile", "Simulator", "TrialResult"]
