"""Several physics steps per stepSimulation call: the same trials bit for bit, on real pybullet."""

from __future__ import annotations

import io

import pytest

from pipeline.recording.writer import TrialWriter
from pipeline.sim import Simulator, resolve_profile
from pipeline.sim import simulator as simulator_module
from pipeline.sim.bullet import World
from pipeline.tasks import load_task, sample_values, trial_rng


def _trials(task: str, n: int, record: bool, max_block: int | None = None, record_hz: float = 30.0):
    """(block used, [(values, outcome, steps, capped, action ends, poses)]) of n sampled trials."""
    spec = load_task(task)
    old = simulator_module.MAX_BLOCK
    if max_block is not None:
        simulator_module.MAX_BLOCK = max_block
    try:
        sim = Simulator(spec, resolve_profile("default", task), record_hz=record_hz)
    finally:
        simulator_module.MAX_BLOCK = old
    out = []
    try:
        for k in range(n):
            rng = trial_rng(11, k)
            r = sim.run_trial(sample_values(spec, rng), rng, record=record)
            poses = (r.poses.steps, r.poses.samples) if r.poses is not None else None
            out.append((r.values, r.outcome, r.steps, r.capped, r.action_end_seconds, poses))
        return (sim._block_recorded if record else sim._block), out
    finally:
        sim.close()


@pytest.mark.parametrize("task,n", [("cube_stacking", 40), ("sphere_dropping", 30), ("cube_tower", 15)])
@pytest.mark.parametrize("record", [True, False])
def test_blocks_of_steps_give_the_trials_of_single_steps(task, n, record):
    block, blocked = _trials(task, n, record)
    one, single = _trials(task, n, record, max_block=1)
    # the defaults (240 Hz, checks at 60 Hz, samples at 30 Hz, a 4 s cap) allow 4 a call
    assert (block, one) == (4, 1)
    assert blocked == single
    # the trials did something: several steps, and both outcomes among them
    assert all(t[2] > 8 for t in blocked)
    if task != "cube_tower":
        assert len({t[1] for t in blocked}) == 2


def test_a_sample_rate_off_the_block_grid_steps_one_at_a_time():
    # 240 / 70 Hz is not a whole number of steps: samples fall between checks, so a recorded
    # trial steps singly (an unrecorded one still in blocks of 4), with the same results
    block, blocked = _trials("cube_stacking", 12, True, record_hz=70.0)
    assert block == 1
    assert _trials("cube_stacking", 12, False, record_hz=70.0)[0] == 4
    # 48 Hz: 5 steps between samples, no power of two divides it
    block48, got = _trials("cube_stacking", 12, True, record_hz=48.0)
    assert block48 == 1
    assert got == _trials("cube_stacking", 12, True, max_block=1, record_hz=48.0)[1]


def test_pow2_divisor():
    f = simulator_module._pow2_divisor
    assert [f(n) for n in (1, 2, 3, 4, 6, 8, 12, 16, 960, 962)] == [1, 2, 1, 4, 2, 8, 4, 8, 8, 2]


def test_world_steps_per_call_and_back():
    w = World(1 / 240, 50)
    try:
        body = w.add_body(w.box_shape((0.025, 0.025, 0.025)), 1.0, (0.0, 0.0, 1.0))
        step4 = w.step_function(4)
        step4()
        z4 = w.position(body)[2]
        w.place(body, (0.0, 0.0, 1.0))
        w.step(4)  # single steps again, four of them
        assert w.position(body)[2] == z4
        # free fall for 4 steps of 1/240 s (semi-implicit Euler): not 1 step's fall
        dt = 1 / 240
        assert 1.0 - z4 == pytest.approx(9.81 * dt * dt * (1 + 2 + 3 + 4), rel=0.05)
        with pytest.raises(ValueError, match="power of 2"):
            w.use_block(3)
    finally:
        w.close()


def test_writer_reads_pose_samples_as_their_trajectory():
    spec = load_task("cube_stacking")
    sim = Simulator(spec, resolve_profile("default", "cube_stacking"))
    try:
        results = []
        for k in range(6):
            rng = trial_rng(5, k)
            results.append(sim.run_trial(sample_values(spec, rng), rng))
    finally:
        sim.close()

    def file_bytes(use_poses: bool) -> bytes:
        buf = io.BytesIO()
        w = TrialWriter(buf, spec, {"params": {}})
        for k, r in enumerate(results):
            trial = {"trial_id": f"t{k}", "task": spec.name, "onTop": bool(r.outcome)}
            w.write_trial(trial, r.poses if use_poses else r.trajectory)
        w.finish()
        return buf.getvalue()

    assert file_bytes(True) == file_bytes(False)
    # the Trajectory built from the samples holds the sampled numbers, body by body
    r = results[0]
    traj, flat = r.trajectory, r.poses.samples
    assert traj.positions[1, 2].tolist() == list(flat[2][7:10])
    assert traj.quaternions[0, -1].tolist() == list(flat[-1][3:7])
    assert traj.t[-1] == r.poses.steps[-1] * r.poses.dt
