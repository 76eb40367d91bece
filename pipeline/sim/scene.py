"""The scene protocol. A task folder's scene module (the spec's `scene` key, e.g. `scene` for
`pipeline/tasks/<task>/scene.py`) defines `Scene(world, physics)` with:
  reset(values, rng) -> Setup   remove the previous trial's bodies, build this trial's bodies
                                (release perturbation drawn from `rng` only) and measure the
                                measured variables;
  early_outcome() -> bool|None  the outcome if it is already decided mid-run (e.g. the body
                                fell on the table), else None;
  final_outcome() -> bool       the outcome once everything is at rest.
Scenes touch pybullet only through `pipeline.sim.bullet.World`.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class Setup:
    """What a scene built for one trial."""

    # Body ids in the order of the task spec's `bodies` (recorded in trajectories).
    bodies: tuple[int, ...]
    # Body ids whose speeds decide rest.
    moving: tuple[int, ...]
    # Rest is not checked before this much simulated time (s): the free fall.
    settle_after_s: float
    # Measured task variables, SI units.
    measured: dict = field(default_factory=dict)
    # early_outcome() is not asked before this much simulated time (s): the scene's promise
    # that it would answer None until then (the sphere: still falling above the rim), so
    # skipping those checks changes nothing. 0: asked from the first check.
    undecided_until_s: float = 0.0
