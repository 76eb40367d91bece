"""A chunk's random streams built together are numpy's own, draw for draw: the trial streams
(`trial_rngs` against `trial_rng`), the keep decisions (`first_randoms`, `_records_for`
against `_records`), the sampler against `rng.uniform`/`rng.integers`, and whole chunks
byte for byte against the definition (one SeedSequence per trial), with 1 and 2 workers."""

from __future__ import annotations

import io
import pickle

import numpy as np
import pytest

from pipeline import schema
from pipeline.cli.simulate import provenance
from pipeline.recording.writer import TrialWriter
from pipeline.sim import Simulator
from pipeline.simulate import _records, _records_for, make_plan, run_metadata_for, run_simulation, simulate_chunk
from pipeline.tasks import (first_randoms, load_task, parse_task, sample_values, sampler, spawned_seed_state,
                            trial_rng, trial_rngs)

# Seeds of one to seven 32-bit words: up to 4 words the run entropy is padded to the pool
# size, beyond it the extra words are mixed in after the pool's own mixing.
SEEDS = [0, 1, 7, 2**32 - 1, 2**32, 2**40 + 7, 2**64 - 1, 2**96 + 5, 2**128 - 1, 2**128, 2**200 + 12345]
# Trial numbers of one and two words, at the edges.
KS = [0, 1, 2, 3, 41, 999, 10_000, 2**31, 2**32 - 1, 2**32, 2**32 + 1, 2**33 + 17, 2**63, 2**64 - 1]


def _state(seed: int, key: tuple[int, ...]) -> np.ndarray:
    return np.random.SeedSequence(seed, spawn_key=key).generate_state(4, np.uint64)


@pytest.mark.parametrize("tail", [(), (1,), (2**33 + 5, 0)])
def test_seed_states_are_seedsequences_for_every_seed_and_key(tail):
    for seed in SEEDS:
        got = spawned_seed_state(seed, KS, tail)
        assert got.dtype == np.uint64 and got.shape == (len(KS), 4)
        np.testing.assert_array_equal(got, [_state(seed, (k, *tail)) for k in KS], err_msg=f"seed {seed}")
        # a range crossing 2**32: one-word and two-word keys in one call, in order
        edge = range(2**32 - 3, 2**32 + 3)
        np.testing.assert_array_equal(spawned_seed_state(seed, edge, tail), [_state(seed, (k, *tail)) for k in edge])
    # many consecutive trials of one seed (a chunk), and keys beyond one uint64 word
    np.testing.assert_array_equal(spawned_seed_state(3, range(5000, 8000)), [_state(3, (k,)) for k in range(5000, 8000)])
    np.testing.assert_array_equal(spawned_seed_state(3, [2**64, 2**70 + 1]), [_state(3, (2**64,)), _state(3, (2**70 + 1,))])
    assert spawned_seed_state(3, range(4, 4)).shape == (0, 4)
    with pytest.raises(ValueError):
        spawned_seed_state(3, [1, -1])


def test_trial_rngs_are_trial_rng_draw_for_draw():
    for seed in (0, 2**32, 2**128 + 1):
        ks = [0, 5, 2**32 + 9, 2**63 + 1]
        for fast, k in zip(trial_rngs(seed, ks), ks):
            ref = trial_rng(seed, k)
            assert fast.bit_generator.state == ref.bit_generator.state
            # doubles, a buffered 32-bit draw, normals (the scenes' release perturbation), 64-bit ints
            for draw in (lambda g: g.random(7), lambda g: g.integers(3, size=3), lambda g: g.standard_normal(5),
                         lambda g: g.integers(2**62, size=2), lambda g: g.uniform(-1, 1)):
                np.testing.assert_array_equal(draw(fast), draw(ref))
            assert fast.bit_generator.state == ref.bit_generator.state
    fast = trial_rngs(0, range(1000, 3000))
    assert [g.random() for g in fast] == [trial_rng(0, k).random() for k in range(1000, 3000)]


def test_a_fast_stream_seed_seq_behaves_as_the_seedsequence():
    fast, ref = trial_rngs(11, [42])[0], trial_rng(11, 42)
    seq = fast.bit_generator.seed_seq
    # PCG64 seeded itself from the state computed for the chunk: no SeedSequence was built
    assert object.__getattribute__(seq, "_real") is None
    assert (seq.entropy, seq.spawn_key, seq.pool_size) == (11, (42,), 4)
    assert np.array_equal(seq.generate_state(8), ref.bit_generator.seed_seq.generate_state(8))
    # spawning goes on from the same counter as the SeedSequence's
    assert [g.random() for g in fast.spawn(3)] == [g.random() for g in ref.spawn(3)]
    assert [g.random() for g in fast.spawn(2)] == [g.random() for g in ref.spawn(2)]
    fast.random(3), ref.random(3)
    again = pickle.loads(pickle.dumps(fast))
    assert again.random(4).tolist() == ref.random(4).tolist()
    assert [g.random() for g in again.spawn(1)] == [g.random() for g in ref.spawn(1)]


@pytest.mark.parametrize("tail", [(1,), (), (7, 2**40)])
def test_first_randoms_are_each_streams_first_double(tail):
    for seed in (0, 3, 2**40 + 7, 2**130 + 1):
        ks = list(range(400)) + [2**32, 2**50 + 3, 2**64 - 1]
        want = [np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(k, *tail))).random() for k in ks]
        assert first_randoms(seed, ks, tail) == want


@pytest.mark.parametrize("mode,fraction", [("failures", 0.02), ("fraction", 0.5), ("failures", 0.0),
                                           ("fraction", 0.9), ("fraction", 1.0), ("all", 0.3), ("none", 0.3)])
def test_keep_decisions_are_the_per_trial_definition(mode, fraction):
    for seed, start in ((0, 0), (2**40 + 7, 2**32 - 1000)):
        plan = make_plan("sphere_dropping", start + 3000, seed=seed, chunk_size=3000, trajectories=mode,
                         trajectory_fraction=fraction)
        ks = plan.chunk_trials(plan.n_chunks - 1)
        got = _records_for(plan, ks)
        assert got == [_records(plan, k) for k in ks]
        if mode in ("failures", "fraction") and 0 < fraction < 1:
            assert 0 < sum(got) < len(ks)


def _reference_values(spec, rng) -> dict:
    """The sampling definition: numpy's uniform and integers, in spec order."""
    out = {}
    for v in spec.sampled_variables:
        if "uniform" in v.sample:
            out[v.name] = float(rng.uniform(*v.sample["uniform"]))
        else:
            out[v.name] = str(v.sample["choice"][int(rng.integers(len(v.sample["choice"])))])
    return out


MIXED = parse_task({
    "name": "mixed", "scene": "none", "bodies": ["a"], "outcome": {"name": "ok"},
    "variables": [
        {"name": "a", "kind": "continuous", "sample": {"uniform": [0, 3]}},  # integer bounds
        {"name": "b", "kind": "categorical", "categories": ["x", "y", "z"], "sample": {"choice": ["x", "y", "z"]}},
        # a second choice takes the upper half of the first one's 64-bit draw (numpy's buffer)
        {"name": "c", "kind": "categorical", "categories": ["p", "q"], "sample": {"choice": ["p", "q"]}},
        {"name": "d", "kind": "continuous", "sample": {"uniform": [-1e-3, 2.5e7]}},
        {"name": "e", "kind": "continuous", "sample": {"measured": "elsewhere"}},
    ],
})


@pytest.mark.parametrize("task", ["sphere_dropping", "cube_stacking", "cube_tower", "mixed"])
def test_sampler_draws_numpys_values_and_leaves_the_same_state(task):
    spec = MIXED if task == "mixed" else load_task(task)
    draw = sampler(spec)
    for k in range(3000):
        rng, ref = trial_rng(9, k), trial_rng(9, k)
        want = _reference_values(spec, ref)
        got = draw(rng) if k % 2 else sample_values(spec, rng)
        assert got == want and list(got) == list(want)
        assert all(type(got[n]) is type(want[n]) for n in want)
        assert rng.bit_generator.state == ref.bit_generator.state


def _message(plan, spec, k, res) -> dict:
    """The trial message's definition, field by field in order."""
    msg = {"trial_id": plan.trial_id(k), "task": spec.name, "source": "sim", "robot": None, "operator": None,
           "seed": plan.seed, "profile": plan.profile, "timestamp": None, "notes": None,
           "steps": int(res.steps), "sim_seconds": float(res.sim_seconds), "capped": bool(res.capped)}
    for v in spec.variables:
        x = res.values[v.name]
        msg[v.name] = None if x is None else float(x) if v.is_continuous else str(x)
    msg[spec.outcome.name] = bool(res.outcome)
    return msg


def _reference_chunk(plan, index: int, prov) -> bytes:
    """A chunk by the definition: trial k's own SeedSequence streams, one at a time."""
    spec, ks = plan.spec, plan.chunk_trials(index)
    with Simulator(spec, plan.physics, record_hz=plan.record_hz) as sim:
        draws = {}
        for k in ks:
            rng = trial_rng(plan.seed, k)
            draws[k] = (rng, _reference_values(spec, rng))
        order = sorted(ks, key=lambda k: (sim.order_key(draws[k][1]) or 0))
        results = {}
        for k in order:
            rng, values = draws[k]
            keep_rng = np.random.default_rng(np.random.SeedSequence(plan.seed, spawn_key=(k, 1)))
            record = plan.trajectories == "all" or (
                plan.trajectories != "none" and (plan.trajectory_fraction >= 1 or keep_rng.random() < plan.trajectory_fraction))
            res = sim.run_trial(values, rng, record=record)
            failed = bool(res.outcome) not in spec.outcome.goal
            results[k] = (res, record and (plan.trajectories != "failures" or failed))
    buf = io.BytesIO()
    writer = TrialWriter(buf, spec, run_metadata_for(plan, prov))
    for k in ks:
        res, keep = results[k]
        writer.write_trial(_message(plan, spec, k, res), res.poses if keep else None)
    writer.add_metadata(schema.CHUNK_METADATA, {
        "index": index, "first_trial": ks.start, "trials": len(ks),
        "first_trial_id": plan.trial_id(ks.start), "last_trial_id": plan.trial_id(ks.stop - 1)})
    writer.finish()
    return buf.getvalue()


@pytest.mark.parametrize("task,trials,chunk,mode,fraction,seed", [
    ("sphere_dropping", 60, 30, "failures", 0.5, 2**40 + 7),
    ("sphere_dropping", 40, 40, "fraction", 0.3, 0),
    ("cube_stacking", 30, 30, "failures", 1.0, 4),
    ("cube_tower", 12, 12, "all", 1.0, 1),
])
def test_a_chunk_is_byte_for_byte_the_definition(task, trials, chunk, mode, fraction, seed):
    plan = make_plan(task, trials, seed=seed, chunk_size=chunk, trajectories=mode, trajectory_fraction=fraction)
    prov = provenance()
    for index in range(plan.n_chunks):
        got = simulate_chunk(plan, index, prov)
        assert got.data == _reference_chunk(plan, index, prov), f"{task} chunk {index}"


def test_chunk_bytes_are_the_same_with_one_and_two_workers(tmp_path):
    plan = make_plan("sphere_dropping", 90, seed=5, chunk_size=30, trajectories="fraction", trajectory_fraction=0.4)
    prov = provenance()
    for workers in (1, 2):
        run_simulation(plan, tmp_path / str(workers), prov, workers=workers)
    one = {p.name: p.read_bytes() for p in (tmp_path / "1").glob(schema.CHUNK_GLOB)}
    two = {p.name: p.read_bytes() for p in (tmp_path / "2").glob(schema.CHUNK_GLOB)}
    assert len(one) == 3 and one == two
