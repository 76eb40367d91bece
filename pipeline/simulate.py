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
import pickle
import re
import signal
import socket
import struct
import time
import traceback
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from itertools import islice
from dataclasses import dataclass
from multiprocessing import get_context
from multiprocessing.connection import wait as wait_any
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
from pipeline.runs import LOCK_FILE
from pipeline.tasks import TaskSpec, first_randoms, load_task, sampler, trial_rngs
from pipeline.workers import die_with_parent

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
    # The simulating code: versions and content hash (pipeline.provenance.simulating_code).
    code: dict[str, str] = dataclasses.field(default_factory=dict)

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
            "code": dict(self.code),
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
    if seed >= 2**63:  # the trials table's seed column is int64 (schema), the message JSON's
        raise ParamsError(f"seed must be below 2**63 (the trials table stores it as a 64-bit integer), got {seed}")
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
    from pipeline.provenance import simulating_code
    from pipeline.tasks import get_task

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
        code=simulating_code(get_task(spec.name).package),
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


def message_maker(plan: RunPlan, spec: TaskSpec) -> Callable[[int, Any], dict[str, Any]]:
    """`trial_message(plan, spec, k, result)` as a function of (k, result), with what every
    trial of the run shares (its fields in order, the variables' kinds) read once."""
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

    def make(k: int, result: Any) -> dict[str, Any]:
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
    writer = TrialWriter(buf, spec, run_metadata_for(plan, provenance))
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
    # what the scene can do for the whole chunk at once (the sphere's free fall)
    sim.prepare([(values[i], rngs[i], records[i]) for i in order])
    for i in order:
        record = records[i]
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
        writer.write_trial(message(k, res), res.poses if keep else None)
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


# --- the process pool -------------------------------------------------------------------------
#
# Each worker has its own pipe to the driver and runs one chunk at a time; nothing is shared
# between workers. The driver waits on every busy worker's pipe and process sentinel together,
# so a worker that dies at any moment (starting up, mid-chunk, half-way through sending its
# result) breaks only its own pipe: the driver sees its sentinel, or the end of file of a
# half-sent message (only the worker holds the other end), and never blocks on it.
# concurrent.futures' pool was not kept: its workers share one result pipe, and a worker
# killed while writing its result there left a partial message that the pool's manager thread
# waited to complete forever (CPython 3.11; reproduced by SIGKILL of a worker blocked writing
# its chunk), so the run hung with no error; and a worker it spawned while it tore down a
# broken pool was never stopped, and joined forever (reproduced by kills at start-up).

# Seconds a worker told to stop (or whose pipe closed) may take to exit before it is killed.
_EXIT_GRACE = 10.0


class _RemoteTraceback(Exception):
    """A pool worker's traceback: the cause of the error its chunk raised."""

    def __str__(self) -> str:
        return str(self.args[0])


@dataclass
class _Worker:
    """A pool worker: its process, the driver's end of its own pipe, the chunk it runs."""

    process: Any
    conn: Any
    # The chunk it was given and has not answered yet (None: idle).
    index: int | None = None


def _pool_worker(conn: Any, parent: int) -> None:
    """A pool worker's loop: a task (plan, chunk index, provenance) from `conn`, then
    ("done", index, ChunkResult) or ("error", index, (pickled exception or None, traceback))
    back on it; ends on None, or when the driver's end closes."""
    # Ctrl-C reaches the whole process group: the driver stops the workers itself.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # a driver killed outright (SIGKILL, the OOM killer) takes its workers along
    die_with_parent(parent)
    try:
        while True:
            try:
                task = conn.recv()
            except (EOFError, OSError):
                return
            if task is None:
                return
            plan, index, provenance = task
            try:
                msg: tuple = ("done", index, simulate_chunk(plan, index, provenance))
            except Exception as e:
                tb = "".join(traceback.format_exception(e))
                try:
                    exc = pickle.dumps(e)
                except Exception:
                    exc = None
                msg = ("error", index, (exc, tb))
            try:
                conn.send(msg)
            except OSError:  # the driver is gone
                return
            del msg
    finally:
        close_simulator()


def _start_worker(ctx: Any) -> _Worker:
    """A new spawned worker with its own pipe (OSError if it could not be started)."""
    mine, theirs = ctx.Pipe(duplex=True)
    process = ctx.Process(target=_pool_worker, args=(theirs, os.getpid()), daemon=True, name="whyfail-simulate-worker")
    try:
        process.start()
    except BaseException:
        mine.close()
        raise
    finally:
        # Only the worker holds its end now: once it dies, a read here ends at once.
        theirs.close()
    return _Worker(process, mine)


def _end_worker(process: Any, grace: float) -> int | None:
    """Wait up to `grace` s for a worker process to exit, then kill it; its exit code."""
    process.join(grace)
    if process.exitcode is None:
        process.kill()
        process.join(_EXIT_GRACE)
    return process.exitcode


def _remote_error(payload: tuple[bytes | None, str]) -> BaseException:
    """The exception a worker's chunk raised, its traceback as the cause."""
    data, tb = payload
    try:
        exc = pickle.loads(data) if data is not None else None
    except Exception:
        exc = None
    if not isinstance(exc, BaseException):
        last = tb.strip().splitlines()[-1] if tb.strip() else "unknown error"
        exc = SimulationError(f"a simulate worker failed: {last}")
    exc.__cause__ = _RemoteTraceback(tb)
    return exc


def _iter_pool(
    plan: RunPlan, todo: list[int], provenance: dict[str, str], workers: int, retries: int = 2
) -> Iterator[ChunkResult]:
    """Run chunks on `workers` spawned processes, yielding each finished chunk.

    Each worker has its own pipe and runs one chunk at a time (memory stays flat with the
    trial count). A worker that dies (SIGKILL, the OOM killer, a segfault in the physics
    engine), at whatever moment, is replaced and the chunk it was given is retried (the
    death counts against that chunk); a result it sent whole before dying is kept; the other
    workers run on. After `retries` retries of one chunk, SimulationError names it and its
    trial range; complete chunks are yielded first. A Python error in a chunk is raised
    here, with the worker's traceback as its cause.
    """
    # spawn: workers start without the parent's state (no pybullet client, no threads).
    ctx = get_context("spawn")
    queue = deque(todo)
    deaths: dict[int, int] = {}  # chunk -> times the worker running it died
    pool: list[_Worker] = []  # the workers with a chunk
    idle: list[_Worker] = []  # alive, waiting for a chunk
    stopping: list[Any] = []  # processes told to stop
    finished: list[ChunkResult] = []

    failure: BaseException | None = None

    def died(index: int, who: str) -> None:
        nonlocal failure
        deaths[index] = deaths.get(index, 0) + 1
        if deaths[index] > retries:
            failure = SimulationError(
                f"{plan.task}: {_chunk_range(plan, index)}: the worker process simulating it died "
                f"{deaths[index]} times (killed, or crashed in the physics engine); gave up after "
                f"{retries} retr{'y' if retries == 1 else 'ies'} (simulate.retries). The complete "
                f"chunks in the folder are kept; a re-run resumes from them"
            )
            return
        log.warning(
            "%s: %s died while simulating %s; starting a new worker, retry %d of %d",
            plan.task, who, _chunk_range(plan, index), deaths[index], retries,
        )
        queue.appendleft(index)

    def give(w: _Worker) -> None:
        w.index = queue.popleft()
        pool.append(w)
        with contextlib.suppress(OSError):  # it died: its sentinel tells at the next wait
            w.conn.send((plan, w.index, provenance))

    try:
        while True:
            # Every chunk left goes to an idle worker, else to a new one (up to `workers`).
            while queue and idle and failure is None:
                w = idle.pop()
                if w.process.exitcode is None:
                    give(w)
                else:
                    w.conn.close()
                    log.warning("%s: worker pid %d%s died after sending its chunk (nothing lost)",
                                plan.task, w.process.pid, _exit_words(_end_worker(w.process, 0)))
            while queue and len(pool) < workers and failure is None:
                try:
                    w = _start_worker(ctx)
                except OSError as e:  # e.g. the new process died before it read its start-up data
                    died(queue.popleft(), f"a new worker ({type(e).__name__}: {e})")
                    continue
                give(w)
            # Workers still idle have nothing left to do: they stop (closing their simulator).
            for w in idle:
                with contextlib.suppress(OSError):
                    w.conn.send(None)
                w.conn.close()
                stopping.append(w.process)
            idle.clear()
            # Results are handed on only now, so each worker already has its next chunk; the
            # complete ones are handed on before a failure is raised.
            while finished:
                yield finished.pop(0)
            if failure is not None:
                raise failure
            if not pool:
                break
            ready = set(wait_any([w.conn for w in pool] + [w.process.sentinel for w in pool]))
            for w in list(pool):
                dead = w.process.sentinel in ready
                if not dead and w.conn not in ready:
                    continue
                code = None
                if dead:
                    # Reaped first: a dying process closes its sentinel and its pipe one after
                    # the other; once reaped, every descriptor of it is closed.
                    code = _end_worker(w.process, _EXIT_GRACE)
                msg = None
                try:
                    # A dead worker's pipe reads its last complete message, else end of file
                    # (also half-way through a message): never a wait.
                    if w.conn.poll():
                        msg = w.conn.recv()
                except (EOFError, OSError):
                    msg = None
                if msg is not None:
                    kind, index, payload = msg
                    pool.remove(w)
                    w.index = None
                    if kind == "error":
                        failure = failure or _remote_error(payload)
                    else:
                        finished.append(payload)
                    if not dead:
                        idle.append(w)
                        continue
                # The worker died (its sentinel, or the end of its pipe), after its result if
                # it had sent one.
                if w in pool:
                    pool.remove(w)
                w.conn.close()
                if not dead:
                    code = _end_worker(w.process, _EXIT_GRACE)
                who = f"worker pid {w.process.pid}{_exit_words(code)}"
                if w.index is not None:
                    died(w.index, who)
                else:
                    log.warning("%s: %s died after sending its chunk (nothing lost)", plan.task, who)
    finally:
        for w in pool + idle:
            if w.index is not None and w.process.exitcode is None:
                w.process.terminate()  # mid-chunk: the run is failing or was stopped
            w.conn.close()  # an idle worker sees the end of its pipe and exits
        for p in [w.process for w in pool + idle] + stopping:
            _end_worker(p, _EXIT_GRACE)


def _iter_ray(
    plan: RunPlan, todo: list[int], provenance: dict[str, str], workers: int, retries: int = 2
) -> Iterator[ChunkResult]:
    """Run chunks as Ray tasks (at most `cluster.window` in flight), yielding each as it
    finishes; Ray retries a chunk whose worker or node died `retries` times."""
    from pipeline import cluster

    with cluster.connected() as ray:
        # max_retries: re-run on a worker or node death only (retry_exceptions stays off, so a
        # Python error in a chunk is raised at once).
        task = ray.remote(num_cpus=1, max_retries=retries)(simulate_chunk)
        pending = iter(todo)
        running = {task.remote(plan, index, provenance): index
                   for index in islice(pending, cluster.window(ray, workers))}
        try:
            while running:
                done, _ = ray.wait(list(running), num_returns=1)
                index = running.pop(done[0])
                for nxt in islice(pending, 1):
                    running[task.remote(plan, nxt, provenance)] = nxt
                try:
                    result = cluster.get(ray, done[0], f"{plan.task}: {_chunk_range(plan, index)}", retries)
                except SimulationError as e:
                    raise SimulationError(f"{e}. The complete chunks in the folder are kept; a re-run resumes "
                                          "from them") from None
                yield result
        finally:
            for ref in running:
                with contextlib.suppress(Exception):
                    ray.cancel(ref, force=True)


# The lock file of a folder a simulate run is writing (pipeline.runs.LOCK_FILE): JSON {"pid",
# "host"} of the owner, held with flock(2) for the run, so the kernel releases it when the
# owner dies, however it dies; tabulate refuses a folder whose lock is held.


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
        from pipeline.cluster import import_ray

        import_ray()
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
    # --overwrite: another run's chunks go before anything is written, so that an interrupted
    # run leaves a folder of this run's chunks alone (incomplete, which tabulate refuses),
    # never two runs mixed.
    for c in checks:
        if c.status == "other" or (c.status == "damaged" and c.index >= plan.n_chunks):
            log.warning("%s: removing (%s: %s)", c.path, c.status, c.reason)
            c.path.unlink()
    for c in checks:
        if c.status == "complete":
            done.add(c.index)
            summary.trials += c.trials
            summary.successes += c.successes
            summary.capped += c.capped
            summary.chunks_resumed += 1
        elif c.status in ("damaged", "stale"):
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
        done.add(res.index)
        if progress:
            progress(res.trials)
    summary.seconds = time.perf_counter() - t0
    check_complete(plan, out_dir, done)
    return summary


def check_complete(plan: RunPlan, out_dir: Path, done: set[int]) -> None:
    """SimulationError naming every chunk of `plan` that is not in `out_dir`, with its trial
    range: never handed back by the executor (`done`), or gone from the folder since. The
    complete chunks stay; a re-run resumes and simulates only the missing ones."""
    missing = [i for i in range(plan.n_chunks) if i not in done or not (out_dir / schema.chunk_name(i)).is_file()]
    if missing:
        shown = "; ".join(_chunk_range(plan, i) for i in missing[:10])
        more = f"; and {len(missing) - 10} more" if len(missing) > 10 else ""
        raise SimulationError(
            f"{plan.task}: the run is incomplete: {len(missing)} of {plan.n_chunks} chunks missing from "
            f"{out_dir}: {shown}{more}. The complete chunks are kept; run the same command again to "
            "simulate the missing ones"
        )
