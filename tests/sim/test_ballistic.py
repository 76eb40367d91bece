"""The free fall computed in numpy (pipeline/sim/ballistic.py) is pybullet's, bit for bit, and
the sphere scene's prepared trials (Scene.prepare) end exactly as trials stepped from release."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.sim import Simulator, resolve_profile
from pipeline.sim.ballistic import BodyState, free_fall, reported_orientation
from pipeline.sim.bullet import World
from pipeline.tasks import load_task, sample_values, trial_rng
from pipeline.tasks.sphere_dropping import scene as sphere_scene

DT = 1.0 / 240.0
MASS, RADIUS, DAMPING = 0.058, 0.033, 0.04


@pytest.fixture(scope="module")
def world():
    w = World(DT, 50, 9.81)
    body = w.add_body(w.sphere_shape(RADIUS), MASS, (0.0, 0.0, 5.0))
    w.set_damping(body, DAMPING, DAMPING)
    w.never_sleep(body)
    yield w, body
    w.close()


def _releases(n: int, seed: int) -> tuple[BodyState, np.ndarray]:
    rng = np.random.default_rng(seed)
    position = np.column_stack([rng.uniform(-0.06, 0.06, (n, 2)), rng.uniform(2.0, 3.0, n)])
    linear = np.column_stack([rng.normal(0, 0.05, (n, 2)), rng.normal(0, 0.2, n)])
    angular = rng.normal(0, 2.0, (n, 3))
    angular[:10] *= 1e-4  # below 0.001 rad/s: the integrator's Taylor branch
    angular[10:15] = 0.0  # no spin at all
    angular[15:20] *= 150.0  # above Bullet's angular motion threshold (clamped)
    q = rng.normal(size=(n, 4))
    q[:20] = (0.0, 0.0, 0.0, 1.0)
    orientation = q / np.linalg.norm(q, axis=1, keepdims=True)
    # an orientation as pybullet holds it (read back from its basis)
    orientation[20:] = reported_orientation(orientation[20:])
    return BodyState(position, orientation, linear, angular), rng.integers(1, 70, n)


def test_free_fall_is_pybullets_stepping_bit_for_bit(world):
    w, body = world
    start, steps = _releases(200, seed=3)
    end = free_fall(start, steps, time_step=DT, gravity=9.81, inv_mass=1.0 / MASS,
                    inertia=w.local_inertia(body), linear_damping=DAMPING, angular_damping=DAMPING)
    shown = reported_orientation(end.orientation)
    for i in range(len(steps)):
        w.set_state(body, start.position[i].tolist(), start.orientation[i].tolist(),
                    start.linear[i].tolist(), start.angular[i].tolist())
        w.step(int(steps[i]))
        position, orientation = w.pose(body)
        linear, angular = w.velocity(body)
        assert position == tuple(end.position[i]), i
        assert orientation == tuple(shown[i]), i
        assert linear == tuple(end.linear[i]), i
        assert angular == tuple(end.angular[i]), i
        # set from the computed state, pybullet holds the same pose (its basis from the quaternion)
        w.set_state(body, end.position[i].tolist(), end.orientation[i].tolist(),
                    end.linear[i].tolist(), end.angular[i].tolist())
        assert w.pose(body) == (position, orientation), i


def test_free_fall_zero_steps_and_damping_matter(world):
    w, body = world
    start, steps = _releases(30, seed=4)
    kw = dict(time_step=DT, gravity=9.81, inv_mass=1.0 / MASS, inertia=w.local_inertia(body))
    same = free_fall(start, np.zeros(30, dtype=int), linear_damping=DAMPING, angular_damping=DAMPING, **kw)
    assert np.array_equal(same.position, start.position) and np.array_equal(same.angular, start.angular)
    undamped = free_fall(start, steps, linear_damping=0.0, angular_damping=0.0, **kw)
    damped = free_fall(start, steps, linear_damping=DAMPING, angular_damping=DAMPING, **kw)
    assert not np.array_equal(undamped.linear, damped.linear)
    # 20 steps of free fall from rest: dz = -g dt^2 * 20 * 21 / 2 undamped (semi-implicit Euler)
    rest = BodyState(np.array([[0.0, 0.0, 1.0]]), np.array([[0.0, 0.0, 0.0, 1.0]]), np.zeros((1, 3)), np.zeros((1, 3)))
    fallen = free_fall(rest, np.array([20]), linear_damping=0.0, angular_damping=0.0, **kw)
    assert fallen.position[0, 2] == pytest.approx(1.0 - 9.81 * DT * DT * 210, abs=1e-12)
    assert fallen.linear[0, 2] == pytest.approx(-9.81 * DT * 20, abs=1e-12)


def test_free_fall_steps_hand_worked():
    spec = load_task("sphere_dropping")
    ph = resolve_profile("default", spec.name)
    w = World(ph.time_step, ph.solver_iterations, ph.gravity)
    try:
        scene = sphere_scene.Scene(w, ph)
        # room = 0.4 - 0.1 - 0.1 = 0.2 m; g dt^2 / 2 = 8.515625e-05 m: k (k + 1) <= 2348.6 -> 47
        assert scene.free_fall_steps(0.1, 1) == 47
        assert scene.free_fall_steps(0.1, 4) == 44
        assert scene.free_fall_steps(0.1, 8) == 40
        # no room above a rim within the clearance of the release height
        assert scene.free_fall_steps(sphere_scene.DROP_HEIGHT - sphere_scene.FREE_FALL_CLEARANCE, 4) == 0
        # the k found is the largest: k + 1 steps would fall too far
        k = scene.free_fall_steps(0.05, 1)
        per = ph.gravity * ph.time_step**2 / 2
        room = sphere_scene.DROP_HEIGHT - 0.05 - sphere_scene.FREE_FALL_CLEARANCE
        assert per * k * (k + 1) <= room < per * (k + 1) * (k + 2)
    finally:
        w.close()


def _trials(spec, n: int, seed: int = 0):
    out = []
    for k in range(n):
        rng = trial_rng(seed, k)
        out.append((k, rng, sample_values(spec, rng)))
    return out


@pytest.mark.parametrize("profile", ["default", "reality-gap"])
def test_prepared_trials_end_as_stepped_ones(profile):
    spec = load_task("sphere_dropping")
    ph = resolve_profile(profile, spec.name)
    n = 300
    recorded = {k for k in range(n) if k % 7 == 0}

    def run(prepare: bool):
        with Simulator(spec, ph) as sim:
            trials = _trials(spec, n)
            trials.sort(key=lambda t: sim.order_key(t[2]))
            if prepare:
                sim.prepare([(v, r, k in recorded) for k, r, v in trials])
                # the fall really is skipped for the unrecorded trials
                skipped = [sim.scene._prepared[id(r)][3] for k, r, v in trials]
                assert all((s is None) == (k in recorded) for (k, _, _), s in zip(trials, skipped))
            return {k: sim.run_trial(v, r, record=k in recorded, check=False) for k, r, v in trials}

    plain, prepared = run(False), run(True)
    assert sum(not r.outcome for r in plain.values()) > 30  # both outcomes occur
    for k in range(n):
        a, b = plain[k], prepared[k]
        assert (a.outcome, a.steps, a.capped, a.values) == (b.outcome, b.steps, b.capped, b.values), k
        if k in recorded:
            assert a.poses.steps == b.poses.steps and a.poses.samples == b.poses.samples, k
        else:
            assert a.poses is None and b.poses is None


def test_prepare_keeps_each_trials_draws():
    spec = load_task("sphere_dropping")
    ph = resolve_profile("default", spec.name)
    trials = _trials(spec, 40, seed=5)
    with Simulator(spec, ph) as sim:
        plain = [sim.run_trial(v, r, record=False, check=False) for _, r, v in _trials(spec, 40, seed=5)]
        batch = [(v, r, False) for _, r, v in trials]
        sim.prepare(batch)
        sim.prepare(batch)  # prepared twice: the draws of the first time are kept
        out = []
        for i, (_, r, v) in enumerate(trials):
            # every other trial reset with a copy of its values: its draws, stepped from release
            out.append(sim.run_trial(dict(v) if i % 2 else v, r, record=False, check=False))
        assert not sim.scene._prepared
    assert [(r.outcome, r.steps) for r in out] == [(r.outcome, r.steps) for r in plain]


def test_simulator_refuses_elapsed_steps_off_the_check_grid():
    spec = load_task("sphere_dropping")
    ph = resolve_profile("default", spec.name)
    with Simulator(spec, ph) as sim:
        (_, r, v), = _trials(spec, 1)
        sim.prepare([(v, r, False)])
        k, *state = sim.scene._prepared[id(r)][3]
        sim.scene._prepared[id(r)] = (*sim.scene._prepared[id(r)][:3], (k + 1, *state))
        with pytest.raises(Exception, match="multiple of the check interval"):
            sim.run_trial(v, r, record=False, check=False)
    assert math.isfinite(k) and k % 4 == 0
