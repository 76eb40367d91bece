"""The scene protocol. A task folder's scene module (the spec's `scene` key, e.g. `scene` for
`pipeline/tasks/<task>/scene.py`) defines `Scene(world, physics)` with:
  reset(values, rng) -> Setup   remove the previous trial's bodies, build this trial's bodies
                                (release perturbation drawn from `rng` only) and measure the
                                measured variables;
  early_outcome() -> bool|None  the outcome if it is already decided mid-run (e.g. the body
                                fell on the table), else None;
  final_outcome() -> bool       the outcome once everything is at rest.
and may define
  prepare(trials)               given the trials about to run, in run order, as (values, rng,
                                recorded) tuples, work out in one batch what it can before
                                their resets (the sphere: its free fall, `Setup.elapsed_steps`);
                                a reset whose trial was not prepared works as without it;
  set_physics(physics)          use another PhysicsProfile from the next reset on (materials,
                                masses, sizes; a physics family's per-trial draw), leaving
                                the world as a Scene built in it would be (Simulator.set_physics
                                sets the engine; a scene without it cannot run a family).
A scene honours every knob of its profile from its construction on (sizes included).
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
    # Physics steps the scene has already advanced the trial by (the sphere's free fall,
    # computed in a batch by `pipeline.sim.ballistic` and placed in the world as pybullet's
    # own stepping would have left it): the simulator counts steps, checks and the time cap
    # from here. A multiple of the simulator's check interval; 0 for a trial that must be
    # stepped from its release (a recorded one, whose every sample comes from pybullet).
    elapsed_steps: int = 0


class BoxShapes:
    """A world's box collision shapes, one per scale of `half_extents` (m): `shapes(scale)` is
    made at its first call and reused after (pybullet cannot free a shape, and a new one at
    each trial of a physics family would grow the world)."""

    def __init__(self, world, half_extents: tuple[float, float, float]):
        self.world = world
        self.half_extents = half_extents
        self._made: dict[float, int] = {}

    def __call__(self, scale: float) -> int:
        """The shape at size `scale` (1.0: `half_extents` themselves)."""
        if scale not in self._made:
            self._made[scale] = self.world.box_shape(tuple(h * scale for h in self.half_extents))
        return self._made[scale]
