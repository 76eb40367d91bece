"""Real pybullet physics: scenes, outcomes, determinism, measured variables, trajectories."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pipeline.errors import ParamsError, SpecError
from pipeline.sim import PhysicsProfile, Simulator, default_profiles, resolve_profile
from pipeline.tasks.sphere_dropping import scene as sphere_scene
from pipeline.tasks import load_task, sample_values, trial_rng

CUBE = load_task("cube_stacking")
SPHERE = load_task("sphere_dropping")


@pytest.fixture(scope="module")
def cube_sim():
    sim = Simulator(CUBE, resolve_profile("default", "cube_stacking"))
    yield sim
    sim.close()


@pytest.fixture(scope="module")
def sphere_sim():
    sim = Simulator(SPHERE, resolve_profile("default", "sphere_dropping"))
    yield sim
    sim.close()


def cube_values(x, y, drop):
    return {"xOff": x, "yOff": y, "dropOff": drop, "colorUp": "Red", "colorDown": "Blue"}


def sphere_values(x, y, cont_type, scale):
    return {"xOff": x, "yOff": y, "contType": cont_type, "scalingFactor": scale, "contColor": "Red"}


def test_centred_cube_dropped_from_1cm_stacks(cube_sim):
    results = [cube_sim.run_trial(cube_values(0.0, 0.0, 0.01), trial_rng(1, k)) for k in range(20)]
    assert all(r.outcome for r in results)
    assert not any(r.capped for r in results)
    # At rest on top: the upper cube's centre one edge above the lower cube's centre.
    traj = results[0].trajectory
    up, down = traj.bodies.index("cube_up"), traj.bodies.index("cube_down")
    assert traj.positions[up, -1, 2] - traj.positions[down, -1, 2] == pytest.approx(0.05, abs=2e-3)


def test_cube_offset_4cm_never_stacks(cube_sim):
    for k in range(20):
        for x, y in ((0.04, 0.0), (0.0, -0.04), (-0.04, 0.04)):
            assert not cube_sim.run_trial(cube_values(x, y, 0.01), trial_rng(2, k), record=False).outcome


def test_cube_success_falls_with_offset_and_height(cube_sim):
    def p(x, drop, n=40):
        return np.mean([cube_sim.run_trial(cube_values(x, 0.0, drop), trial_rng(3, k), record=False).outcome
                        for k in range(n)])

    assert p(0.0, 0.01) > p(0.022, 0.01)
    assert p(0.012, 0.02) > p(0.012, 0.09)


def test_sphere_dropped_centred_into_a_large_bowl_goes_in(sphere_sim):
    for k in range(10):
        r = sphere_sim.run_trial(sphere_values(0.0, 0.0, "Bowl", 1.0), trial_rng(4, k))
        assert r.outcome and not r.capped
        # At rest on the bowl's floor, inside the rim.
        pos = r.trajectory.positions[r.trajectory.bodies.index("sphere"), -1]
        assert np.hypot(pos[0], pos[1]) < r.values["contSize"] / 2
        assert pos[2] < r.values["contHeight"]


def test_sphere_far_off_the_container_falls_on_the_table(sphere_sim):
    r = sphere_sim.run_trial(sphere_values(0.06, 0.06, "Glass", 0.4), trial_rng(5, 0))
    assert not r.outcome
    assert r.sim_seconds < 1.0  # decided early, once on the table
    assert r.trajectory.positions[0, -1, 2] < sphere_scene.RADIUS + 0.005


def test_sphere_on_a_glass_narrower_than_itself_is_not_in(sphere_sim):
    # Rim 5.0 cm < the 6.6 cm sphere: dropped centred, it ends on the rim or the table.
    for k in range(5):
        r = sphere_sim.run_trial(sphere_values(0.0, 0.0, "Glass", 0.4), trial_rng(6, k))
        assert r.values["contSize"] < 2 * sphere_scene.RADIUS
        assert not r.outcome


@pytest.mark.parametrize("spec", [CUBE, SPHERE], ids=lambda s: s.name)
def test_trial_outcome_independent_of_order_and_history(spec):
    physics = resolve_profile("default", spec.name)
    ids = [3, 17, 42, 8, 99, 23]

    def run(order):
        out = {}
        with Simulator(spec, physics) as sim:
            for k in order:
                rng = trial_rng(7, k)
                out[k] = sim.run_trial(sample_values(spec, rng), rng)
        return out

    a = run(ids)
    b = run(ids[::-1][1:] + ids[::-1][:1])
    for k in ids:
        assert a[k].outcome == b[k].outcome
        assert a[k].steps == b[k].steps
        assert a[k].values == b[k].values
        np.testing.assert_array_equal(a[k].trajectory.positions, b[k].trajectory.positions)
        np.testing.assert_array_equal(a[k].trajectory.quaternions, b[k].trajectory.quaternions)


def test_measured_size_and_height_scale_with_scaling_factor(sphere_sim):
    for cont_type in ("Glass", "Plate", "Bowl"):
        sizes, heights = [], []
        for s in (0.4, 0.7, 1.0):
            r = sphere_sim.run_trial(sphere_values(0.3, 0.3, cont_type, s), trial_rng(8, 0), record=False)
            sizes.append(r.values["contSize"])
            heights.append(r.values["contHeight"])
            assert r.values["contCurvature"] == sphere_scene.BASE_DIMENSIONS[cont_type].curvature
            assert sphere_scene.scaling_for_size(cont_type, r.values["contSize"]) == pytest.approx(s, abs=1e-9)
            assert sphere_scene.scaling_for_height(cont_type, r.values["contHeight"]) == pytest.approx(s, abs=1e-9)
        np.testing.assert_allclose(np.array(sizes) / sizes[-1], [0.4, 0.7, 1.0], rtol=1e-9)
        np.testing.assert_allclose(np.array(heights) / heights[-1], [0.4, 0.7, 1.0], rtol=1e-9)
        assert sizes[-1] == pytest.approx(sphere_scene.BASE_SIZE[cont_type])
    # Glass tall and narrow, plate wide and low, bowl in between.
    size, height = sphere_scene.BASE_SIZE, sphere_scene.BASE_HEIGHT
    assert height["Glass"] / size["Glass"] > height["Bowl"] / size["Bowl"] > height["Plate"] / size["Plate"]


def test_container_mesh_is_concave_and_closed_at_the_floor():
    verts, tris = sphere_scene.container_mesh("Bowl", 1.0)
    assert tris.max() < len(verts) and tris.min() >= 0
    prof = sphere_scene.container_profile("Bowl")
    # Height rises monotonically from the floor's centre to the rim: a concave dish.
    assert np.all(np.diff(prof[:, 1]) > 0) and prof[0, 0] == 0.0


def test_trajectory_shape_and_bodies():
    physics = resolve_profile("default", "cube_stacking")
    with Simulator(CUBE, physics, record_hz=60.0) as sim:
        r = sim.run_trial(cube_values(0.0, 0.0, 0.05), trial_rng(9, 0))
        assert r.trajectory.bodies == CUBE.bodies
        n = len(r.trajectory)
        assert r.trajectory.positions.shape == (2, n, 3) and r.trajectory.quaternions.shape == (2, n, 4)
        assert r.trajectory.t[0] == 0.0 and np.all(np.diff(r.trajectory.t) > 0)
        np.testing.assert_allclose(np.diff(r.trajectory.t)[:-1], 1 / 60.0)
        assert r.trajectory.duration == pytest.approx(r.sim_seconds)
        np.testing.assert_allclose(np.linalg.norm(r.trajectory.quaternions, axis=2), 1.0, atol=1e-6)
        # Released dropOff above the lower cube's top face (plus the tilted cube's half-height).
        assert r.trajectory.positions[1, 0, 2] >= 0.05 + 0.05 + 0.025
        assert sim.run_trial(cube_values(0.0, 0.0, 0.05), trial_rng(9, 0), record=False).trajectory is None


def test_time_cap_flags_the_trial():
    physics = resolve_profile("default", "cube_stacking").model_copy(update={"time_cap_s": 0.05})
    with Simulator(CUBE, physics) as sim:
        r = sim.run_trial(cube_values(0.0, 0.0, 0.09), trial_rng(10, 0))
    assert r.capped and r.steps == 12


def test_profiles_resolve_and_reject_unknown_names_and_keys():
    assert set(default_profiles()) == {"default", "reality-gap"}
    for name in default_profiles():
        for task in ("cube_stacking", "sphere_dropping"):
            assert isinstance(resolve_profile(name, task), PhysicsProfile)
    assert resolve_profile("reality-gap", "cube_stacking") != resolve_profile("default", "cube_stacking")
    with pytest.raises(ParamsError, match="valid profiles: default, reality-gap"):
        resolve_profile("realistic", "cube_stacking")
    with pytest.raises(ParamsError, match="no physics for task"):
        resolve_profile("default", "juggling")
    with pytest.raises(Exception, match="frictoin"):
        PhysicsProfile.model_validate({"frictoin": 0.3})
    with pytest.raises(Exception):
        PhysicsProfile.model_validate({"time_step": -1.0})


def test_unknown_scene_is_a_spec_error():
    spec = dataclasses.replace(CUBE, scene="no_such_scene")
    with pytest.raises(SpecError, match="no_such_scene"):
        Simulator(spec, resolve_profile("default", "cube_stacking"))


def test_record_rate_that_does_not_divide_the_step_rate():
    physics = resolve_profile("default", "cube_stacking")
    with Simulator(CUBE, physics, record_hz=50.0) as sim:
        r = sim.run_trial(cube_values(0.0, 0.0, 0.08), trial_rng(11, 0))
    t = r.trajectory.t
    # Samples at the first step at or after each multiple of 1/50 s.
    expected = np.ceil(np.arange(len(t) - 1) * 240 / 50 - 1e-9) / 240
    np.testing.assert_allclose(t[:-1], expected)


def test_bad_trial_values_are_rejected_before_simulating(cube_sim, sphere_sim):
    with pytest.raises(ParamsError, match="lack variable 'dropOff'"):
        cube_sim.run_trial({"xOff": 0.0, "yOff": 0.0, "colorUp": "Red", "colorDown": "Red"}, trial_rng(12, 0))
    with pytest.raises(ParamsError, match="'xOff': 0.5 is outside its physical range"):
        cube_sim.run_trial(cube_values(0.5, 0.0, 0.01), trial_rng(12, 0))
    with pytest.raises(ParamsError, match="'contType': 'Cup' is not one of Glass, Plate, Bowl"):
        sphere_sim.run_trial(sphere_values(0.0, 0.0, "Cup", 0.5), trial_rng(12, 0))
    with pytest.raises(ParamsError, match="scalingFactor"):
        sphere_sim.run_trial(sphere_values(0.0, 0.0, "Bowl", float("nan")), trial_rng(12, 0))
    with pytest.raises(SpecError, match="unknown contType 'Cup'"):
        sphere_scene.scaling_for_size("Cup", 0.1)


def test_sphere_outcome_same_whether_the_container_is_reused_or_new():
    # Consecutive trials on the same mesh reuse the container body; others create one.
    physics = resolve_profile("default", "sphere_dropping")
    values = {}
    for k in range(8):
        rng = trial_rng(13, k)
        values[k] = {**sample_values(SPHERE, rng), "contType": "Bowl", "scalingFactor": (0.5, 0.8)[k % 2]}

    def run(order):
        out = {}
        with Simulator(SPHERE, physics) as sim:
            for k in order:
                rng = trial_rng(13, k)
                sample_values(SPHERE, rng)
                out[k] = sim.run_trial(values[k], rng)
        return out

    grouped = run([0, 2, 4, 6, 1, 3, 5, 7])
    alternating = run(range(8))
    for k in range(8):
        assert grouped[k].outcome == alternating[k].outcome
        np.testing.assert_array_equal(grouped[k].trajectory.positions, alternating[k].trajectory.positions)


def test_poses_kept_for_a_step_are_forgotten_when_a_body_moves(cube_sim):
    # World.memo serves a pose asked for again at the same step; every call that moves a body
    # (or steps the world) must empty it, or a scene would read a pose from before the move.
    from pipeline.sim.bullet import p

    w, up = cube_sim.world, cube_sim.scene.up
    moves = [
        ("place", lambda: w.place(up, (1.0, 2.0, 0.5))),
        ("set_state", lambda: w.set_state(up, (3.0, 2.0, 0.5), (0.0, 0.0, 0.0, 1.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))),
        ("set_velocity", lambda: w.set_velocity(up, (0.0, 0.0, 5.0))),
        ("step", lambda: w.step()),
        ("forget_contacts", lambda: w.forget_contacts({up: (-10.0, 2.0, 1.0)})),
    ]
    try:
        w.memo = {}
        for name, move in moves:
            w.pose(up)
            w.velocities = {}
            w.velocity(up)
            assert w.memo and w.velocities, name
            move()
            assert not w.memo and not w.velocities, name
            assert w.pose(up) == p.getBasePositionAndOrientation(up, w.client), name
            assert w.position(up) == p.getBasePositionAndOrientation(up, w.client)[0], name
            assert w.velocity(up) == p.getBaseVelocity(up, w.client), name
    finally:
        w.memo = w.velocities = None
