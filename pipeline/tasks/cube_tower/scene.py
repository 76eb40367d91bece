"""The three-cube tower: a base cube on the table and cubes 1, 2, 3 released in turn.

Frame: world, metres, table top z = 0, +x the robot's right, +y away from the robot. The base
cube's centre is placed at (0, 0, EDGE/2). Action i releases cube i exactly as cube_stacking
releases its upper cube (`cube_stacking.scene.release`: the same six-normal perturbation per
action, all 18 drawn from the trial's rng at reset, whatever happens), with its centre at
(xOff_i, yOff_i) from the centre of the cube below *as it rests* after action i-1 and its
lowest corner dropOff_i above that cube's highest corner.

After each action at rest the scene decides onTop_i (cube i touches cube i-1 and not the
table, its centre above cube i-1's centre by more than half an edge, and the same holds for
every cube below) and measures where cube i came to rest, the top of the tower the next
action inherits: towerX_i, towerY_i (cube i's centre relative to the base cube's) and tilt_i
(angle of its up axis from vertical), also when it fell. An action after a failed one is not
attempted: its variables, sampled and measured, are null and onTop_j is `not_attempted`.
Decided early (failure) once the released cube's centre drops below the top of the cube
below it. towerStands: all three actions succeeded.
"""

from __future__ import annotations

import math

from pipeline.sim.bullet import World
from pipeline.sim.physics import PhysicsProfile
from pipeline.sim.scene import BoxShapes, Setup
from pipeline.tasks import ACTION_FAILURE, ACTION_SUCCESS, NOT_ATTEMPTED
from pipeline.tasks.cube_stacking.scene import EDGE, lowest_vertex_offset, release, release_draws

ACTIONS = 3
_HALF = EDGE / 2
# Where the cubes wait between trials: far from each other and 1 m above the table.
_PARKING = ((-10.0, -3.0, 1.0), (-10.0, -1.0, 1.0), (-10.0, 1.0, 1.0), (-10.0, 3.0, 1.0))


def _tilt(q: tuple[float, float, float, float]) -> float:
    """Angle (rad) between a body's up axis with orientation q (xyzw) and the world's +z."""
    x, y, _, _ = q
    return float(math.acos(max(-1.0, min(1.0, 1 - 2 * (x * x + y * y)))))


class Scene:
    """A base cube and three cubes; one World reused across trials."""

    # A multi-action scene: the simulator calls next_action() at the end of each action.
    actions = ACTIONS

    def __init__(self, world: World, physics: PhysicsProfile):
        self.world = world
        self.physics = physics
        ph, w = physics, world
        # one collision shape per cube size (made once: shapes cannot be freed)
        self._shape = BoxShapes(world, (_HALF, _HALF, _HALF))
        shape = self._shape(1.0)
        w.set_material(w.plane, ph.table_friction, ph.table_restitution)
        self.base = w.add_body(shape, ph.support_mass, _PARKING[0])
        w.set_material(self.base, ph.support_friction, ph.support_restitution)
        self.cubes = []
        for i in range(ACTIONS):
            c = w.add_body(shape, ph.body_mass, _PARKING[i + 1])
            w.set_material(c, ph.friction, ph.restitution, ph.rolling_friction, ph.spinning_friction)
            self.cubes.append(c)
        self.stack = (self.base, *self.cubes)
        for b in self.stack:
            w.set_damping(b, ph.linear_damping, ph.angular_damping)
            w.never_sleep(b)
        # Half edge of each cube of the stack (base first).
        self._halves = [_HALF] * (ACTIONS + 1)
        if (ph.body_scale, ph.support_scale) != (1.0, 1.0):  # parts of another size
            self.physics = ph.model_copy(update={"body_scale": 1.0, "support_scale": 1.0})
            self.set_physics(ph)

    def set_physics(self, ph: PhysicsProfile) -> None:
        """Use profile `ph` from the next trial on: materials, masses and damping in place; a
        cube whose size changes is made anew (pybullet cannot resize a body)."""
        w, old = self.world, self.physics
        self.physics = ph
        if (ph.support_scale, ph.body_scale) != (old.support_scale, old.body_scale):
            # all anew, in the same order, so the bodies' order in the world never depends on
            # which trials came before
            for b in reversed(self.stack):
                w.remove_body(b)
            self.base = w.add_body(self._shape(ph.support_scale), ph.support_mass, _PARKING[0])
            self.cubes = [w.add_body(self._shape(ph.body_scale), ph.body_mass, _PARKING[i + 1])
                          for i in range(ACTIONS)]
            for b in (self.base, *self.cubes):
                w.never_sleep(b)
            self._halves = [_HALF * ph.support_scale] + [_HALF * ph.body_scale] * ACTIONS
        self.stack = (self.base, *self.cubes)
        w.set_material(w.plane, ph.table_friction, ph.table_restitution)
        w.set_mass(self.base, ph.support_mass)
        w.set_material(self.base, ph.support_friction, ph.support_restitution)
        for c in self.cubes:
            w.set_mass(c, ph.body_mass)
            w.set_material(c, ph.friction, ph.restitution, ph.rolling_friction, ph.spinning_friction)
        for b in self.stack:
            w.set_damping(b, ph.linear_damping, ph.angular_damping)

    def reset(self, values: dict, rng) -> Setup:
        w = self.world
        w.forget_contacts(dict(zip(self.stack, _PARKING)))
        self._per = release_draws(self.physics)
        self._n = rng.standard_normal(self._per * ACTIONS)
        self._values = values
        self._measured: dict = {}
        self._action = 0
        w.place(self.base, (0.0, 0.0, self._halves[0]))
        return self._release(1)

    def _release(self, i: int) -> Setup:
        """Release cube i onto the cube below as it rests now."""
        w, v = self.world, self._values
        below = self.stack[i - 1]
        (bx, by, bz), bq = w.pose(below)
        n = self._n[self._per * (i - 1): self._per * i]
        top = bz + lowest_vertex_offset(bq, self._halves[i - 1])
        fall = release(w, self.physics, self.cubes[i - 1], n, bx + float(v[f"xOff_{i}"]),
                       by + float(v[f"yOff_{i}"]), top, float(v[f"dropOff_{i}"]), self._halves[i])
        self._action = i
        # the cube just released first: the rest check stops at the first moving body
        moving = self.stack[i::-1]
        return Setup(bodies=self.stack, moving=moving, settle_after_s=fall + 0.02, measured=self._measured)

    def _on(self, i: int) -> bool:
        """Cube i rests on cube i-1: touches it, not the table, centre above its top."""
        w = self.world
        up, down = self.stack[i], self.stack[i - 1]
        return bool(
            w.position(up)[2] > w.position(down)[2] + self._halves[i - 1] and w.touching(up, down) and not w.touching(up, w.plane)
        )

    def early_outcome(self) -> bool | None:
        i = self._action
        if self.world.position(self.stack[i])[2] < self.world.position(self.stack[i - 1])[2] + self._halves[i - 1]:
            return False
        return None

    def next_action(self, early: bool | None) -> Setup | None:
        """End the current action (decide onTop_i, measure the tower) and release the next
        cube, or return None when the trial is over."""
        i, m, w = self._action, self._measured, self.world
        ok = early is None and all(self._on(j) for j in range(1, i + 1))
        m[f"onTop_{i}"] = ACTION_SUCCESS if ok else ACTION_FAILURE
        (x0, y0, _), _ = w.pose(self.base)
        (x, y, _), q = w.pose(self.cubes[i - 1])
        m[f"towerX_{i}"] = x - x0
        m[f"towerY_{i}"] = y - y0
        m[f"tilt_{i}"] = _tilt(q)
        if ok and i < ACTIONS:
            return self._release(i + 1)
        for j in range(i + 1, ACTIONS + 1):
            m[f"onTop_{j}"] = NOT_ATTEMPTED
            for name in (f"xOff_{j}", f"yOff_{j}", f"dropOff_{j}", f"towerX_{j}", f"towerY_{j}", f"tilt_{j}"):
                m[name] = None
        return None

    def final_outcome(self) -> bool:
        return all(self._measured.get(f"onTop_{j}") == ACTION_SUCCESS for j in range(1, ACTIONS + 1))
