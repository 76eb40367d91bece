"""Run one trial of a task in pybullet: build the scene, release, step to rest, measure."""

from __future__ import annotations

import functools
import importlib
import math
from dataclasses import dataclass

import numpy as np

from pipeline.errors import ParamsError, SpecError
from pipeline.sim.bullet import World
from pipeline.sim.physics import PhysicsProfile
from pipeline.tasks import TaskSpec
from pipeline.trajectory import PoseSamples, Trajectory


@dataclass(frozen=True)
class TrialResult:
    """The outcome of one simulated trial."""

    # Every task variable: the sampled ones as given plus the measured ones (SI units).
    values: dict
    # The task's outcome, measured from the physics at rest.
    outcome: bool
    # Physics steps taken and the simulated time they cover (s).
    steps: int
    sim_seconds: float
    # True if the time cap was reached before rest (the outcome is then measured there).
    capped: bool
    # Poses of spec.bodies at record_hz (plus the final pose) as sampled, None if not
    # recorded; `trajectory` is the same as a Trajectory (built on first use).
    poses: PoseSamples | None
    # Multi-action scenes: the simulated time (s) at which each action ended (its outcome
    # decided; the next action is released then), in action order.
    action_end_seconds: tuple[float, ...] = ()

    @functools.cached_property
    def trajectory(self) -> Trajectory | None:
        return self.poses.to_trajectory() if self.poses is not None else None


def load_scene_module(scene: str):
    """The scene module `scene` (a spec's `scene`, e.g. "<task package>.scene"); SpecError if
    there is none."""
    try:
        return importlib.import_module(scene)
    except ModuleNotFoundError as e:
        if e.name and scene.startswith(e.name):
            raise SpecError(f"no scene module {scene!r}") from None
        raise


class Simulator:
    """One pybullet DIRECT client per process, reused across trials.

    Each trial removes the previous trial's bodies and creates new ones, so no contact cache
    carries over: a trial's outcome depends on its values, its rng and the physics alone.
    `early_exit=False` ignores the scenes' early decisions (to validate them against full runs).
    """

    def __init__(
        self, spec: TaskSpec, physics: PhysicsProfile, record_hz: float = 30.0, early_exit: bool = True
    ):
        if record_hz <= 0:
            raise ParamsError(f"record_hz must be positive, got {record_hz}")
        self.spec = spec
        self.physics = physics
        self.record_hz = record_hz
        self.early_exit = early_exit
        scene_module = load_scene_module(spec.scene)
        self.world = World(
            physics.time_step, physics.solver_iterations, physics.gravity, physics.restitution_threshold
        )
        self.scene = scene_module.Scene(self.world, physics)
        self._derive()

    def _derive(self) -> None:
        """The step counts that follow from the time step (checks, samples, cap, blocks)."""
        physics, record_hz = self.physics, self.record_hz
        dt = physics.time_step
        self._check_every = max(1, round(1.0 / (physics.check_hz * dt)))
        # Steps between samples (fractional if record_hz does not divide 1/time_step: samples
        # are then taken at the first step at or after each multiple of 1/record_hz).
        self._steps_per_sample = max(1.0, 1.0 / (record_hz * dt))
        self._cap_steps = max(1, math.ceil(physics.time_cap_s / dt - 1e-9))
        # Physics steps per stepSimulation call: the largest power of two (at most MAX_BLOCK)
        # that divides the check interval and the time cap, and, for a recorded trial, the
        # sample interval, so every check, sample and the cap fall on a call's last step, as
        # when stepping one at a time; the physics is bit for bit the same (World.use_block).
        self._block = _pow2_divisor(math.gcd(self._check_every, self._cap_steps))
        spacing = round(self._steps_per_sample)
        exact = abs(self._steps_per_sample - spacing) < 1e-9
        self._block_recorded = _pow2_divisor(math.gcd(self._block, spacing)) if exact else 1

    def set_physics(self, physics: PhysicsProfile) -> None:
        """Run the next trials in `physics` (a family's per-trial draw) without rebuilding the
        client: the engine settings (time step, solver iterations, gravity, restitution
        threshold), and the scene's materials, masses and sizes (its `set_physics`). A trial's
        outcome then depends on its values, its rng and `physics` alone, whatever ran before
        (tested: a family's trials in any chunking give the same bytes)."""
        if physics is self.physics:
            return
        setter = getattr(self.scene, "set_physics", None)
        if setter is None:
            raise SpecError(f"scene {self.spec.scene!r} cannot change physics between trials (it has no set_physics)")
        ph = physics
        self.world.set_engine(ph.time_step, ph.solver_iterations, ph.gravity, ph.restitution_threshold)
        setter(physics)
        self.physics = physics
        self._derive()

    def run_trial(
        self, values: dict, rng: np.random.Generator, record: bool = True, check: bool = True
    ) -> TrialResult:
        """Simulate one trial with the sampled `values`; `rng` draws the release perturbation only.

        `check=False` skips `check_values` (for values the task's own sampler drew)."""
        if check:
            check_values(self.spec, values)
        try:
            return self._run(values, rng, record)
        finally:
            self.world.memo = self.world.velocities = None

    def _run(self, values: dict, rng: np.random.Generator, record: bool) -> TrialResult:
        ph, w, scene = self.physics, self.world, self.scene
        early_exit = self.early_exit
        setup = scene.reset(values, rng)
        self._ends: list[int] = []
        if len(setup.bodies) != len(self.spec.bodies):
            raise SpecError(
                f"scene {self.spec.scene!r} built {len(setup.bodies)} bodies; "
                f"task {self.spec.name!r} names {len(self.spec.bodies)}: {', '.join(self.spec.bodies)}"
            )
        block = self._block_recorded if record else self._block
        step = w.step_function(block)
        velocity = w.velocity
        moving = setup.moving
        check_every, per_sample = self._check_every, self._steps_per_sample
        k_sample = 1
        next_sample = math.ceil(per_sample - 1e-9)
        settle_steps = math.ceil(setup.settle_after_s / ph.time_step)
        # checks strictly before the scene's undecided_until_s are skipped (floor: never one
        # at or after it)
        early_from = math.floor(setup.undecided_until_s / ph.time_step) if early_exit else math.inf
        speed2, spin2 = ph.rest_speed**2, ph.rest_spin**2
        need = ph.rest_checks

        # One flat tuple per sample: (x, y, z, qx, qy, qz, qw) for each body in turn.
        pose = w.pose
        bodies = setup.bodies
        samples: list[tuple] = []
        times: list[int] = []
        # The poses and velocities queried at the current step (w.memo, w.velocities, emptied
        # after each step): a sample, the check of the same step (its early decision and its
        # rest check), the final outcome and the last sample share them, the same numbers
        # pybullet would return again.
        memo: dict = {}
        velocities: dict = {}

        def sample() -> tuple:
            out: tuple = ()
            for b in bodies:
                position, orientation = pose(b)
                out += position + orientation
            return out

        w.memo, w.velocities = memo, velocities
        if record:
            times.append(0)
            samples.append(sample())

        streak = 0
        outcome: bool | None = None
        n = setup.elapsed_steps
        if n and (record or n % check_every or n % block):
            raise SpecError(
                f"scene {self.spec.scene!r} advanced a trial by {n} steps: only an unrecorded trial, "
                f"by a multiple of the check interval ({check_every} steps)"
            )
        capped = False
        # A multi-action scene (`actions` > 1) ends each action with next_action(early), which
        # releases the next one (a new Setup: rest is checked afresh) or ends the trial.
        multi = getattr(scene, "actions", 1) > 1
        while True:
            step()
            memo.clear()
            velocities.clear()
            n += block
            if record and n >= next_sample:
                times.append(n)
                samples.append(sample())
                k_sample += 1
                next_sample = math.ceil(k_sample * per_sample - 1e-9)
            if n % check_every == 0:
                early = scene.early_outcome() if n >= early_from else None
                if early is not None:
                    outcome = early
                    if multi and self._next_action(early, n):
                        outcome, streak, moving, settle_steps = None, 0, self._setup.moving, n + self._settle
                        early_from = n + self._undecided
                        continue
                    break
                if n >= settle_steps:
                    still = True
                    for b in moving:
                        (vx, vy, vz), (wx, wy, wz) = velocity(b)
                        if vx * vx + vy * vy + vz * vz > speed2 or wx * wx + wy * wy + wz * wz > spin2:
                            still = False
                            break
                    streak = streak + 1 if still else 0
                    if streak >= need:
                        if multi and self._next_action(None, n):
                            streak, moving, settle_steps = 0, self._setup.moving, n + self._settle
                            early_from = n + self._undecided
                            continue
                        break
            if n >= self._cap_steps:
                capped = True
                if multi:
                    self._next_action(False, n)
                break
        if outcome is None or multi:
            outcome = scene.final_outcome()

        poses = None
        if record:
            if times[-1] != n:
                times.append(n)
                samples.append(sample())
            poses = PoseSamples(tuple(self.spec.bodies), times, ph.time_step, samples)
        out_values = dict(values)
        out_values.update(setup.measured)
        return TrialResult(
            values=out_values,
            outcome=bool(outcome),
            steps=n,
            sim_seconds=n * ph.time_step,
            capped=capped,
            poses=poses,
            action_end_seconds=tuple(k * ph.time_step for k in self._ends),
        )

    def _next_action(self, early: bool | None, n: int) -> bool:
        """End a multi-action scene's current action at step `n`; True if it released another
        one (kept in self._setup, with its settling time and the steps before its first early
        check in self._settle and self._undecided)."""
        self._ends.append(n)
        nxt = self.scene.next_action(early)
        if nxt is None:
            return False
        self._setup = nxt
        self._settle = math.ceil(nxt.settle_after_s / self.physics.time_step)
        self._undecided = math.floor(nxt.undecided_until_s / self.physics.time_step) if self.early_exit else math.inf
        return True

    def prepare(self, trials: list[tuple[dict, np.random.Generator, bool]]) -> None:
        """Tell the scene which trials run next, in run order ((values, rng, recorded) each),
        so that it can do in one batch what it would do trial by trial (the sphere's free
        fall); results are the same bit for bit either way (tests/sim/test_ballistic.py)."""
        fn = getattr(self.scene, "prepare", None)
        if fn is not None:
            fn(trials, self._check_every)

    def order_key(self, values: dict):
        """A sort key under which a batch of trials runs fastest (the scene's `order_key`, e.g.
        the container mesh), or None if order does not matter. Outcomes never depend on it."""
        key = getattr(self.scene, "order_key", None)
        return key(values) if key is not None else None

    def close(self) -> None:
        """Disconnect the pybullet client."""
        self.world.close()

    def __enter__(self) -> "Simulator":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# The most physics steps one stepSimulation call advances (Simulator._block).
MAX_BLOCK = 8


def _pow2_divisor(n: int) -> int:
    """The largest power of two dividing n, at most MAX_BLOCK."""
    k = 1
    while k < MAX_BLOCK and n % (2 * k) == 0:
        k *= 2
    return k


def check_values(spec: TaskSpec, values: dict) -> None:
    """ParamsError unless `values` holds every sampled variable of `spec` with a valid value:
    a category of the variable, or a finite number inside its physical range."""
    for var in spec.sampled_variables:
        if var.name not in values:
            raise ParamsError(f"trial values for task {spec.name!r} lack variable {var.name!r}")
        x = values[var.name]
        if var.is_continuous:
            try:
                f = float(x)
            except (TypeError, ValueError):
                raise ParamsError(f"task {spec.name!r}, variable {var.name!r}: {x!r} is not a number") from None
            lo, hi = var.physical_range or (-math.inf, math.inf)
            if not (math.isfinite(f) and lo <= f <= hi):
                raise ParamsError(
                    f"task {spec.name!r}, variable {var.name!r}: {f} is outside its physical range [{lo}, {hi}]"
                )
        elif str(x) not in var.categories:
            raise ParamsError(
                f"task {spec.name!r}, variable {var.name!r}: {x!r} is not one of {', '.join(var.categories)}"
            )
