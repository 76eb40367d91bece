"""The one module that imports pybullet: a thin world wrapper the scenes build on.

Units are SI (metres, kilograms, seconds); +z is up; the table is the plane z = 0.
Quaternions are x, y, z, w (pybullet's order).
"""

from __future__ import annotations

import functools
import math
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


def _import_pybullet_quietly():
    """Import pybullet with file descriptors 1 and 2 pointed at /dev/null.

    Its C extension prints "pybullet build time: ..." when it loads (to stderr in the 3.2.7
    wheel, to stdout in other builds), once in every process and pool worker. Python's own
    streams are flushed first and C's buffers before the descriptors are restored, so nothing
    else is lost or reordered; an import error is raised as usual.
    """
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (AttributeError, OSError, ValueError):
            pass
    try:
        saved = (os.dup(1), os.dup(2))
    except OSError:  # a descriptor is closed: nothing to protect
        import pybullet

        return pybullet
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, 1)
        os.dup2(null, 2)
        import pybullet

        try:
            import ctypes

            ctypes.CDLL(None).fflush(None)  # C stdio buffers go to /dev/null too
        except (OSError, AttributeError):  # pragma: no cover - no libc symbol table
            pass
        return pybullet
    finally:
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in (*saved, null):
            os.close(fd)


p = _import_pybullet_quietly()
_GEOM = {"box": p.GEOM_BOX, "sphere": p.GEOM_SPHERE, "cylinder": p.GEOM_CYLINDER}


def pybullet_version() -> str:
    """The installed pybullet version (for recording metadata)."""
    try:
        from importlib.metadata import version

        return version("pybullet")
    except Exception:  # pragma: no cover - metadata missing in odd installs
        return str(p.getAPIVersion())


def quaternion_from_euler(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """Quaternion (x, y, z, w) of the extrinsic x-y-z rotation (radians)."""
    return tuple(p.getQuaternionFromEuler((roll, pitch, yaw)))


# Two bodies touch when a contact point's separation is at most this (m); resting contacts
# sit at about -1e-4.
TOUCH_DISTANCE = 1e-3


@dataclass(frozen=True)
class Contact:
    """One contact point: the position on body B (world frame, metres) and the normal force (N)."""

    position_on_b: tuple[float, float, float]
    normal_force: float


# Sizes each primitive takes (metres): box half extents; sphere radius; cylinder radius, height.
_SIZES = {"box": 3, "sphere": 1, "cylinder": 2}


def _check_size(kind: str, size: tuple[float, ...]) -> None:
    if len(size) != _SIZES[kind] or not all(math.isfinite(v) and v > 0 for v in size):
        raise ValueError(f"a {kind} takes {_SIZES[kind]} positive size(s) in metres, got {size}")


@dataclass(frozen=True)
class Part:
    """One primitive of a compound shape, posed in the body's frame (metres; quaternion
    x, y, z, w). Made by `Part.box`, `Part.sphere` or `Part.cylinder`."""

    kind: str
    size: tuple[float, ...]
    position: tuple[float, float, float] = (0.0, 0.0, 0.0)
    orientation: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)

    def __post_init__(self) -> None:
        if self.kind not in _SIZES:
            raise ValueError(f"a part is a box, a sphere or a cylinder, not {self.kind!r}")
        _check_size(self.kind, self.size)
        if len(self.position) != 3 or len(self.orientation) != 4:
            raise ValueError(f"a {self.kind} part's pose is (x, y, z) and (qx, qy, qz, qw), got {self.position}, {self.orientation}")

    @classmethod
    def box(cls, half_extents, position=(0.0, 0.0, 0.0), orientation=(0.0, 0.0, 0.0, 1.0)) -> "Part":
        return cls("box", tuple(float(v) for v in half_extents), tuple(position), tuple(orientation))

    @classmethod
    def sphere(cls, radius: float, position=(0.0, 0.0, 0.0)) -> "Part":
        return cls("sphere", (float(radius),), tuple(position))

    @classmethod
    def cylinder(cls, radius: float, height: float, position=(0.0, 0.0, 0.0),
                 orientation=(0.0, 0.0, 0.0, 1.0)) -> "Part":
        """A cylinder about the part's z axis, centred on its position."""
        return cls("cylinder", (float(radius), float(height)), tuple(position), tuple(orientation))


class World:
    """One pybullet DIRECT client: a plane at z = 0 and whatever bodies a scene adds.

    Collision shapes cannot be freed while used, so scenes keep the shape ids they make
    (see `box_shape`, `sphere_shape`, `cylinder_shape`, `compound_shape`, `mesh_shape`)
    and reuse them.
    """

    def __init__(
        self,
        time_step: float,
        solver_iterations: int,
        gravity: float = 9.81,
        restitution_threshold: float = 0.2,
    ):
        self.client = p.connect(p.DIRECT)
        # Poses already queried at the current step ({body: (position, quaternion)}): a dict
        # the simulator sets for a trial and empties after each step, None otherwise. Every
        # pose or position asked for again at the same step (a trajectory sample, the check,
        # the final outcome, the last sample) is read from it instead of asking pybullet; the
        # calls that move a body (place, set_velocity, set_state, forget_contacts, step) empty it.
        self.memo: dict | None = None
        # Velocities already queried at the current step ({body: (linear, angular)}), kept
        # like `memo` (the sphere's energy bound and the rest check ask for the same
        # velocity), None otherwise.
        self.velocities: dict | None = None
        self.time_step = time_step
        self.solver_iterations = solver_iterations
        self.gravity = gravity
        self.restitution_threshold = restitution_threshold
        # Physics steps one stepSimulation call advances (see `use_block`).
        self._block = 1
        self._configure()
        self.plane = self._make_plane()

    def _configure(self) -> None:
        c = self.client
        p.setGravity(0, 0, -self.gravity, physicsClientId=c)
        p.setPhysicsEngineParameter(
            fixedTimeStep=self.time_step,
            numSolverIterations=self.solver_iterations,
            numSubSteps=0,
            deterministicOverlappingPairs=1,
            restitutionVelocityThreshold=self.restitution_threshold,
            physicsClientId=c,
        )

    def set_engine(self, time_step: float, solver_iterations: int, gravity: float, restitution_threshold: float) -> None:
        """Change the engine settings between trials (time step, solver iterations, gravity,
        restitution threshold); nothing is called when they are the same."""
        new = (float(time_step), int(solver_iterations), float(gravity), float(restitution_threshold))
        if new == (self.time_step, self.solver_iterations, self.gravity, self.restitution_threshold):
            return
        self.time_step, self.solver_iterations, self.gravity, self.restitution_threshold = new
        self._configure()
        self._block = 1

    def set_mass(self, body: int, mass: float) -> None:
        """A dynamic body's mass (kg); its inertia follows from its shape. The world's gravity
        is set again after it: Bullet's setMassProps stores the body's weight as mass * g,
        adding a body (and setting gravity) as g / inverse mass, which can differ in the last
        bit; so a body whose mass was changed moves bit for bit as one created with it."""
        c = self.client
        p.changeDynamics(body, -1, mass=mass, physicsClientId=c)
        p.setGravity(0, 0, -self.gravity, physicsClientId=c)

    def use_block(self, k: int) -> None:
        """Make each stepSimulation call advance `k` physics steps of `time_step` (a power of 2).

        Bullet then runs k internal steps per call (fixedTimeStep = k * time_step, numSubSteps
        = k): dividing by a power of two is exact, so each internal step is the same
        time_step and the state after the call is bit for bit that of k single calls (tested
        on every task), while pybullet's per-call cost (~3 us a call, a third of a sphere
        step) is paid once. k = 1 is the single-step setting every other call of this World
        relies on (`forget_contacts`, `step`).
        """
        if k == self._block:
            return
        if k < 1 or k & (k - 1):
            raise ValueError(f"steps per call must be a power of 2, got {k}")
        if k == 1:
            p.setPhysicsEngineParameter(fixedTimeStep=self.time_step, numSubSteps=0, physicsClientId=self.client)
        else:
            p.setPhysicsEngineParameter(
                fixedTimeStep=self.time_step * k, numSubSteps=k, physicsClientId=self.client
            )
        self._block = k

    def _make_plane(self) -> int:
        shape = p.createCollisionShape(p.GEOM_PLANE, physicsClientId=self.client)
        return p.createMultiBody(0, shape, useMaximalCoordinates=True, physicsClientId=self.client)

    # ---- shapes (kept by the caller and reused) -------------------------------------------
    def box_shape(self, half_extents: tuple[float, float, float]) -> int:
        return p.createCollisionShape(p.GEOM_BOX, halfExtents=half_extents, physicsClientId=self.client)

    def sphere_shape(self, radius: float) -> int:
        return p.createCollisionShape(p.GEOM_SPHERE, radius=radius, physicsClientId=self.client)

    def cylinder_shape(self, radius: float, height: float) -> int:
        """A solid cylinder about the body's z axis, centred on the body's origin (metres)."""
        _check_size("cylinder", (radius, height))
        return p.createCollisionShape(p.GEOM_CYLINDER, radius=radius, height=height, physicsClientId=self.client)

    def compound_shape(self, parts: "Sequence[Part]") -> int:
        """One shape made of several primitives, each at its own pose in the body's frame
        (`Part.box`, `Part.sphere`, `Part.cylinder`): a ring of boxes, a cup of a cylinder
        base and wall slabs, a dumbbell. The body's origin is its centre of mass (put the
        parts around it); Bullet gives a compound the inertia of a solid box filling its
        bounding box, whatever the parts (`local_inertia` tells what it holds)."""
        parts = list(parts)
        if not parts:
            raise ValueError("a compound shape needs at least one part")
        return p.createCollisionShapeArray(
            shapeTypes=[_GEOM[q.kind] for q in parts],
            radii=[q.size[0] if q.kind != "box" else 0.0 for q in parts],
            halfExtents=[q.size if q.kind == "box" else (0.0, 0.0, 0.0) for q in parts],
            lengths=[q.size[1] if q.kind == "cylinder" else 0.0 for q in parts],
            collisionFramePositions=[q.position for q in parts],
            collisionFrameOrientations=[q.orientation for q in parts],
            physicsClientId=self.client,
        )

    def mesh_shape(self, vertices: np.ndarray, indices: np.ndarray) -> int:
        """A static concave triangle mesh (vertices (n, 3) metres; indices (m, 3))."""
        return p.createCollisionShape(
            p.GEOM_MESH,
            vertices=np.asarray(vertices, dtype=float).tolist(),
            indices=np.asarray(indices, dtype=int).ravel().tolist(),
            flags=p.GEOM_FORCE_CONCAVE_TRIMESH,
            physicsClientId=self.client,
        )

    # ---- bodies ---------------------------------------------------------------------------
    def add_body(
        self,
        shape: int,
        mass: float,
        position,
        orientation=(0.0, 0.0, 0.0, 1.0),
    ) -> int:
        """A rigid body (mass 0: static) with maximal coordinates (the fast path)."""
        return p.createMultiBody(
            baseMass=mass,
            baseCollisionShapeIndex=shape,
            basePosition=position,
            baseOrientation=orientation,
            useMaximalCoordinates=True,
            physicsClientId=self.client,
        )

    def remove_body(self, body: int) -> None:
        p.removeBody(body, physicsClientId=self.client)

    def never_sleep(self, body: int) -> None:
        """Keep a dynamic body awake (Bullet deactivates bodies resting for 2 s otherwise)."""
        p.changeDynamics(body, -1, activationState=p.ACTIVATION_STATE_DISABLE_SLEEPING, physicsClientId=self.client)

    def _moved(self) -> None:
        """Forget the poses and velocities kept for the current step (a body was moved)."""
        if self.memo:
            self.memo.clear()
        if self.velocities:
            self.velocities.clear()

    def place(self, body: int, position, orientation=(0.0, 0.0, 0.0, 1.0)) -> None:
        """Teleport a body to a pose and stop it."""
        self._moved()
        c = self.client
        p.resetBasePositionAndOrientation(body, position, orientation, physicsClientId=c)
        p.resetBaseVelocity(body, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), physicsClientId=c)

    def forget_contacts(self, parking: dict[int, tuple[float, float, float]]) -> None:
        """Leave no trace of the previous trial on the given bodies: move each to its parking
        position (far from everything else), make one stepSimulation call there, which drops
        the pairs and contact points (warm-start impulses) that no longer touch and overwrites
        the bodies' per-step state, then park them again at rest. The call advances the
        current block's steps (1 or the simulator's k): after the first step there is nothing
        left to drop, and the bodies are parked again, so the trials that follow are the same
        bit for bit either way (tested on all three tasks), and no `use_block` switch (two
        ~9 us `setPhysicsEngineParameter` calls a trial) is needed.

        pybullet leaks ~0.9 KB per created body, so scenes reuse their bodies across trials
        and call this between trials. (Collision detection alone left differences of 1e-15 m
        in later trials; the step removes them: trials are bit-identical in any order.)
        """
        for body, pos in parking.items():
            self.place(body, pos)
        p.stepSimulation(physicsClientId=self.client)
        self._moved()
        for body, pos in parking.items():
            self.place(body, pos)

    def set_material(
        self,
        body: int,
        lateral_friction: float,
        restitution: float,
        rolling_friction: float = 0.0,
        spinning_friction: float = 0.0,
    ) -> None:
        p.changeDynamics(
            body,
            -1,
            lateralFriction=lateral_friction,
            restitution=restitution,
            rollingFriction=rolling_friction,
            spinningFriction=spinning_friction,
            physicsClientId=self.client,
        )

    def set_damping(self, body: int, linear: float, angular: float) -> None:
        p.changeDynamics(body, -1, linearDamping=linear, angularDamping=angular, physicsClientId=self.client)

    def set_velocity(self, body: int, linear, angular=(0.0, 0.0, 0.0)) -> None:
        self._moved()
        p.resetBaseVelocity(body, linear, angular, physicsClientId=self.client)

    def set_state(self, body: int, position, orientation, linear, angular) -> None:
        """Put a body in a state (pose, velocities), e.g. one `pipeline.sim.ballistic` computed."""
        self._moved()
        c = self.client
        p.resetBasePositionAndOrientation(body, position, orientation, physicsClientId=c)
        p.resetBaseVelocity(body, linear, angular, physicsClientId=c)

    def local_inertia(self, body: int) -> tuple[float, float, float]:
        """The diagonal of a body's local inertia as Bullet holds it (kg m^2)."""
        return tuple(p.getDynamicsInfo(body, -1, physicsClientId=self.client)[2])

    # ---- stepping and queries -------------------------------------------------------------
    def step_function(self, block: int = 1):
        """A zero-argument callable advancing the world `block` time steps per call (the hot
        loop's call; see `use_block`). It leaves `memo` and `velocities` as they are: the
        caller empties them after each call."""
        self.use_block(block)
        return functools.partial(p.stepSimulation, physicsClientId=self.client)

    def step(self, n: int = 1) -> None:
        self.use_block(1)
        c = self.client
        for _ in range(n):
            p.stepSimulation(physicsClientId=c)
        self._moved()

    def pose(self, body: int) -> tuple[tuple[float, float, float], tuple[float, float, float, float]]:
        """(position, quaternion xyzw) of the body's centre of mass, world frame."""
        memo = self.memo
        if memo is None:
            # The client id positionally: pybullet parses keywords ~0.7 us slower a call.
            return p.getBasePositionAndOrientation(body, self.client)
        pose = memo.get(body)
        if pose is None:
            pose = memo[body] = p.getBasePositionAndOrientation(body, self.client)
        return pose

    def position(self, body: int) -> tuple[float, float, float]:
        return self.pose(body)[0]

    def velocity(self, body: int) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """(linear m/s, angular rad/s), world frame."""
        memo = self.velocities
        if memo is None:
            return p.getBaseVelocity(body, self.client)
        v = memo.get(body)
        if v is None:
            v = memo[body] = p.getBaseVelocity(body, self.client)
        return v

    def contacts(self, a: int, b: int) -> list[Contact]:
        """Contact points between bodies a and b after the last step, separated by at most
        TOUCH_DISTANCE (Bullet also reports points up to its breaking threshold apart)."""
        pts = p.getContactPoints(a, b, physicsClientId=self.client)
        return [Contact(tuple(pt[6]), float(pt[9])) for pt in pts if pt[8] <= TOUCH_DISTANCE]

    def touching(self, a: int, b: int) -> bool:
        """Bodies a and b have a contact point separated by at most TOUCH_DISTANCE."""
        pts = p.getContactPoints(a, b, physicsClientId=self.client)
        return any(pt[8] <= TOUCH_DISTANCE for pt in pts)

    def close(self) -> None:
        if self.client is not None and p.isConnected(self.client):
            p.disconnect(self.client)
        self.client = None
