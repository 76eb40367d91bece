"""The simulate stage's run logic: plan a run as chunks of trials, simulate a chunk into one
MCAP file's bytes, find the chunks a folder already holds (resume), and run the missing ones
in-process, on a process pool or as Ray tasks.

Trial k of a run depends on (task, physics profile, seed, k) alone: its randomness is
`trial_rng(seed, k)` and each worker runs trials in a fresh-per-trial scene, so the set of
trial messages is the same whatever the number of workers or the chunk size.

Trial ids are ``f"{task}-{profile}-s{seed}-{k:07d}"`` (k from 0), e.g.
``<task>-default-s0-0000042``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import hashlib
import io
import json
import logging
import os
import re
import signal
import socket
import struct
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np
from mcap.exceptions import McapError
from mcap.records import Channel, Message, Metadata
from mcap.stream_reader import StreamReader

from pipeline import schema
from pipeline.atomic import atomic_path
from pipeline.errors import FolderLockedError, ParamsError, RecordingError, SimulationError
from pipeline.params import parse_params
from pipeline.recording.reader import read_metadata
from pipeline.recording.writer import TrialWriter
from pipeline.tasks import TaskSpec, load_task, sample_values, trial_rng

log = logging.getLogger(__name__)

# Which trials keep their trajectory in the recording: every trial; failures; a share
# `trajectory_fraction` of all trials ("fraction") or of the failures ("failures"), drawn
# per trial from its own seeded stream; none.
TRAJECTORY_MODES = schema.TRAJECTORY_MODES
EXECUTORS = schema.EXECUTORS
# Second spawn-key element of the per-trial stream that decides "fraction" keeping; kept
# apart from trial_rng(seed, k) so the choice never perturbs the physics' randomness.
_KEEP_STREAM = 1
_CHUNK_RE = re.compile(r"^chunk-(\d{6})\.mcap$")


@dataclass(frozen=True)
class RunPlan:
    """Everything that decides what a simulate run writes (but not how it is executed)."""

    # The task, with any sampling ranges overridden by params.
    spec: TaskSpec
    profile: str
    seed: int
    # Number of trials of the run: trials 0 .. trials-1.
    trials: int
    # Trials per MCAP file; the last chunk may hold fewer.
    chunk_size: int
    # Trajectory sample rate, Hz.
    record_hz: float
    # all | failures | fraction | none.
    trajectories: str
    # Share kept of the trials the mode selects ("fraction": all trials; "failures": failures).
    trajectory_fraction: float
    # The resolved physics profile (a pipeline.sim.PhysicsProfile).
    physics: Any

    @property
    def task(self) -> str:
        return self.spec.name

    @property
    def n_chunks(self) -> int:
        return -(-self.trials // self.chunk_size)

    def chunk_trials(self, index: int) -> range:
        """Trial numbers k held by chunk `index`."""
        start = index * self.chunk_size
        return range(start, min(start + self.chunk_size, self.trials))

    def trial_id(self, k: int) -> str:
        return f"{self.task}-{self.profile}-s{self.seed}-{k:07d}"

    def content_params(self) -> dict[str, Any]:
        """The params that decide a chunk's content (the trial count is not one of them)."""
        return {
            "task": self.task,
            "profile": self.profile,
            "seed": self.seed,
            "chunk_size": self.chunk_size,
            "record_hz": self.record_hz,
            "trajectories": self.trajectories,
            "trajectory_fraction": (
                self.trajectory_fraction if self.trajectories in ("fraction", "failures") else None
            ),
            "physics": physics_dict(self.physics),
            "ranges": {v.name: list(v.sample_range) for v in self.spec.variables if v.sample_range},
        }

    def fingerprint(self) -> str:
        """Short hash of content_params(); chunks with another fingerprint are not mixed in."""
        text = json.dumps(self.content_params(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()[:16]


def physics_dict(physics: Any) -> dict[str, Any]:
    """A physics profile as a plain JSON-able dict (for params metadata and fingerprints)."""
    if dataclasses.is_dataclass(physics):
        d = dataclasses.asdict(physics)
    elif hasattr(physics, "model_dump"):
        d = physics.model_dump()
    elif isinstance(physics, dict):
        d = dict(physics)
    else:
        raise TypeError(f"cannot describe physics profile {physics!r}")
    return json.loads(json.dumps(d, sort_keys=True, default=_jsonable))


def _jsonable(x: Any) -> Any:
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (set, frozenset)):
        return sorted(x)
    raise TypeError(f"not JSON-able: {type(x).__name__}")


def make_plan(
    task: str,
    trials: int,
    seed: int = 0,
    profile: str = "default",
    chunk_size: int = 1000,
    record_hz: float = 30.0,
    trajectories: str = "failures",
    trajectory_fraction: float = 1.0,
    physics_overrides: dict[str, dict[str, dict[str, Any]]] | None = None,
    ranges: dict[str, dict[str, list[float]]] | None = None,
) -> RunPlan:
    """Validate a run's parameters (before any simulation) and resolve its physics profile.

    `physics_overrides` maps profile name -> task name -> {PhysicsProfile field: value}; only
    the chosen profile's and task's entry is applied. `ranges` maps task name -> {variable:
    [min, max]} and replaces that uniform variable's sampling range. Raises SpecError
    (unknown task or variable) or ParamsError (anything else), naming the bad key.
    """
    from pipeline.sim import PhysicsProfile, default_profiles

    DEFAULT_PROFILES = default_profiles()
    spec = load_task(task)
    if isinstance(trials, bool) or not isinstance(trials, (int, np.integer)) or trials <= 0:
        raise ParamsError(f"trials must be a positive integer, got {trials!r}")
    if isinstance(chunk_size, bool) or not isinstance(chunk_size, (int, np.integer)) or chunk_size <= 0:
        raise ParamsError(f"chunk size must be a positive integer, got {chunk_size!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ParamsError(f"seed must be a non-negative integer, got {seed!r}")
    if not record_hz > 0:
        raise ParamsError(f"record_hz must be > 0 Hz, got {record_hz!r}")
    if trajectories not in TRAJECTORY_MODES:
        raise ParamsError(f"trajectories must be one of {', '.join(TRAJECTORY_MODES)}, got {trajectories!r}")
    if not 0.0 <= trajectory_fraction <= 1.0:
        raise ParamsError(f"trajectory_fraction must lie in [0, 1], got {trajectory_fraction!r}")
    valid = ", ".join(DEFAULT_PROFILES)
    if profile not in DEFAULT_PROFILES:
        raise ParamsError(f"unknown physics profile {profile!r}; valid profiles: {valid}")
    physics = None
    for name, per_task in (physics_overrides or {}).items():
        if name not in DEFAULT_PROFILES:
            raise ParamsError(f"physics: unknown physics profile {name!r}; valid profiles: {valid}")
        for t, fields in (per_task or {}).items():
            base = DEFAULT_PROFILES[name].get(load_task(t).name)
            if base is None:
                raise ParamsError(f"physics.{name}: profile {name!r} has no physics for task {t!r}")
            merged = parse_params(PhysicsProfile, {**base.model_dump(), **(fields or {})}, f"physics.{name}.{t}")
            if name == profile and t == spec.name:
                physics = merged
    if physics is None:
        if spec.name not in DEFAULT_PROFILES[profile]:
            raise ParamsError(f"physics profile {profile!r} has no physics for task {spec.name!r}")
        physics = DEFAULT_PROFILES[profile][spec.name]
    for t, by_var in (ranges or {}).items():
        narrowed = with_ranges(load_task(t), by_var or {})
        if narrowed.name == spec.name:
            spec = narrowed
    return RunPlan(
        spec=spec,
        profile=profile,
        seed=int(seed),
        trials=int(trials),
        chunk_size=int(chunk_size),
        record_hz=float(record_hz),
        trajectories=trajectories,
        trajectory_fraction=float(trajectory_fraction),
        physics=physics,
    )


def with_ranges(spec: TaskSpec, ranges: dict[str, list[float]]) -> TaskSpec:
    """`spec` with the sampling range of uniform variables replaced ({name: [min, max]})."""
    variables = list(spec.variables)
    for name, rng in ranges.items():
        v = spec.variable(name)
        where = f"ranges.{spec.name}.{name}"
        if v.sample_range is None:
            raise ParamsError(f"{where}: {name!r} is not a uniformly sampled variable ({v.sample})")
        try:
            lo, hi = (float(x) for x in rng)
        except (TypeError, ValueError):
            raise ParamsError(f"{where}: expected [min, max], got {rng!r}") from None
        if not lo < hi:
            raise ParamsError(f"{where}: range min {lo} >= max {hi}")
        if v.physical_range and not (v.physical_range[0] <= lo and hi <= v.physical_range[1]):
            raise ParamsError(f"{where}: [{lo}, {hi}] leaves the physical range {list(v.physical_range)} {v.unit}")
        variables[variables.index(v)] = dataclasses.replace(v, sample={"uniform": [lo, hi]})
    return dataclasses.replace(spec, variables=tuple(variables))


# --- one chunk ------------------------------------------------------------------------------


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


def trial_message(plan: RunPlan, spec: TaskSpec, k: int, result: Any) -> dict[str, Any]:
    """The trial channel's message of trial k (schema.TRIAL_FIELDS, every variable, outcome)."""
    msg: dict[str, Any] = {
        "trial_id": plan.trial_id(k),
        "task": spec.name,
        "source": "sim",
        "robot": None,
        "operator": None,
        "seed": plan.seed,
        "profile": plan.profile,
        "timestamp": None,
        "notes": None,
        "steps": int(result.steps),
        "sim_seconds": float(result.sim_seconds),
        "capped": bool(result.capped),
    }
    for v in spec.variables:
        if v.name not in result.values:
            raise RecordingError(f"trial {msg['trial_id']}: the simulator returned no value for {v.name!r}")
        x = result.values[v.name]
        # None: not recorded (e.g. an action that was not attempted).
        msg[v.name] = None if x is None else float(x) if v.is_continuous else str(x)
    msg[spec.outcome.name] = bool(result.outcome)
    return msg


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
    spec = plan.spec
    sim = _simulator(plan)
    goal = set(spec.outcome.goal)
    buf = io.BytesIO()
    writer = TrialWriter(buf, spec, run_metadata_for(plan, provenance))
    ks = plan.chunk_trials(index)
    successes = capped = steps = 0
    # Trials are simulated in the scene's preferred order (sphere: by container mesh, which
    # saves building a container body per trial) and written in trial order; each trial's
    # outcome depends on its own (seed, k) alone, whatever the order (tested).
    draws = {}
    for k in ks:
        rng = trial_rng(plan.seed, k)
        draws[k] = (rng, sample_values(spec, rng))
    order = list(ks)
    if sim.order_key(draws[ks.start][1]) is not None:
        order.sort(key=lambda k: sim.order_key(draws[k][1]))
    results = {}
    for k in order:
        rng, values = draws.pop(k)
        record = _records(plan, k)
        # the values come from the task's own sampler: no need to check them again
        res = sim.run_trial(values, rng, record=record, check=False)
        ok = bool(res.outcome) in goal
        keep = record and not (plan.trajectories == "failures" and ok)
        results[k] = (res, keep)
        successes += ok
        capped += bool(res.capped)
        steps += int(res.steps)
    for k in ks:
        res, keep = results.pop(k)
        writer.write_trial(trial_message(plan, spec, k, res), res.poses if keep else None)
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


# --- what a folder already holds ------------------------------------------------------------


@dataclass(frozen=True)
class ChunkCheck:
    """Verdict on one chunk file found in the output folder."""

    index: int
    path: Path
    # complete: holds exactly the expected trials, CRCs valid; damaged: redo it (or remove
    # it if it lies beyond the run); stale: same params but other trials (a run with another
    # trial count): redo it; other: other params or beyond the run, with --overwrite.
    status: str
    reason: str = ""
    trials: int = 0
    successes: int = 0
    capped: int = 0


def scan_trial_messages(path: Path) -> tuple[dict[str, dict[str, str]], list[dict[str, Any]]]:
    """Read one MCAP file end to end, validating every CRC (also of chunks holding only
    trajectories, which an indexed read by topic would skip), and decode only trial messages."""
    metadata: dict[str, dict[str, str]] = {}
    trials: list[dict[str, Any]] = []
    trial_channels: set[int] = set()
    try:
        with open(path, "rb") as f:
            for rec in StreamReader(f, validate_crcs=True).records:
                if isinstance(rec, Message):
                    if rec.channel_id in trial_channels:
                        trials.append(json.loads(rec.data))
                elif isinstance(rec, Channel):
                    if rec.topic == schema.TRIAL_TOPIC:
                        trial_channels.add(rec.id)
                elif isinstance(rec, Metadata):
                    metadata[rec.name] = dict(rec.metadata)
    except (McapError, struct.error, ValueError, OSError, EOFError) as e:
        raise RecordingError(f"{path}: damaged or unreadable MCAP: {type(e).__name__}: {e}") from None
    return metadata, trials


def _differences(found: dict[str, Any], expected: dict[str, Any], prefix: str = "") -> list[str]:
    out = []
    for key in sorted(set(found) | set(expected)):
        a, b = found.get(key), expected.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            out += _differences(a, b, f"{prefix}{key}.")
        elif a != b:
            out.append(f"{prefix}{key}: {a!r} in the file, {b!r} now")
    return out


def check_folder(out_dir: Path, plan: RunPlan, overwrite: bool = False) -> list[ChunkCheck]:
    """Inspect the chunk files already in `out_dir` against `plan`.

    Raises RecordingError if a readable chunk was made with other params (naming the file
    and the differing keys) or lies beyond the plan's trials, unless `overwrite` is set
    (then such chunks are marked for deletion or redoing). Damaged chunks are marked for
    redoing. Returns one ChunkCheck per chunk file.
    """
    checks: list[ChunkCheck] = []
    if not out_dir.exists():
        return checks
    expected_params = plan.content_params()
    fingerprint = plan.fingerprint()
    goal = set(plan.spec.outcome.goal)
    outcome = plan.spec.outcome.name
    for path in sorted(out_dir.glob(schema.CHUNK_GLOB)):
        m = _CHUNK_RE.match(path.name)
        if not m:
            raise RecordingError(f"{path}: not a chunk file name of the form {schema.chunk_name(0)}")
        index = int(m.group(1))
        try:
            meta = read_metadata(path)
        except RecordingError as e:
            checks.append(ChunkCheck(index, path, "damaged", str(e)))
            continue
        run = meta.get(schema.RUN_METADATA, {})
        if run.get("fingerprint") != fingerprint:
            try:
                found = json.loads(run.get("params", "{}"))
            except json.JSONDecodeError:
                found = {}
            diffs = _differences(found, expected_params) or ["fingerprint differs"]
            if not overwrite:
                raise RecordingError(
                    f"{path}: made with other params than this run; refusing to mix them "
                    f"(use another output folder, or --overwrite to replace them): " + "; ".join(diffs)
                )
            checks.append(ChunkCheck(index, path, "other", "; ".join(diffs)))
            continue
        if index >= plan.n_chunks:
            if not overwrite:
                raise RecordingError(
                    f"{path}: chunk {index} lies beyond this run's {plan.trials} trials "
                    f"({plan.n_chunks} chunks); remove it, use another output folder, or --overwrite"
                )
            checks.append(ChunkCheck(index, path, "other", "beyond the run's trials"))
            continue
        try:
            _meta, trials = scan_trial_messages(path)
        except RecordingError as e:
            checks.append(ChunkCheck(index, path, "damaged", str(e)))
            continue
        ids = [t.get("trial_id") for t in trials]
        want = [plan.trial_id(k) for k in plan.chunk_trials(index)]
        if ids != want:
            checks.append(ChunkCheck(index, path, "stale", f"holds {len(ids)} trials, expected {len(want)}"))
            continue
        checks.append(
            ChunkCheck(
                index,
                path,
                "complete",
                trials=len(trials),
                successes=sum(bool(t.get(outcome)) in goal for t in trials),
                capped=sum(bool(t.get("capped")) for t in trials),
            )
        )
    return checks


def remove_leftovers(out_dir: Path) -> int:
    """Delete temporary chunk files a killed run left behind; returns how many."""
    n = 0
    for tmp in out_dir.glob(".chunk-*.tmp"):
        tmp.unlink(missing_ok=True)
        n += 1
    return n


# --- executing a run ------------------------------------------------------------------------


@dataclass
class RunSummary:
    """Counts of a finished run (resumed chunks included in the totals)."""

    task: str
    trials: int = 0
    simulated: int = 0
    successes: int = 0
    capped: int = 0
    steps: int = 0
    chunks_written: int = 0
    chunks_resumed: int = 0
    seconds: float = 0.0
    workers: int = 1

    @property
    def trials_per_second(self) -> float:
        return self.simulated / self.seconds if self.seconds > 0 else 0.0

    def line(self) -> str:
        rate = 100.0 * self.successes / self.trials if self.trials else 0.0
        speed = (
            f"{self.trials_per_second:.0f} trials/s on {self.workers} worker(s)"
            if self.simulated
            else "nothing left to simulate"
        )
        return (
            f"{self.task}: {self.trials} trials ({self.simulated} simulated, "
            f"{self.trials - self.simulated} resumed), {self.successes} successes ({rate:.1f} %), "
            f"{self.capped} capped, {speed}"
        )


def _iter_inprocess(plan: RunPlan, todo: list[int], provenance: dict[str, str]) -> Iterator[ChunkResult]:
    try:
        for index in todo:
            yield simulate_chunk(plan, index, provenance)
    finally:
        close_simulator()


def _chunk_range(plan: RunPlan, index: int) -> str:
    ks = plan.chunk_trials(index)
    return f"chunk {index} (trials {ks.start}-{ks.stop - 1}, {plan.trial_id(ks.start)} to {plan.trial_id(ks.stop - 1)})"


def _exit_words(code: int | None) -> str:
    """" (SIGKILL)" for a process killed by a signal, " (exit code 3)" for an exit, else ""."""
    if code is None or code == 0:
        return ""
    if code < 0:
        try:
            return f" ({signal.Signals(-code).name})"
        except ValueError:
            return f" (signal {-code})"
    return f" (exit code {code})"


# Set in each pool worker by _init_worker: where the worker says which chunk it starts.
_started_events: Any = None


def _init_worker(events) -> None:
    global _started_events
    _started_events = events


def _pool_chunk(plan: RunPlan, index: int, provenance: dict[str, str]) -> ChunkResult:
    """simulate_chunk in a pool worker, telling the parent first which chunk this process runs."""
    if _started_events is not None:
        _started_events.put((index, os.getpid()))
    return simulate_chunk(plan, index, provenance)


def _iter_pool(
    plan: RunPlan, todo: list[int], provenance: dict[str, str], workers: int, retries: int = 2
) -> Iterator[ChunkResult]:
    """Run chunks on a process pool, yielding each finished chunk.

    A worker that dies (SIGKILL, a segfault in the physics engine) breaks the pool: the pool is
    rebuilt and the chunks it was running are retried. The death counts against the chunks a
    worker had started (every chunk in flight if none had started); a chunk with a death runs
    alone until it completes, so a chunk that kills its worker again is known for sure. After
    `retries` retries of one chunk, SimulationError names it and its trial range; chunks
    already yielded stay written.
    """
    # spawn: workers start without the parent's state (no pybullet client, no threads).
    ctx = get_context("spawn")
    queue = deque(todo)
    deaths: dict[int, int] = {}  # chunk -> times its worker died
    while queue:
        # A new queue per pool: a worker killed while writing to one may leave its lock held.
        events = ctx.SimpleQueue()
        started: dict[int, int] = {}  # chunk -> pid of the worker that started it
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_init_worker, initargs=(events,))
        running: dict[Any, int] = {}
        broken = False
        processes: dict[int, Any] = {}
        try:
            while (queue or running) and not broken:
                # At most two chunks per worker in flight (memory stays flat with the trial
                # count); a chunk on probation (its worker died) runs alone.
                while queue and len(running) < 2 * workers:
                    if running and (deaths.get(queue[0]) or any(deaths.get(i) for i in running.values())):
                        break
                    index = queue.popleft()
                    running[pool.submit(_pool_chunk, plan, index, provenance)] = index
                done, _ = wait(running, return_when=FIRST_COMPLETED)
                while not events.empty():
                    index, pid = events.get()
                    started[index] = pid
                for fut in done:
                    try:
                        result = fut.result()
                    except BrokenProcessPool:
                        broken = True
                        # the workers (a private attribute; without it every started chunk is blamed)
                        processes = dict(getattr(pool, "_processes", None) or {})
                        continue
                    running.pop(fut)
                    yield result
        finally:
            pool.shutdown(wait=True, cancel_futures=True)
        if not broken:
            continue
        while not events.empty():
            index, pid = events.get()
            started[index] = pid
        lost = sorted(running.values())
        # Once one worker has died the pool SIGTERMs the others: the one that died by itself
        # has another exit code (SIGKILL, SIGSEGV, an exit status).
        exits = {pid: p.exitcode for pid, p in processes.items()}
        died = {pid for pid, code in exits.items() if code not in (None, 0, -signal.SIGTERM)}
        blamed = ([i for i in lost if started.get(i) in died] or [i for i in lost if i in started] or lost)
        for i in blamed:
            deaths[i] = deaths.get(i, 0) + 1
        for i in blamed:
            if deaths[i] > retries:
                raise SimulationError(
                    f"{plan.task}: {_chunk_range(plan, i)}: the worker process simulating it died "
                    f"{deaths[i]} times (killed, or crashed in the physics engine); gave up after "
                    f"{retries} retr{'y' if retries == 1 else 'ies'} (simulate.retries). The complete "
                    f"chunks in the folder are kept; a re-run resumes from them"
                )
        for i in blamed:
            who = f"worker pid {started[i]}{_exit_words(exits.get(started[i]))}" if i in started else "a worker"
            log.warning(
                "%s: %s died while simulating %s; rebuilding the pool, retry %d of %d",
                plan.task, who, _chunk_range(plan, i), deaths[i], retries,
            )
        queue.extendleft(reversed(lost))


def _import_ray():
    try:
        import ray
    except ImportError:
        raise ParamsError(
            "--executor ray needs the 'ray' package: pip install 'whyfail[ray]' (or pip install ray)"
        ) from None
    return ray


def _iter_ray(
    plan: RunPlan, todo: list[int], provenance: dict[str, str], workers: int, retries: int = 2
) -> Iterator[ChunkResult]:
    """Run chunks as Ray tasks; Ray retries a chunk whose worker died `retries` times."""
    ray = _import_ray()
    started = False
    if not ray.is_initialized():
        if os.environ.get("RAY_ADDRESS"):
            ray.init(log_to_driver=False)  # joins the cluster RAY_ADDRESS names
        else:
            # a new local instance (not a cluster `ray start` may have left on this machine)
            ray.init(address="local", include_dashboard=False, log_to_driver=False)
        started = True
    try:
        # max_retries: re-run on a worker or node death only (retry_exceptions stays off, so a
        # Python error in a chunk is raised at once).
        task = ray.remote(num_cpus=1, max_retries=retries)(simulate_chunk)
        window = max(2 * workers, 2 * int(ray.cluster_resources().get("CPU", 1)))
        pending = iter(todo)
        running = {task.remote(plan, index, provenance): index for index, _ in zip(pending, range(window))}
        while running:
            done, _ = ray.wait(list(running), num_returns=1)
            index = running.pop(done[0])
            for nxt in pending:
                running[task.remote(plan, nxt, provenance)] = nxt
                break
            try:
                result = ray.get(done[0])
            except (ray.exceptions.WorkerCrashedError, ray.exceptions.NodeDiedError, ray.exceptions.ObjectLostError) as e:
                raise SimulationError(
                    f"{plan.task}: {_chunk_range(plan, index)}: its Ray worker died {retries + 1} times "
                    f"({type(e).__name__}); gave up after {retries} retries (simulate.retries). The complete "
                    f"chunks in the folder are kept; a re-run resumes from them"
                ) from None
            yield result
    finally:
        if started:
            ray.shutdown()


# Lock file of a folder a simulate run is writing: JSON {"pid", "host"} of the owner, held with
# flock(2) for the run, so the kernel releases it when the owner dies, however it dies.
LOCK_FILE = ".whyfail-simulate.lock"


def _lock_owner(fd: int) -> str:
    """"pid N on host H" from an open lock file ("" if it is empty or unreadable)."""
    try:
        owner = json.loads(os.pread(fd, 4096, 0) or b"null")
        return f"pid {int(owner['pid'])} on host {owner['host']}"
    except (OSError, ValueError, TypeError, KeyError):
        return ""


@contextlib.contextmanager
def folder_lock(folder: Path) -> Iterator[None]:
    """Hold `folder`'s simulate lock for the block; FolderLockedError if another run holds it.

    The lock file names the owner's pid and host. One left by a run that died (its flock
    released by the kernel) is taken over with a warning naming the dead owner.
    """
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / LOCK_FILE
    for _ in range(20):
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            owner = _lock_owner(fd) or "another process"
            os.close(fd)
            raise FolderLockedError(
                f"{folder}: another whyfail simulate ({owner}) is writing to this folder (lock file "
                f"{path}); wait for it to finish, or use another output folder"
            ) from None
        try:
            current = os.stat(path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            current = False
        if current:  # not a file its owner unlinked between our open and flock
            break
        os.close(fd)
    else:  # pragma: no cover - twenty runs racing for one folder
        raise FolderLockedError(f"{folder}: could not take the lock {path}: other runs keep replacing it")
    try:
        if stale := _lock_owner(fd):
            log.warning("%s: took over the stale lock of a run that no longer holds it (%s)", folder, stale)
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps({"pid": os.getpid(), "host": socket.gethostname()}).encode(), 0)
        yield
    finally:
        try:
            os.unlink(path)
        except FileNotFoundError:  # pragma: no cover - removed by hand
            pass
        os.close(fd)  # releases the flock


def default_workers() -> int:
    """All cores this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def run_simulation(
    plan: RunPlan,
    out_dir: str | Path,
    provenance: dict[str, str],
    workers: int = 0,
    executor: str = "process",
    overwrite: bool = False,
    progress: Callable[[int], None] | None = None,
    retries: int = 2,
) -> RunSummary:
    """Simulate every chunk of `plan` that `out_dir` does not already hold complete.

    Each chunk is written to a temporary name and renamed when complete. `workers` = 0 means
    all cores; 1 runs in this process. `progress(n)` is called with each finished chunk's
    trial count (resumed chunks included, before any simulation starts). A chunk whose worker
    dies is retried up to `retries` times (process pool and Ray). The folder is locked for the
    run (`folder_lock`): a second run on it raises FolderLockedError.
    """
    if executor not in EXECUTORS:
        raise ParamsError(f"executor must be one of {', '.join(EXECUTORS)}, got {executor!r}")
    if workers < 0:
        raise ParamsError(f"workers must be >= 0 (0 = all cores), got {workers}")
    if retries < 0:
        raise ParamsError(f"retries must be >= 0, got {retries}")
    if executor == "ray":
        _import_ray()
    out_dir = Path(out_dir)
    with folder_lock(out_dir):
        return _run_in_locked_folder(plan, out_dir, provenance, workers, executor, overwrite, progress, retries)


def _run_in_locked_folder(
    plan: RunPlan,
    out_dir: Path,
    provenance: dict[str, str],
    workers: int,
    executor: str,
    overwrite: bool,
    progress: Callable[[int], None] | None,
    retries: int,
) -> RunSummary:
    checks = check_folder(out_dir, plan, overwrite=overwrite)
    out_dir.mkdir(parents=True, exist_ok=True)
    if n := remove_leftovers(out_dir):
        log.info("%s: removed %d temporary file(s) of an interrupted run", out_dir, n)
    summary = RunSummary(task=plan.task)
    done: set[int] = set()
    for c in checks:
        if c.status == "complete":
            done.add(c.index)
            summary.trials += c.trials
            summary.successes += c.successes
            summary.capped += c.capped
            summary.chunks_resumed += 1
        elif c.index >= plan.n_chunks:
            # beyond this run: damaged (nothing to redo), or other params with --overwrite
            log.warning("%s: removing (%s: %s)", c.path, c.status, c.reason)
            c.path.unlink()
        else:
            log.warning("%s: will be redone (%s: %s)", c.path, c.status, c.reason)
    if progress and summary.trials:
        progress(summary.trials)
    todo = [i for i in range(plan.n_chunks) if i not in done]
    workers = workers or default_workers()
    workers = max(1, min(workers, len(todo) or 1))
    summary.workers = workers
    t0 = time.perf_counter()
    if not todo:
        results: Iterable[ChunkResult] = ()
    elif executor == "ray":
        results = _iter_ray(plan, todo, provenance, workers, retries)
    elif workers == 1:
        results = _iter_inprocess(plan, todo, provenance)
    else:
        results = _iter_pool(plan, todo, provenance, workers, retries)
    for res in results:
        with atomic_path(out_dir / schema.chunk_name(res.index)) as tmp:
            tmp.write_bytes(res.data)
        summary.trials += res.trials
        summary.simulated += res.trials
        summary.successes += res.successes
        summary.capped += res.capped
        summary.steps += res.steps
        summary.chunks_written += 1
        if progress:
            progress(res.trials)
    summary.seconds = time.perf_counter() - t0
    return summary
