"""Sphere dropping (paper IV-B): a sphere released above a static container on the table.

Frame: world, metres, table top z = 0, the container's axis is the z axis.
The sphere's centre is released at (xOff, yOff, DROP_HEIGHT + RADIUS): its lowest point is
DROP_HEIGHT = 0.4 m above the table. The release perturbation (trial rng only): a horizontal
velocity (std `lateral_speed_std` per axis) and an angular velocity (std `spin_std` per
axis); five standard normals drawn on every trial.

Containers are surfaces of revolution (static concave triangle meshes) of a base profile
uniformly scaled by scalingFactor s (`BASE_DIMENSIONS`, at s = 1):
  Glass  straight, slightly tapered wall, flat bottom   curvature None
  Plate  a wide flat floor and a low, sloped rim       curvature Low
  Bowl   a deep spherical cap                           curvature High
Each stands on a short foot so its floor is above the table. contSize is the rim diameter
and contHeight the rim height above the table, both measured from the scaled mesh's
vertices, so contSize = s * BASE_SIZE[type] and contHeight = s * BASE_HEIGHT[type]
(s rounded to a multiple of SCALE_STEP = 0.002 to reuse meshes); `scaling_for_size` inverts it.

inCont: at rest, the sphere touches the container and not the table, its centre lies within
the rim radius horizontally, and its lowest contact with the container is below 90 % of the
rim height (it is held by the inside, not balanced on the rim of a too-narrow glass).
Decided early (False) as soon as the sphere lies on the table outside the rim (its centre
lower than the container's floor would allow, horizontally beyond the rim radius).
Decided early (True) once the sphere can no longer leave: its centre lies within the rim
radius and its mechanical energy per unit mass, e = |v|^2/2 + (I/m)|w|^2/2 + g z (a solid
sphere, I/m = 2R^2/5, Bullet's inertia), is below g * ceiling, with
  ceiling = 0.9 * rim height + R * lift - PENETRATION,
lift the smallest upward component of the inner surface's normal where the surface reaches
above 0.9 of the rim height (the steepest wall there: Glass 0.07, Bowl 0.48, Plate 0.93).
Contacts and damping only take energy away, so the centre never again rises above the
ceiling. Then (1) it cannot pass over the rim: crossing the rim's circle puts the centre
straight above the rim, at least a radius (less PENETRATION) above the rim height, which is
higher than the ceiling; (2) it comes to rest on the container, not the table (the container
lies between them), with its lowest contact below 0.9 of the rim height: a contact at or above
that height lies on the wall or the rim's edge, with the centre at least R * lift above it
(a contact normal on the edge of a concave rim is no flatter than the wall below it), so the
centre would be above the ceiling. inCont. On a plate the rim is lower than a resting
sphere's centre, so this bound, not a bound below the rim, is what decides it. Checked
against full runs to rest (tests/simulate/test_simulate_early.py); the trial's `steps` then count to
that moment rather than to rest.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from pipeline.errors import SpecError
from pipeline.sim.bullet import World
from pipeline.sim.physics import PhysicsProfile
from pipeline.sim.scene import Setup

# Sphere diameter 6.6 cm (a tennis ball).
RADIUS = 0.033
# Height of the sphere's lowest point above the table at release (m).
DROP_HEIGHT = 0.4
# Scaling factors are rounded to this step to reuse meshes: pybullet never frees a mesh
# collision shape (not even on disconnect; ~30-110 KB each), so the number of distinct meshes
# a process makes must be bounded: at most 301 per type over U[0.4, 1], ~50 MB in all.
SCALE_STEP = 2e-3
# inCont needs the lowest contact below this share of the rim height (final_outcome).
_HELD = 0.9
# Rotational kinetic energy per unit mass and squared spin: I / (2 m) = R^2 / 5.
_SPIN_ENERGY = RADIUS * RADIUS / 5
# The early decision's allowance for the sphere sinking into the container at a contact (m):
# Bullet resolves contacts after they penetrate, by well under a millimetre at these speeds.
PENETRATION = 1e-3
# Segments around the axis of every container mesh.
_SEGMENTS = 24
# The free fall computed in a batch (Scene.prepare) ends before the sphere's lowest point
# comes this close to the rim's height (m): far beyond Bullet's contact distances (its
# contact breaking threshold is 2 cm), so pybullet would generate no contact in those steps.
FREE_FALL_CLEARANCE = 0.1


@dataclass(frozen=True)
class ContainerDims:
    """A container's base profile at scalingFactor 1 (metres)."""

    # Rim radius and rim height above the table.
    rim_radius: float
    height: float
    # Height of the container's floor above the table (its foot).
    floor: float
    # Radius of the flat floor (Glass, Plate); 0 for a spherical cap (Bowl).
    floor_radius: float
    # contCurvature class.
    curvature: str


BASE_DIMENSIONS: dict[str, ContainerDims] = {
    "Glass": ContainerDims(rim_radius=0.062, height=0.15, floor=0.01, floor_radius=0.052, curvature="None"),
    "Plate": ContainerDims(rim_radius=0.10, height=0.022, floor=0.006, floor_radius=0.06, curvature="Low"),
    "Bowl": ContainerDims(rim_radius=0.13, height=0.10, floor=0.008, floor_radius=0.0, curvature="High"),
}
# contSize and contHeight at scalingFactor 1 (m).
BASE_SIZE = {k: 2 * d.rim_radius for k, d in BASE_DIMENSIONS.items()}
BASE_HEIGHT = {k: d.height for k, d in BASE_DIMENSIONS.items()}


def _check_type(cont_type: str) -> ContainerDims:
    if cont_type not in BASE_DIMENSIONS:
        raise SpecError(f"unknown contType {cont_type!r}; valid: {', '.join(BASE_DIMENSIONS)}")
    return BASE_DIMENSIONS[cont_type]


def scaling_for_size(cont_type: str, size: float) -> float:
    """The scalingFactor that gives a `cont_type` container of rim diameter `size` (m)."""
    return float(size) / (2 * _check_type(cont_type).rim_radius)


def scaling_for_height(cont_type: str, height: float) -> float:
    """The scalingFactor that gives a `cont_type` container of rim height `height` (m)."""
    return float(height) / _check_type(cont_type).height


def container_profile(cont_type: str) -> np.ndarray:
    """The inner profile at scale 1: (k, 2) points (radius, z) from the floor's centre to the rim."""
    d = _check_type(cont_type)
    if d.floor_radius > 0:
        # Glass, Plate: a flat floor and a straight (conical) wall up to the rim.
        return np.array([[0.0, d.floor], [d.floor_radius, d.floor], [d.rim_radius, d.height]])
    # Bowl: a spherical cap of radius rho through the floor's centre and the rim.
    depth = d.height - d.floor
    rho = (d.rim_radius**2 + depth**2) / (2 * depth)
    r = np.linspace(0.0, d.rim_radius, 7)
    z = d.floor + rho - np.sqrt(rho**2 - r**2)
    return np.column_stack([r, z])


def _foot(cont_type: str) -> np.ndarray:
    """The foot: a vertical ring (radius, z) from the table up to the container's underside."""
    d = BASE_DIMENSIONS[cont_type]
    prof = container_profile(cont_type)
    r_foot = d.floor_radius if d.floor_radius > 0 else 0.4 * d.rim_radius
    z_top = float(np.interp(r_foot, prof[:, 0], prof[:, 1]))
    return np.array([[r_foot, 0.0], [r_foot, z_top]])


def revolve(profile: np.ndarray, segments: int = _SEGMENTS) -> tuple[np.ndarray, np.ndarray]:
    """Triangle mesh (vertices (n, 3), indices (m, 3)) of a profile (radius, z) revolved about z.

    A first point on the axis (radius 0) becomes one vertex and a fan of triangles.
    """
    ang = np.linspace(0.0, 2 * math.pi, segments, endpoint=False)
    ring = np.column_stack([np.cos(ang), np.sin(ang)])
    verts: list[np.ndarray] = []
    tris: list[tuple[int, int, int]] = []
    start = 0
    if profile[0, 0] == 0.0:
        verts.append(np.array([[0.0, 0.0, profile[0, 1]]]))
        profile = profile[1:]
        start = 1
        for j in range(segments):
            tris.append((0, 1 + j, 1 + (j + 1) % segments))
    for i, (r, z) in enumerate(profile):
        verts.append(np.column_stack([r * ring, np.full(segments, z)]))
    for i in range(len(profile) - 1):
        a0, b0 = start + i * segments, start + (i + 1) * segments
        for j in range(segments):
            j1 = (j + 1) % segments
            tris.append((a0 + j, b0 + j, b0 + j1))
            tris.append((a0 + j, b0 + j1, a0 + j1))
    return np.vstack(verts), np.array(tris, dtype=int)


@functools.lru_cache(maxsize=None)
def _unit_mesh(cont_type: str) -> tuple[np.ndarray, np.ndarray]:
    v1, t1 = revolve(container_profile(cont_type))
    v2, t2 = revolve(_foot(cont_type))
    verts, tris = np.vstack([v1, v2]), np.vstack([t1, t2 + len(v1)])
    verts.flags.writeable = tris.flags.writeable = False
    return verts, tris


def lift_of(profile: np.ndarray, top: float) -> float:
    """The smallest upward component of the inner surface's unit normal over the segments of
    `profile` ((k, 2) points (radius, z) from the floor's centre out to the rim) that reach
    above `top`: the steepest wall there."""
    lift = 1.0
    for (r0, z0), (r1, z1) in zip(profile[:-1], profile[1:]):
        if z1 > top:
            # the segment's inward normal is (-dz, dr) / length; its upward part dr / length
            lift = min(lift, float((r1 - r0) / math.hypot(r1 - r0, z1 - z0)))
    return lift


@functools.lru_cache(maxsize=None)
def wall_lift(cont_type: str) -> float:
    """`lift_of` a container type's profile above 0.9 of its rim height (scale-free)."""
    return lift_of(container_profile(cont_type), _HELD * _check_type(cont_type).height)


def early_ceiling(cont_type: str, height: float, radius: float = RADIUS) -> float:
    """The height (m) below which a sphere's centre (of a ball of `radius`) must stay for
    good, counting its energy, for the early True decision on a `cont_type` container of rim
    height `height`."""
    return _HELD * height + radius * wall_lift(cont_type) - PENETRATION


def container_mesh(cont_type: str, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """The container's mesh (inner surface plus foot) scaled uniformly by `scale`."""
    _check_type(cont_type)
    verts, tris = _unit_mesh(cont_type)
    return verts * scale, tris.copy()


def measure_container(vertices: np.ndarray) -> tuple[float, float]:
    """(contSize, contHeight) of a container mesh: rim diameter and top height (m)."""
    return float(2 * np.hypot(vertices[:, 0], vertices[:, 1]).max()), float(vertices[:, 2].max())


# Where the sphere waits between trials, and where its container is parked meanwhile.
_SPHERE_PARKING = (-10.0, 0.0, 1.0)
_CONTAINER_PARKING = (10.0, 0.0, 0.0)


class Scene:
    """A sphere over one container on a table; one World reused across trials.

    pybullet never frees a mesh shape and leaks ~0.9 KB per body created, and every body in
    the world costs time at every step. So the scene keeps one sphere body for good, caches
    the container meshes by (contType, quantised scale) (at most 301 per type over
    U[0.4, 1]), and keeps the current container's body while consecutive trials use the same
    mesh: trials sorted by (contType, scalingFactor) create few bodies. Outcomes do not depend
    on the order either way.
    """

    def __init__(self, world: World, physics: PhysicsProfile):
        self.world = world
        self.physics = physics
        ph, w = physics, world
        w.set_material(w.plane, ph.table_friction, ph.table_restitution)
        self._balls = {1.0: w.sphere_shape(RADIUS)}
        self.sphere = w.add_body(self._balls[1.0], ph.body_mass, _SPHERE_PARKING)
        w.set_material(self.sphere, ph.friction, ph.restitution, ph.rolling_friction, ph.spinning_friction)
        w.set_damping(self.sphere, ph.linear_damping, ph.angular_damping)
        w.never_sleep(self.sphere)
        self._inertia = w.local_inertia(self.sphere)
        # The ball's radius (m) and its rotational energy per unit mass and squared spin.
        self._radius, self._spin_energy = RADIUS, _SPIN_ENERGY
        # (contType, quantised scale) -> (contSize, contHeight), see _size_height
        self._sizes: dict[tuple[str, int], tuple[float, float]] = {}
        # (contType, quantised scale) -> (mesh shape id, contSize, contHeight)
        self._shapes: dict[tuple[str, int], tuple[int, float, float]] = {}
        self._key: tuple[str, int] | None = None
        self.container: int | None = None
        self._rim_radius = 0.0
        self._height = 0.0
        self._floor = 0.0
        self._ceiling = 0.0
        # Scene.prepare's work per trial, by id of the trial's rng: (rng, values, the five
        # release normals, (steps, position, orientation, linear, angular) of the fall or None).
        self._prepared: dict[int, tuple] = {}
        if (ph.body_scale, ph.support_scale) != (1.0, 1.0):  # parts of another size
            self.physics = ph.model_copy(update={"body_scale": 1.0, "support_scale": 1.0})
            self.set_physics(ph)

    def set_physics(self, ph: PhysicsProfile) -> None:
        """Use profile `ph` from the next trial on: materials, mass and damping in place; a
        ball of another size (body_scale) is made anew (pybullet cannot resize a body).
        Containers are measured (contSize, contHeight), so support_scale does not apply."""
        w, old = self.world, self.physics
        self.physics = ph
        if ph.body_scale != old.body_scale:
            if ph.body_scale not in self._balls:
                self._balls[ph.body_scale] = w.sphere_shape(RADIUS * ph.body_scale)
            # the container goes too (made anew at the next reset, after the ball), so the
            # bodies' order in the world never depends on which trials came before
            if self.container is not None:
                w.remove_body(self.container)
                self.container, self._key = None, None
            w.remove_body(self.sphere)
            self.sphere = w.add_body(self._balls[ph.body_scale], ph.body_mass, _SPHERE_PARKING)
            w.never_sleep(self.sphere)
            self._radius = RADIUS * ph.body_scale
            self._spin_energy = self._radius * self._radius / 5
        w.set_material(w.plane, ph.table_friction, ph.table_restitution)
        w.set_mass(self.sphere, ph.body_mass)
        w.set_material(self.sphere, ph.friction, ph.restitution, ph.rolling_friction, ph.spinning_friction)
        w.set_damping(self.sphere, ph.linear_damping, ph.angular_damping)
        if self.container is not None:
            w.set_material(self.container, ph.support_friction, ph.support_restitution)
        self._inertia = w.local_inertia(self.sphere)
        self._prepared.clear()

    def _draws(self) -> int:
        """Standard normals one release takes from the trial's rng: five, and a sixth (the
        downward speed's jitter) when drop_speed_std > 0."""
        return 5 + (self.physics.drop_speed_std > 0)

    def _down(self, n: np.ndarray) -> float:
        """The downward release speed (m/s, >= 0) given the release normals `n`."""
        ph = self.physics
        v = ph.drop_speed
        if ph.drop_speed_std > 0:
            v = max(0.0, v + ph.drop_speed_std * float(n[5]))
        return float(v)

    def _container_shape(self, key: tuple[str, int]) -> tuple[int, float, float]:
        if key not in self._shapes:
            verts, tris = container_mesh(key[0], key[1] * SCALE_STEP)
            self._shapes[key] = (self.world.mesh_shape(verts, tris), *self._size_height(key))
        return self._shapes[key]

    def _size_height(self, key: tuple[str, int]) -> tuple[float, float]:
        """(contSize, contHeight) of a container mesh, measured once per mesh (no pybullet
        shape needed: prepare asks before the mesh is built)."""
        got = self._sizes.get(key)
        if got is None:
            got = self._sizes[key] = measure_container(container_mesh(key[0], key[1] * SCALE_STEP)[0])
        return got

    @staticmethod
    def order_key(values: dict) -> tuple[str, int]:
        """The container mesh a trial needs: trials run in this order reuse the container body
        (each new body costs time and ~0.7 KB pybullet never frees); outcomes do not depend on
        the order."""
        return (str(values["contType"]), int(round(float(values["scalingFactor"]) / SCALE_STEP)))

    def _release(self, values: dict, n: np.ndarray) -> tuple[tuple, tuple, tuple]:
        """The sphere's release: position, linear and angular velocity."""
        ph = self.physics
        v = ph.lateral_speed_std * n[0:2]
        spin = ph.spin_std * n[2:5]
        down = self._down(n)
        return (
            (float(values["xOff"]), float(values["yOff"]), DROP_HEIGHT + self._radius),
            (float(v[0]), float(v[1]), -down if down else 0.0),
            tuple(float(a) for a in spin),
        )

    def free_fall_steps(self, height: float, multiple: int) -> int:
        """Steps (a multiple of `multiple`) the released sphere surely falls without coming
        within FREE_FALL_CLEARANCE of a rim `height` high: Bullet's semi-implicit Euler
        drops a body released at rest vertically by g dt^2 k (k + 1) / 2 in k steps, and
        damping only slows it."""
        ph = self.physics
        room = DROP_HEIGHT - height - FREE_FALL_CLEARANCE
        if room <= 0:
            return 0
        per = ph.gravity * ph.time_step * ph.time_step / 2
        k = int((math.sqrt(1 + 8 * room / per) - 1) / 2)
        while k > 0 and per * k * (k + 1) > room:
            k -= 1
        return k - k % multiple

    def prepare(self, trials: list[tuple[dict, np.random.Generator, bool]], multiple: int) -> None:
        """Draw each trial's release normals now (from its own rng, as reset would) and
        compute the free fall of the unrecorded ones in one batch (`pipeline.sim.ballistic`),
        `free_fall_steps` steps each; their resets then place the sphere where pybullet's
        stepping would have brought it, bit for bit (tests/sim/test_ballistic.py)."""
        from pipeline.sim.ballistic import BodyState, free_fall

        falls = []
        ph = self.physics
        # the batch fall starts from rest with the nominal ball (free_fall_steps' bound)
        batch = ph.drop_speed == 0 and ph.drop_speed_std == 0 and self._radius == RADIUS
        for values, rng, recorded in trials:
            # a trial prepared twice keeps the draws it was first prepared with
            old = self._prepared.get(id(rng))
            n = old[2] if old is not None and old[0] is rng else rng.standard_normal(self._draws())
            k = 0
            if not recorded and batch:
                _, height = self._size_height(self.order_key(values))
                k = self.free_fall_steps(height, multiple)
            self._prepared[id(rng)] = (rng, values, n, None)
            if k:
                falls.append((rng, values, n, k))
        if not falls:
            return
        ph = self.physics
        starts = [self._release(values, n) for _, values, n, _ in falls]
        state = BodyState(
            position=np.array([s[0] for s in starts]),
            orientation=np.tile(np.array([0.0, 0.0, 0.0, 1.0]), (len(falls), 1)),
            linear=np.array([s[1] for s in starts]),
            angular=np.array([s[2] for s in starts]),
        )
        end = free_fall(
            state, np.array([k for *_, k in falls]), time_step=ph.time_step, gravity=ph.gravity,
            inv_mass=1.0 / ph.body_mass, inertia=self._inertia, linear_damping=ph.linear_damping,
            angular_damping=ph.angular_damping,
        )
        for i, (rng, values, n, k) in enumerate(falls):
            fall = (k, tuple(end.position[i].tolist()), tuple(end.orientation[i].tolist()),
                    tuple(end.linear[i].tolist()), tuple(end.angular[i].tolist()))
            self._prepared[id(rng)] = (rng, values, n, fall)

    def reset(self, values: dict, rng: np.random.Generator) -> Setup:
        ph, w = self.physics, self.world
        # A prepared trial: its rng's draws were taken then (and its fall computed, when
        # these are the values it was prepared with).
        got = self._prepared.pop(id(rng), None)
        prepared = None
        if got is not None and got[0] is rng:
            n = got[2]
            if got[1] is values:
                prepared = got[3]
        else:
            n = rng.standard_normal(self._draws())
        cont_type = str(values["contType"])
        dims = _check_type(cont_type)
        key = self.order_key(values)
        shape, size, height = self._container_shape(key)
        if key != self._key:
            if self.container is not None:
                w.remove_body(self.container)
            self.container = w.add_body(shape, 0.0, _CONTAINER_PARKING)
            w.set_material(self.container, ph.support_friction, ph.support_restitution)
            self._key = key
        # Park the sphere and the container; no contact cache survives the previous trial.
        w.forget_contacts({self.sphere: _SPHERE_PARKING, self.container: _CONTAINER_PARKING})
        w.place(self.container, (0.0, 0.0, 0.0))
        self._rim_radius, self._height = size / 2, height
        self._floor = dims.floor * key[1] * SCALE_STEP
        self._ceiling = early_ceiling(cont_type, height, self._radius)

        if prepared is None:
            position, linear, angular = self._release(values, n)
            w.place(self.sphere, position)
            w.set_velocity(self.sphere, linear, angular)
        else:
            w.set_state(self.sphere, *prepared[1:])
        # The time its lowest point takes to fall to the rim height, released at rest
        # vertically (damping only slows the fall). Until then its centre is more than a
        # radius above the rim: above the table-level test and above the early ceiling
        # (below rim height + radius), so early_outcome would answer None.
        v0 = self._down(n)
        if v0 == 0.0:
            fall = math.sqrt(2 * max(DROP_HEIGHT - height, 0.0) / ph.gravity)
        else:
            fall = (math.sqrt(v0 * v0 + 2 * ph.gravity * max(DROP_HEIGHT - height, 0.0)) - v0) / ph.gravity
        return Setup(
            bodies=(self.sphere, self.container),
            moving=(self.sphere,),
            settle_after_s=fall,
            measured={"contSize": size, "contHeight": height, "contCurvature": dims.curvature},
            undecided_until_s=fall,
            elapsed_steps=0 if prepared is None else prepared[0],
        )

    def early_outcome(self) -> bool | None:
        x, y, z = self.world.position(self.sphere)
        r2, rim2 = x * x + y * y, self._rim_radius**2
        # At table level outside the rim: on the table. (Inside the rim, a fast sphere can
        # dip below the container's floor for a step while the impact is resolved.)
        if z < self._radius + 0.5 * self._floor and r2 > rim2:
            return False
        # Inside, and too little energy ever to lift its centre to the ceiling: in the
        # container for good (see the module docstring).
        ceiling = self._ceiling
        if r2 < rim2 and z < ceiling:
            (vx, vy, vz), (wx, wy, wz) = self.world.velocity(self.sphere)
            g = self.physics.gravity
            e = 0.5 * (vx * vx + vy * vy + vz * vz) + self._spin_energy * (wx * wx + wy * wy + wz * wz) + g * z
            if e < g * ceiling:
                return True
        return None

    def final_outcome(self) -> bool:
        w = self.world
        x, y, _ = w.position(self.sphere)
        if math.hypot(x, y) >= self._rim_radius or w.touching(self.sphere, w.plane):
            return False
        pts = w.contacts(self.sphere, self.container)
        return bool(pts) and min(c.position_on_b[2] for c in pts) < _HELD * self._height
