"""The simulate stage's per-trial work outside the physics: this code against the previous one.

    python benchmarks/simulate_overhead.py [--task sphere_dropping] [--trials 10000]
        [--rounds 5] [--physics-rounds 1]

One chunk of `--trials` trials (default: 10,000 spheres, one chunk of the paper run, the
params defaults: trajectories of 2 % of the failures) is simulated once by the stage's chunk
function with real physics, keeping every trial's result. Then, in alternating rounds on the
same chunk, both chunk functions run with the physics replaced by a replay of those results
(`run_trial` returns what pybullet returned for the same values), so what is timed is all
the rest, CPU time of this process:

  this code: `pipeline.simulate.simulate_chunk`: the chunk's SeedSequence states computed
             together and a PCG64 built from each, the keep decisions likewise, sampling and
             trial messages with the spec read once;
  previous:  the chunk function as it was (`previous_chunk` below): per trial
             `np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(k,)))`, another
             SeedSequence for the keep decision, `rng.uniform` sampling, the message built
             from the spec.

Both MCAP files must be byte-identical to the physics run's chunk (checked every round). The
best round of each side is compared; the parts of this code's overhead (streams and
sampling, messages, MCAP writing) are timed alone (best of as many rounds). `--physics-rounds` rounds of the whole
chunk with real physics, both sides alternating, give the stage's CPU per trial. Ends with
one JSON line.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import pipeline.simulate.chunk as simulate  # noqa: E402 - the worker's simulator lives there
from benchmarks.simulate import PAPER, plan_for  # noqa: E402
from pipeline import schema  # noqa: E402
from pipeline.cli.simulate import provenance  # noqa: E402
from pipeline.errors import RecordingError  # noqa: E402
from pipeline.recording.writer import TrialWriter  # noqa: E402
from pipeline.sim import Simulator  # noqa: E402
from pipeline.simulate import ChunkResult, _records, _records_for, message_maker, run_metadata_for  # noqa: E402
from pipeline.tasks import sampler, trial_rng, trial_rngs  # noqa: E402


class Recorder:
    """The real simulator, keeping each trial's result by its values and record flag."""

    def __init__(self, sim: Simulator):
        self.sim, self.results = sim, {}

    def order_key(self, values: dict):
        return self.sim.order_key(values)

    def prepare(self, trials) -> None:
        self.sim.prepare(trials)

    def run_trial(self, values: dict, rng, record: bool = True, check: bool = True):
        res = self.sim.run_trial(values, rng, record=record, check=check)
        self.results[tuple(values.values()), record] = res
        return res


class Replay(Recorder):
    """Returns the recorded result of the same values: no physics (the sphere's free fall,
    computed in `prepare`, is physics too: not replayed)."""

    def prepare(self, trials) -> None:
        pass

    def run_trial(self, values: dict, rng, record: bool = True, check: bool = True):
        return self.results[tuple(values.values()), record]


def previous_sample_values(spec, rng) -> dict[str, Any]:
    """pipeline.tasks.sample_values as it was."""
    values: dict[str, Any] = {}
    for v in spec.sampled_variables:
        if "uniform" in v.sample:
            lo, hi = v.sample["uniform"]
            values[v.name] = float(rng.uniform(lo, hi))
        else:
            choices = v.sample["choice"]
            values[v.name] = str(choices[int(rng.integers(len(choices)))])
    return values


def previous_trial_message(plan, spec, k: int, result) -> dict[str, Any]:
    """pipeline.simulate.trial_message as it was."""
    msg: dict[str, Any] = {
        "trial_id": plan.trial_id(k), "task": spec.name, "source": "sim", "robot": None, "operator": None,
        "seed": plan.seed, "profile": plan.profile, "timestamp": None, "notes": None,
        "steps": int(result.steps), "sim_seconds": float(result.sim_seconds), "capped": bool(result.capped),
    }
    for v in spec.variables:
        if v.name not in result.values:
            raise RecordingError(f"trial {msg['trial_id']}: the simulator returned no value for {v.name!r}")
        x = result.values[v.name]
        msg[v.name] = None if x is None else float(x) if v.is_continuous else str(x)
    msg[spec.outcome.name] = bool(result.outcome)
    return msg


def previous_chunk(plan, index: int, provenance: dict[str, str], sim) -> ChunkResult:
    """pipeline.simulate.simulate_chunk as it was (the simulator passed in)."""
    spec = plan.spec
    goal = set(spec.outcome.goal)
    buf = io.BytesIO()
    writer = TrialWriter(buf, spec, run_metadata_for(plan, provenance))
    ks = plan.chunk_trials(index)
    successes = capped = steps = 0
    draws = {}
    for k in ks:
        rng = trial_rng(plan.seed, k)
        draws[k] = (rng, previous_sample_values(spec, rng))
    order = list(ks)
    if sim.order_key(draws[ks.start][1]) is not None:
        order.sort(key=lambda k: sim.order_key(draws[k][1]))
    results = {}
    for k in order:
        rng, values = draws.pop(k)
        record = _records(plan, k)
        res = sim.run_trial(values, rng, record=record, check=False)
        ok = bool(res.outcome) in goal
        keep = record and not (plan.trajectories == "failures" and ok)
        results[k] = (res, keep)
        successes += ok
        capped += bool(res.capped)
        steps += int(res.steps)
    for k in ks:
        res, keep = results.pop(k)
        writer.write_trial(previous_trial_message(plan, spec, k, res), res.poses if keep else None)
    writer.add_metadata(schema.CHUNK_METADATA, {
        "index": index, "first_trial": ks.start, "trials": len(ks),
        "first_trial_id": plan.trial_id(ks.start), "last_trial_id": plan.trial_id(ks.stop - 1),
    })
    writer.finish()
    return ChunkResult(index, buf.getvalue(), len(ks), successes, capped, steps)


def this_chunk(plan, prov, sim) -> ChunkResult:
    """pipeline.simulate.simulate_chunk with `sim` as the worker's simulator."""
    simulate._worker_sim = ((plan.task, plan.fingerprint()), sim)
    try:
        return simulate.simulate_chunk(plan, 0, prov)
    finally:
        simulate._worker_sim = None


def cpu(f) -> tuple[float, Any]:
    t0 = time.process_time()
    out = f()
    return time.process_time() - t0, out


def parts(plan, prov, replay: Replay) -> dict[str, float]:
    """CPU seconds of this code's overhead by part, each alone on the same chunk."""
    ks, spec = plan.chunk_trials(0), plan.spec

    def streams():
        draw = sampler(spec)
        rngs = trial_rngs(plan.seed, ks)
        return [draw(r) for r in rngs], _records_for(plan, ks)

    t_streams, (values, records) = cpu(streams)
    results = [replay.run_trial(v, None, record=r) for v, r in zip(values, records)]
    make = message_maker(plan, spec)
    t_messages, messages = cpu(lambda: [make(k, res) for k, res in zip(ks, results)])
    goal = set(spec.outcome.goal)
    keep = [r and not (plan.trajectories == "failures" and bool(res.outcome) in goal) for r, res in zip(records, results)]

    def write():
        writer = TrialWriter(io.BytesIO(), spec, run_metadata_for(plan, prov))
        for m, res, kp in zip(messages, results, keep):
            writer.write_trial(m, res.poses if kp else None)
        writer.finish()

    t_mcap, _ = cpu(write)
    return {"streams_and_sampling": t_streams, "messages": t_messages, "mcap_writing": t_mcap}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="sphere_dropping")
    ap.add_argument("--trials", type=int, default=10_000, help="trials of the one chunk (default: the paper run's sphere chunk)")
    ap.add_argument("--rounds", type=int, default=5, help="alternating replay rounds of each side")
    ap.add_argument("--physics-rounds", type=int, default=1, help="alternating rounds with real physics (0: skip)")
    args = ap.parse_args()
    plan = plan_for(args.task, args.trials, chunk_size=args.trials)
    n, prov = args.trials, provenance()
    sim = Simulator(plan.spec, plan.physics, record_hz=plan.record_hz)
    try:
        recorder = Recorder(sim)
        physics_s, reference = cpu(lambda: this_chunk(plan, prov, recorder))
        replay = Replay(sim)
        replay.results = recorder.results
        print(f"load average {os.getloadavg()[0]:.1f}; {args.task}: one chunk of {n} trials, the physics run "
              f"{physics_s:.2f} CPU-s ({physics_s / n * 1e3:.3f} ms a trial, meshes built)")
        new_s, old_s = [], []
        for _ in range(args.rounds):
            t, got = cpu(lambda: this_chunk(plan, prov, replay))
            assert got.data == reference.data, "this code's replayed chunk differs from the physics run's"
            new_s.append(t)
            t, got = cpu(lambda: previous_chunk(plan, 0, prov, replay))
            assert got.data == reference.data, "the previous code's chunk differs from this code's"
            old_s.append(t)
        runs = [parts(plan, prov, replay) for _ in range(args.rounds)]
        part = {k: min(r[k] for r in runs) for k in runs[0]}
        whole_new, whole_old = [], []
        for _ in range(args.physics_rounds):
            t, got = cpu(lambda: this_chunk(plan, prov, sim))
            assert got.data == reference.data
            whole_new.append(t)
            t, got = cpu(lambda: previous_chunk(plan, 0, prov, sim))
            assert got.data == reference.data
            whole_old.append(t)
    finally:
        sim.close()
    us = lambda s: s / n * 1e6  # noqa: E731
    new, old = min(new_s), min(old_s)
    saved_min = PAPER.get(args.task, n) * (old - new) / n / 2 / 60
    print(f"outside the physics, best of {args.rounds} alternating rounds (the same MCAP bytes every round):")
    print(f"  this code {us(new):7.1f} us a trial   rounds {[round(x, 3) for x in new_s]} s")
    print(f"  previous  {us(old):7.1f} us a trial   rounds {[round(x, 3) for x in old_s]} s")
    print(f"  ratio {old / new:.2f}x; this code's parts: " + ", ".join(f"{k} {us(v):.1f} us" for k, v in part.items()))
    figures: dict[str, Any] = {
        "task": args.task, "trials": n, "load_average": round(os.getloadavg()[0], 2),
        "overhead_us_per_trial": round(us(new), 2), "previous_overhead_us_per_trial": round(us(old), 2),
        "ratio": round(old / new, 3), "rounds_s": [round(x, 4) for x in new_s],
        "previous_rounds_s": [round(x, 4) for x in old_s],
        "parts_us_per_trial": {k: round(us(v), 2) for k, v in part.items()},
        "paper_run_min_saved_2_cores": round(saved_min, 2),
    }
    if whole_new:
        wn, wo = min(whole_new), min(whole_old)
        print(f"whole chunk with physics, best of {args.physics_rounds}: this code {wn / n * 1e3:.3f} ms a trial, "
              f"previous {wo / n * 1e3:.3f} ms (ratio {wo / wn:.3f}); the overhead is {us(new) / (wn / n * 1e6):.1%} "
              f"of a trial (was {us(old) / (wo / n * 1e6):.1%})")
        figures.update(stage_ms_per_trial=round(wn / n * 1e3, 4), previous_stage_ms_per_trial=round(wo / n * 1e3, 4),
                       stage_ratio=round(wo / wn, 3))
    if args.task in PAPER:
        print(f"{PAPER[args.task]:,} trials on 2 cores: {saved_min:.2f} min less")
    print(json.dumps({"benchmark": "simulate_overhead", "figures": figures,
                      "goal": {"identical_bytes": True, "paper_run_min": 15.0}}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
