"""The sphere's early decisions against full runs to rest, on real pybullet."""

from __future__ import annotations

import dataclasses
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


def assert_same_trials(one: Simulator, other: Simulator, spec, seed: int, n: int) -> None:
    """Trials 0..n-1 of `seed` give the same outcome, steps, cap and poses on both simulators."""
    for k in range(n):
        rng = trial_rng(seed, k)
        values = sample_values(spec, rng)
        a = one.run_trial(values, rng)
        rng = trial_rng(seed, k)
        sample_values(spec, rng)
        b = other.run_trial(values, rng)
        assert (a.outcome, a.steps, a.capped) == (b.outcome, b.steps, b.capped), (k, values)
        assert a.poses.samples == b.poses.samples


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
    # 0.9 * 0.10 + R * 0.4819 - 0.001 m: the bowl's top wall segment runs from r = 0.1083 m,
    # z = 0.0606 m to the rim (0.13 m, 0.10 m), its normal's upward part 0.0217 / 0.0450
    ceiling = scene._ceiling
    assert ceiling == pytest.approx(0.09 + 0.033 * 0.4819 - 0.001, abs=1e-4)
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


def test_the_ceiling_counts_the_steepest_wall_above_nine_tenths_of_the_rim():
    # Hand-worked from the base profiles: Plate wall (0.06, 0.006) -> (0.10, 0.022):
    # 0.04 / hypot(0.04, 0.016) = 0.9285; Glass wall (0.052, 0.01) -> (0.062, 0.15):
    # 0.01 / hypot(0.01, 0.14) = 0.0712.
    assert sphere_scene.wall_lift("Plate") == pytest.approx(0.92848, abs=1e-5)
    assert sphere_scene.wall_lift("Glass") == pytest.approx(0.071247, abs=1e-5)
    assert sphere_scene.early_ceiling("Plate", 0.022) == pytest.approx(0.0198 + 0.033 * 0.92848 - 0.001, abs=1e-6)
    # only segments reaching above `top` count: a steep step low down, then a gentle slope
    prof = np.array([[0.0, 0.0], [0.01, 0.0], [0.011, 0.05], [0.1, 0.06]])
    gentle = 0.089 / math.hypot(0.089, 0.01)
    assert sphere_scene.lift_of(prof, 0.054) == pytest.approx(gentle)
    assert sphere_scene.lift_of(prof, 0.04) == pytest.approx(0.001 / math.hypot(0.001, 0.05))
    # the ceiling is always below the height the centre needs to pass over the rim
    for t, d in sphere_scene.BASE_DIMENSIONS.items():
        for s in (0.4, 1.0):
            h = d.height * s
            assert sphere_scene.early_ceiling(t, h) < h + sphere_scene.RADIUS - sphere_scene.PENETRATION


def test_a_sphere_rolling_on_a_plate_is_decided_once_it_cannot_climb_the_rim(sims):
    # The plate's rim (2.2 cm) is below a resting sphere's centre (3.9 cm): only the wall's
    # slope bounds it. A drop off the axis lands on the floor and rolls; the full run waits for
    # the roll to stop, the early one ends once the energy left cannot lift the centre to the
    # ceiling (4.94 cm).
    early, full = sims
    a = early.run_trial(_values(0.03, -0.02, "Plate", 1.0), trial_rng(4, 0))
    b = full.run_trial(_values(0.03, -0.02, "Plate", 1.0), trial_rng(4, 0), record=False)
    assert a.outcome and b.outcome
    # (164 against 208 steps: before the 48 steps of the rest check's streak began)
    assert a.steps + 40 <= b.steps
    traj = a.trajectory
    x, y, z = traj.positions[traj.bodies.index("sphere"), -1]
    assert math.hypot(x, y) < 0.10 and z < 0.0494
    # on the plate's floor with a little speed: decided; with enough to climb the rim: not
    scene, w = early.scene, early.world
    scene.reset(_values(0.0, 0.0, "Plate", 1.0), np.random.default_rng(0))
    rest = 0.006 + sphere_scene.RADIUS
    margin = G * (scene._ceiling - rest)
    # rolling without slipping: v^2/2 + R^2 w^2 / 5 with w = v / R is 0.7 v^2
    for share, want in ((0.9, True), (1.1, None)):
        v = math.sqrt(share * margin / 0.7)
        w.place(scene.sphere, (0.0, 0.0, rest))
        w.set_velocity(scene.sphere, (v, 0.0, 0.0), (0.0, v / sphere_scene.RADIUS, 0.0))
        assert scene.early_outcome() is want, share


@pytest.mark.parametrize("task,share", [("sphere_dropping", 0.7), ("cube_stacking", 0.9)])
def test_skipping_the_checks_during_the_fall_changes_nothing(task, share):
    # The scene promises early_outcome() would answer None until its released body can first
    # touch something (Setup.undecided_until_s); the simulator skips those checks.
    spec = load_task(task)
    physics = resolve_profile("default", task)
    skip, ask = Simulator(spec, physics), Simulator(spec, physics)
    asked = []
    reset, early_outcome = ask.scene.reset, ask.scene.early_outcome

    def reset_asking_from_the_start(values, rng):
        setup = reset(values, rng)
        assert 0 <= setup.undecided_until_s <= setup.settle_after_s
        return dataclasses.replace(setup, undecided_until_s=0.0)

    def spy():
        asked.append(early_outcome())
        return asked[-1]

    ask.scene.reset, ask.scene.early_outcome = reset_asking_from_the_start, spy
    calls = {"skip": 0}
    skip_early = skip.scene.early_outcome

    def counted():
        calls["skip"] += 1
        return skip_early()

    skip.scene.early_outcome = counted
    try:
        assert_same_trials(skip, ask, spec, seed=9, n=60)
        # the skip is real (sphere: about 16 of ~34 checks a trial are the fall's)
        assert calls["skip"] < share * len(asked)
    finally:
        skip.close()
        ask.close()


def test_a_released_cube_is_untouched_until_its_lowest_possible_point_reaches_the_top():
    from pipeline.tasks.cube_stacking import scene as cube_scene

    # drop 5 cm, half edge 2.5 cm: the centre starts >= 7.5 cm above the lower cube's top and
    # a corner can lie 2.5 * sqrt(3) = 4.33 cm below it: 3.17 cm of free fall, 0.0804 s
    assert cube_scene._untouched_s(0.05, 9.81) == pytest.approx(math.sqrt(2 * 0.0316987 / 9.81), abs=1e-6)
    assert cube_scene._untouched_s(0.05, 9.81) == pytest.approx(0.08039, abs=1e-4)
    # a drop below 1.83 cm: a tilted cube may touch at once
    assert cube_scene._untouched_s(0.015, 9.81) == 0.0


def test_a_check_asks_pybullet_for_a_velocity_once(monkeypatch):
    # The sphere's energy bound and the rest check of the same step want the same velocity:
    # World.velocities keeps it for that check only. Against a simulator asking pybullet each
    # time: the same trials, fewer queries.
    from pipeline.sim import bullet

    physics = resolve_profile("default", "sphere_dropping")
    memo, plain = Simulator(SPHERE, physics), Simulator(SPHERE, physics)
    plain.world.velocity = lambda body: bullet.p.getBaseVelocity(body, plain.world.client)
    calls = {memo.world.client: 0, plain.world.client: 0}
    real = bullet.p.getBaseVelocity

    def counting(body, client):
        calls[client] += 1
        return real(body, client)

    monkeypatch.setattr(bullet.p, "getBaseVelocity", counting)
    try:
        assert_same_trials(memo, plain, SPHERE, seed=12, n=60)
        assert calls[memo.world.client] < 0.9 * calls[plain.world.client]  # 1155 against 1427
        assert memo.world.velocities is None  # nothing kept after a trial
    finally:
        memo.close()
        plain.close()
