"""Cube stacking (paper IV-A): CubeUp released above CubeDown, which rests on the table.

Frame: world, metres, table top z = 0, +x the robot's right, +y away from the robot.
CubeDown's centre is at (0, 0, EDGE/2). CubeUp's centre is released at (xOff, yOff, z) where
z puts CubeUp's lowest point `dropOff` above CubeDown's top face (the tilt of the release
perturbation lowers a corner, so z is computed from the tilted cube's lowest vertex).

The gripper opening is modelled by a release perturbation drawn from the trial's rng: tilt
about x and y and yaw about z (normal, std `tilt_std_deg`, `yaw_std_deg`), a horizontal
velocity (std `lateral_speed_std` per axis) and an angular velocity (std `spin_std` per axis).
Six standard normals are drawn in that order on every trial, whatever the profile.

onTop: at rest, CubeUp touches CubeDown, does not touch the table, and its centre lies
higher than CubeDown's top face. Decided early (False) once CubeUp's centre drops below
CubeDown's top face (it can no longer end on top).
Colours are visual only.
"""

from __future__ import annotations

import math

import numpy as np

from pipeline.sim.bullet import World, quaternion_from_euler
from pipeline.sim.physics import PhysicsProfile
from pipeline.sim.scene import BoxShapes, Setup

# Cube edge length (m).
EDGE = 0.05
_HALF = EDGE / 2
# Where the cubes wait between trials: far from each other and 1 m above the table.
_PARKING = ((-10.0, -2.0, 1.0), (-10.0, 2.0, 1.0))
# The 8 vertices of a cube centred at the origin, body frame.
_VERTICES = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * _HALF


def _lowest_vertex_offset(q: tuple[float, float, float, float], half: float = _HALF) -> float:
    """How far below its centre the lowest vertex of a cube of half edge `half` with
    orientation q (xyzw) lies."""
    x, y, z, w = q
    # Third row of the rotation matrix: world z of each body-frame axis.
    r20 = 2 * (x * z - w * y)
    r21 = 2 * (y * z + w * x)
    r22 = 1 - 2 * (x * x + y * y)
    return float(half * (abs(r20) + abs(r21) + abs(r22)))


# Standard normals one release draws from the trial's rng (tilt x, tilt y, yaw, vx, vy, spin),
# and a seventh (the downward speed's jitter) only when the profile's drop_speed_std > 0.
RELEASE_DRAWS = 6


def release_draws(ph: PhysicsProfile) -> int:
    """How many standard normals one release takes from the trial's rng in profile `ph`."""
    return RELEASE_DRAWS + (ph.drop_speed_std > 0)


def down_speed(ph: PhysicsProfile, n: np.ndarray) -> float:
    """The downward release speed (m/s, >= 0) of a release perturbed by the normals `n`."""
    v = ph.drop_speed
    if ph.drop_speed_std > 0:
        v = max(0.0, v + ph.drop_speed_std * float(n[RELEASE_DRAWS]))
    return float(v)


def fall_time(drop: float, v0: float, gravity: float) -> float:
    """Time (s) a body released with downward speed v0 (m/s) takes to fall `drop` metres."""
    drop = max(drop, 0.0)
    if v0 == 0.0:
        return math.sqrt(2 * drop / gravity)
    return (math.sqrt(v0 * v0 + 2 * gravity * drop) - v0) / gravity


def release(
    w: World, ph: PhysicsProfile, body: int, n: np.ndarray, x: float, y: float, top_z: float, drop: float,
    half: float = _HALF,
) -> float:
    """Release cube `body` (half edge `half`) with its centre at (x, y) and its lowest corner
    `drop` above the height `top_z`, perturbed by the normals `n` (`release_draws(ph)` of
    them, see the module docstring); returns the free-fall time (s). Shared by every scene
    that releases a cube this way."""
    roll, pitch = np.radians(ph.tilt_std_deg * n[0:2])
    yaw = math.radians(ph.yaw_std_deg * n[2])
    vx, vy = ph.lateral_speed_std * n[3:5]
    spin = ph.spin_std * n[5]
    v0 = down_speed(ph, n)
    q = quaternion_from_euler(float(roll), float(pitch), yaw)
    z = top_z + drop + _lowest_vertex_offset(q, half)
    w.place(body, (x, y, z), q)
    # The spin is about the tilt axis (the gripper fingers letting go unevenly).
    ax, ay = float(n[0]), float(n[1])
    # Python's float arithmetic, not np.linalg.norm: BLAS's dot kernel is chosen by the CPU
    # and rounds differently on some (the same trials bit for bit on every machine).
    norm = math.sqrt(ax * ax + ay * ay) or 1.0
    w.set_velocity(body, (float(vx), float(vy), -v0 if v0 else 0.0), tuple(float(spin) * a / norm for a in (ax, ay, 0.0)))
    return fall_time(drop, v0, ph.gravity)


def lowest_vertex_offset(q: tuple[float, float, float, float], half: float = _HALF) -> float:
    """How far below its centre the lowest vertex of a cube (half edge `half`) with
    orientation q lies (m); by symmetry also how far above it the highest lies."""
    return _lowest_vertex_offset(q, half)


def _untouched_s(drop: float, gravity: float, half: float = _HALF, v0: float = 0.0) -> float:
    """A time (s) before which the released cube touches nothing: its centre starts at least
    `drop` + a half edge above the lower cube's top (its lowest corner `drop` above it) and
    falls freely from rest vertically (damping only slows it), and no point of a cube lies more
    than half an edge times sqrt(3) below its centre. Until then the lower cube rests and the
    upper centre stays above its top: early_outcome would answer None. (v0: the downward
    release speed, m/s.)"""
    return fall_time(drop - (math.sqrt(3) - 1) * half, v0, gravity)


class Scene:
    """Two cubes on a table; one World reused across trials."""

    def __init__(self, world: World, physics: PhysicsProfile):
        self.world = world
        self.physics = physics
        ph, w = physics, world
        # one collision shape per cube size (made once: shapes cannot be freed)
        self._shape = BoxShapes(world, (_HALF, _HALF, _HALF))
        shape = self._shape(1.0)
        w.set_material(w.plane, ph.table_friction, ph.table_restitution)
        self.down = w.add_body(shape, ph.support_mass, _PARKING[0])
        w.set_material(self.down, ph.support_friction, ph.support_restitution)
        self.up = w.add_body(shape, ph.body_mass, _PARKING[1])
        w.set_material(self.up, ph.friction, ph.restitution, ph.rolling_friction, ph.spinning_friction)
        for b in (self.down, self.up):
            w.set_damping(b, ph.linear_damping, ph.angular_damping)
            w.never_sleep(b)
        self._half_down = self._half_up = _HALF
        if (ph.body_scale, ph.support_scale) != (1.0, 1.0):  # parts of another size
            self.physics = ph.model_copy(update={"body_scale": 1.0, "support_scale": 1.0})
            self.set_physics(ph)

    def set_physics(self, ph: PhysicsProfile) -> None:
        """Use profile `ph` from the next trial on: materials, masses and damping of the
        bodies in place; a body whose size changes is made anew (pybullet cannot resize)."""
        w, old = self.world, self.physics
        self.physics = ph
        if (ph.support_scale, ph.body_scale) != (old.support_scale, old.body_scale):
            # both anew, in the same order, so the bodies' order in the world never depends
            # on which trials came before
            w.remove_body(self.up)
            w.remove_body(self.down)
            self.down = w.add_body(self._shape(ph.support_scale), ph.support_mass, _PARKING[0])
            self.up = w.add_body(self._shape(ph.body_scale), ph.body_mass, _PARKING[1])
            for b in (self.down, self.up):
                w.never_sleep(b)
            self._half_down, self._half_up = _HALF * ph.support_scale, _HALF * ph.body_scale
        w.set_material(w.plane, ph.table_friction, ph.table_restitution)
        w.set_mass(self.down, ph.support_mass)
        w.set_material(self.down, ph.support_friction, ph.support_restitution)
        w.set_mass(self.up, ph.body_mass)
        w.set_material(self.up, ph.friction, ph.restitution, ph.rolling_friction, ph.spinning_friction)
        for b in (self.down, self.up):
            w.set_damping(b, ph.linear_damping, ph.angular_damping)

    def reset(self, values: dict, rng: np.random.Generator) -> Setup:
        ph, w = self.physics, self.world
        # The same two bodies every trial, with no contact cache left from the previous one.
        w.forget_contacts({self.down: _PARKING[0], self.up: _PARKING[1]})
        n = rng.standard_normal(release_draws(ph))
        hd, hu = self._half_down, self._half_up
        w.place(self.down, (0.0, 0.0, hd))
        drop = float(values["dropOff"])
        fall = release(w, ph, self.up, n, float(values["xOff"]), float(values["yOff"]), 2 * hd, drop, hu)
        # moving: the released cube first, the one most often still moving (the rest check stops
        # at the first moving body)
        return Setup(
            bodies=(self.down, self.up), moving=(self.up, self.down), settle_after_s=fall + 0.02,
            undecided_until_s=_untouched_s(drop, ph.gravity, hu, down_speed(ph, n)),
        )

    def early_outcome(self) -> bool | None:
        z_up = self.world.position(self.up)[2]
        z_top = self.world.position(self.down)[2] + self._half_down
        if z_up < z_top:
            return False
        return None

    def final_outcome(self) -> bool:
        w = self.world
        z_up = w.position(self.up)[2]
        z_top = w.position(self.down)[2] + self._half_down
        return bool(
            z_up > z_top and w.touching(self.up, self.down) and not w.touching(self.up, w.plane)
        )
