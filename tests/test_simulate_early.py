"""The sphere's early decisions against full runs to rest, on real pybullet."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.sim import Simulator, resolve_profile
from pipeline.tasks import load_task, sample_values, trial_rng
from pipeline.tasks.sphere_dropping import scene as sphere_scene

SPHERE = load_task("sphere_dropping")
G = 9.81


def _values(x, y, cont_type, scale):
    return {"xOff": x, "yOff": y, "contType": cont_type, "scalingFactor": scale, "contColor": "Red"}


@pytest.fixture(scope="module")
def sims():
    early = Simulator(SPHERE, resolve_profile("default", "sphere_dropping"))
    full = Simulator(SPHERE, resolve_profile("default", "sphere_dropping"), early_exit=False)
    yield early, full
    early.close()
    full.close()


@pytest.mark.parametrize("profile,n", [("default", 90), ("reality-gap", 45)])
def test_early_decisions_give_the_outcome_of_the_run_to_rest(profile, n):
    physics = resolve_profile(profile, "sphere_dropping")
    early, full = Simulator(SPHERE, physics), Simulator(SPHERE, physics, early_exit=False)
    try:
        ended_early_true = 0
        for k in range(n):
            rng = trial_rng(3, k)
            values = sample_values(SPHERE, rng)
            a = early.run_trial(values, rng, record=False)
            rng = trial_rng(3, k)
            sample_values(SPHERE, rng)
            b = full.run_trial(values, rng, record=False)
            assert a.outcome == b.outcome, (k, values, a.steps, b.steps)
            assert a.steps <= b.steps
            ended_early_true += a.outcome and a.steps < b.steps
        # the early True decision fires on a good share of the trials that end in a container
        assert ended_early_true >= n // 6
    finally:
        early.close()
        full.close()


def test_a_centred_drop_into_a_bowl_ends_once_it_cannot_leave(sims):
    early, full = sims
    a = early.run_trial(_values(0.0, 0.0, "Bowl", 1.0), trial_rng(1, 0))
    b = full.run_trial(_values(0.0, 0.0, "Bowl", 1.0), trial_rng(1, 0))
    assert a.outcome and b.outcome
    # the full run waits for rest (several bounces and a long roll); the early one stops when
    # the energy left cannot lift the centre to 0.9 of the rim height
    assert a.steps < 0.7 * b.steps
    # where it ended: inside the rim, its centre below 0.9 of the rim height (0.09 m)
    traj = a.trajectory
    x, y, z = traj.positions[traj.bodies.index("sphere"), -1]
    assert math.hypot(x, y) < 0.13 and z < 0.09


def test_a_sphere_on_the_rim_of_a_narrow_glass_is_not_decided_early(sims):
    # rim radius 0.062 * 0.52 = 3.2 cm < the sphere's 3.3 cm: it rests on the rim, its centre
    # 8.6 cm up, above the 7.8 cm rim, and inCont is False; no early decision fires, the run
    # goes to rest
    early, full = sims
    a = early.run_trial(_values(0.0, 0.0, "Glass", 0.52), trial_rng(2, 0), record=False)
    b = full.run_trial(_values(0.0, 0.0, "Glass", 0.52), trial_rng(2, 0))
    assert not a.outcome and not b.outcome
    assert a.steps == b.steps
    traj = b.trajectory
    assert traj.positions[traj.bodies.index("sphere"), -1, 2] > 0.15 * 0.52


def test_the_energy_bound_counts_height_speed_and_spin(sims):
    early, _ = sims
    scene, w = early.scene, early.world
    rng = np.random.default_rng(0)
    scene.reset(_values(0.0, 0.0, "Bowl", 1.0), rng)
    ceiling = 0.9 * scene._height  # 0.09 m
    z = 0.05
    margin = G * (ceiling - z)  # energy per kg left below the ceiling

    def decide(pos, v=(0.0, 0.0, 0.0), spin=(0.0, 0.0, 0.0)):
        w.place(scene.sphere, pos)
        w.set_velocity(scene.sphere, v, spin)
        return scene.early_outcome()

    assert decide((0.0, 0.0, z)) is True
    # linear speed: just below and just above the margin
    assert decide((0.0, 0.0, z), v=(math.sqrt(2 * 0.9 * margin), 0.0, 0.0)) is True
    assert decide((0.0, 0.0, z), v=(0.0, 0.0, -math.sqrt(2 * 1.1 * margin))) is None
    # spin: a solid sphere's rotational energy per kg is R^2 w^2 / 5
    r = sphere_scene.RADIUS
    assert decide((0.0, 0.0, z), spin=(math.sqrt(0.8 * margin * 5) / r, 0.0, 0.0)) is True
    assert decide((0.0, 0.0, z), spin=(0.0, math.sqrt(1.2 * margin * 5) / r, 0.0)) is None
    # at rest but above the ceiling, or outside the rim (above the table): not decided
    assert decide((0.0, 0.0, ceiling + 0.001)) is None
    rim = scene._rim_radius
    assert decide((rim + 0.001, 0.0, z)) is None
    # on the table outside the rim: decided False, as before
    assert decide((rim + 0.05, 0.0, r)) is False
