"""Physics profiles of the tower: the cube_stacking profiles (same cubes, same release
perturbation), with a time cap covering three actions."""

from __future__ import annotations

from pipeline.sim.physics import PhysicsProfile, Variant
from pipeline.tasks.cube_stacking.physics import PROFILES as _CUBE
from pipeline.tasks.cube_stacking.physics import variants

# The time cap covers the whole trial (three releases and their settling).
_TIME_CAP_S = 9.0

# Profile name -> the physics of this task.
PROFILES: dict[str, PhysicsProfile] = {
    name: physics.model_copy(update={"time_cap_s": _TIME_CAP_S}) for name, physics in _CUBE.items()
}

# The cube variants (the same parts and grippers) around the tower's default.
VARIANTS: dict[str, Variant] = variants(PROFILES["default"], "pipeline/tasks/cube_tower/physics.py: VARIANTS")
