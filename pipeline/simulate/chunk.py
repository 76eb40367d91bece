"""One chunk of a run: its trials simulated in a worker's pybullet scene and written as one MCAP
file's bytes (touching no file)."""

from __future__ import annotations

import io
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from pipeline import schema
from pipeline.errors import RecordingError
from pipeline.recording.writer import TrialWriter
from pipeline.seeding import first_randoms, trial_rngs
from pipeline.simulate.plan import RunPlan
from pipeline.tasks import TaskSpec, sampler

# Second spawn-key element of the per-trial stream that decides "fraction" keeping; kept
# apart from trial_rng(seed, k) so the choice never perturbs the physics' randomness.
_KEEP_STREAM = 1

@dataclass(frozen=True)
class ChunkResult:
    """What a worker hands back for one chunk: the MCAP file's bytes and its counts."""

    index: int
    data: bytes
    trials: int
    successes: int
    capped: int
    steps: int


# Each worker process keeps one Simulator (pybullet client + cached shapes) for its plan.
_worker_sim: tuple[tuple, Any] | None = None


def _simulator(plan: RunPlan):
    global _worker_sim
    key = (plan.task, plan.fingerprint())
    if _worker_sim is None or _worker_sim[0] != key:
        from pipeline.sim import Simulator

        if _worker_sim is not None:
            _worker_sim[1].close()
        _worker_sim = (key, Simulator(plan.spec, plan.physics, record_hz=plan.record_hz))
    return _worker_sim[1]


def close_simulator() -> None:
    """Close this process's cached Simulator, if any."""
    global _worker_sim
    if _worker_sim is not None:
        _worker_sim[1].close()
        _worker_sim = None


def _records(plan: RunPlan, k: int) -> bool:
    """Whether trial k is simulated with a trajectory (for "failures", kept if it fails)."""
    mode = plan.trajectories
    if mode == "all":
        return True
    if mode == "none":
        return False
    if plan.trajectory_fraction >= 1.0:
        return True
    rng = np.random.default_rng(np.random.SeedSequence(plan.seed, spawn_key=(k, _KEEP_STREAM)))
    return bool(rng.random() < plan.trajectory_fraction)


def _records_for(plan: RunPlan, ks: range) -> list[bool]:
    """`_records(plan, k)` for every k of `ks`: each keep stream's first draw computed without
    building its generator (`first_randoms`, the same doubles)."""
    mode = plan.trajectories
    if mode == "all" or (mode != "none" and plan.trajectory_fraction >= 1.0):
        return [True] * len(ks)
    if mode == "none":
        return [False] * len(ks)
    fraction = plan.trajectory_fraction
    return [x < fraction for x in first_randoms(plan.seed, ks, (_KEEP_STREAM,))]


def trial_message(plan: RunPlan, spec: TaskSpec, k: int, result: Any) -> dict[str, Any]:
    """The trial channel's message of trial k (schema.TRIAL_FIELDS, every variable, outcome)."""
    return message_maker(plan, spec)(k, result)


def message_maker(plan: RunPlan, spec: TaskSpec) -> Callable[..., dict[str, Any]]:
    """`trial_message(plan, spec, k, result)` as a function of (k, result, draw=None), with
    what every trial of the run shares (its fields in order, the variables' kinds) read once.
    A family run's messages also carry the trial's physics draw (`Family.recorded`:
    physics_variant, physics_<field>), after the outcome."""
    head: dict[str, Any] = {
        "trial_id": None,
        "task": spec.name,
        "source": "sim",
        "robot": None,
        "operator": None,
        "seed": plan.seed,
        "profile": plan.profile,
        "timestamp": None,
        "notes": None,
    }
    columns = [(v.name, v.is_continuous) for v in spec.variables]
    outcome = spec.outcome.name
    trial_id = plan.trial_id

    family = plan.family

    def make(k: int, result: Any, draw: Any = None) -> dict[str, Any]:
        msg = head.copy()
        msg["trial_id"] = trial_id(k)
        msg["steps"] = int(result.steps)
        msg["sim_seconds"] = float(result.sim_seconds)
        msg["capped"] = bool(result.capped)
        values = result.values
        for name, continuous in columns:
            if name not in values:
                raise RecordingError(f"trial {msg['trial_id']}: the simulator returned no value for {name!r}")
            x = values[name]
            # None: not recorded (e.g. an action that was not attempted).
            msg[name] = None if x is None else float(x) if continuous else str(x)
        msg[outcome] = bool(result.outcome)
        if family is not None:
            msg.update(family.recorded(draw if draw is not None else family.draw(plan.seed, k)))
        return msg

    return make


def run_metadata_for(plan: RunPlan, provenance: dict[str, str]) -> dict[str, Any]:
    """The RUN_METADATA record: params (JSON), fingerprint, trial count, code provenance."""
    return {
        "params": plan.content_params(),
        "fingerprint": plan.fingerprint(),
        "trials": plan.trials,
        **provenance,
    }


def simulate_chunk(plan: RunPlan, index: int, provenance: dict[str, str]) -> ChunkResult:
    """Simulate chunk `index` of `plan` and return its MCAP file as bytes.

    Runs in a worker (process pool or Ray task); touches no file.
    """
    if not 0 <= index < plan.n_chunks:
        raise IndexError(f"{plan.task}: chunk {index} is outside the run's chunks 0-{plan.n_chunks - 1}")
    spec = plan.spec
    sim = _simulator(plan)
    goal = set(spec.outcome.goal)
    buf = io.BytesIO()
    writer = TrialWriter(buf, spec, run_metadata_for(plan, provenance),
                         physics_fields=plan.family.fields if plan.family is not None else ())
    ks = plan.chunk_trials(index)
    successes = capped = steps = 0
    # Trials are simulated in the scene's preferred order (sphere: by container mesh, which
    # saves building a container body per trial) and written in trial order; each trial's
    # outcome depends on its own (seed, k) alone, whatever the order (tested). The trials'
    # streams (trial_rng(seed, k) and the keep stream of _records) are built for the chunk
    # at once: the same numbers, a sixth of the cost.
    draw = sampler(spec)
    rngs = trial_rngs(plan.seed, ks)
    values = [draw(rng) for rng in rngs]
    records = _records_for(plan, ks)
    order = range(len(ks))
    if sim.order_key(values[0]) is not None:
        key = sim.order_key
        order = sorted(order, key=lambda i: key(values[i]))
    results: list[Any] = [None] * len(ks)
    failures_only = plan.trajectories == "failures"
    run_trial = sim.run_trial
    family = plan.family
    # A family run: each trial's physics from its own stream (Family.draw(seed, k)), set
    # before it runs; the scene's batch work assumes one physics, so it is not done.
    draws = [family.draw(plan.seed, k) for k in ks] if family is not None else None
    if draws is None:
        # what the scene can do for the whole chunk at once (the sphere's free fall)
        sim.prepare([(values[i], rngs[i], records[i]) for i in order])
    for i in order:
        record = records[i]
        if draws is not None:
            sim.set_physics(draws[i].physics)
        # the values come from the task's own sampler: no need to check them again
        res = run_trial(values[i], rngs[i], record=record, check=False)
        rngs[i] = values[i] = None
        ok = bool(res.outcome) in goal
        results[i] = (res, record and not (failures_only and ok))
        successes += ok
        capped += bool(res.capped)
        steps += int(res.steps)
    message = message_maker(plan, spec)
    for i, k in enumerate(ks):
        res, keep = results[i]
        results[i] = None
        writer.write_trial(message(k, res, draws[i] if draws is not None else None), res.poses if keep else None)
    writer.add_metadata(
        schema.CHUNK_METADATA,
        {
            "index": index,
            "first_trial": ks.start,
            "trials": len(ks),
            "first_trial_id": plan.trial_id(ks.start),
            "last_trial_id": plan.trial_id(ks.stop - 1),
        },
    )
    writer.finish()
    return ChunkResult(index, buf.getvalue(), len(ks), successes, capped, steps)
