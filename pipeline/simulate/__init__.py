"""The simulate stage's run logic: plan a run as chunks of trials (`plan`), simulate a chunk into
one MCAP file's bytes (`chunk`), find the chunks a folder already holds (`folder`: resume, the
lock, the final check), and run the missing ones in-process, on the process pool
(pipeline.workers.Pool) or as Ray tasks (pipeline.cluster).

Trial k of a run depends on (task, physics profile, seed, k) alone: its randomness is
`trial_rng(seed, k)` and each worker runs trials in a fresh-per-trial scene, so the set of
trial messages is the same whatever the number of workers or the chunk size.
"""

from __future__ import annotations

import contextlib
import logging
import os
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from itertools import islice
from pathlib import Path

from pipeline import schema
from pipeline.atomic import atomic_path
from pipeline.errors import ParamsError, SimulationError
from pipeline.runs import LOCK_FILE
from pipeline.simulate.chunk import (  # noqa: F401 - the private names for tests and benchmarks
    ChunkResult,
    _records,
    _records_for,
    close_simulator,
    message_maker,
    run_metadata_for,
    simulate_chunk,
    trial_message,
)
from pipeline.simulate.folder import (  # noqa: F401
    ChunkCheck,
    _lock_owner,
    check_complete,
    check_folder,
    folder_lock,
    remove_leftovers,
    scan_trial_messages,
)
from pipeline.simulate.plan import (
    EXECUTORS,
    TRAJECTORY_MODES,
    RunPlan,
    _chunk_range,
    make_plan,
    physics_dict,
    with_ranges,
)
from pipeline.workers import RETRIES, Pool, _RemoteTraceback  # noqa: F401 - tests use the private name

log = logging.getLogger(__name__)

__all__ = [
    "EXECUTORS", "LOCK_FILE", "TRAJECTORY_MODES", "ChunkCheck", "ChunkResult", "RunPlan", "RunSummary",
    "check_complete", "check_folder", "close_simulator", "default_workers", "folder_lock", "make_plan",
    "message_maker", "physics_dict", "remove_leftovers", "run_metadata_for", "run_simulation",
    "scan_trial_messages", "simulate_chunk", "trial_message", "with_ranges",
]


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


def _iter_pool(
    plan: RunPlan, todo: list[int], provenance: dict[str, str], workers: int, retries: int = RETRIES
) -> Iterator[ChunkResult]:
    """Run chunks on `workers` spawned processes (pipeline.workers.Pool), yielding each as it
    finishes. A worker that dies (SIGKILL, the OOM killer, a segfault in the physics engine) is
    replaced and its chunk retried; after `retries` retries of one chunk, SimulationError names
    it and its trial range, complete chunks yielded first. A Python error in a chunk is raised
    here, with the worker's traceback as its cause."""

    def gave_up(i: int, deaths: int, retries: int, unfinished: int, jobs: int) -> SimulationError:
        return SimulationError(
            f"{plan.task}: {_chunk_range(plan, todo[i])}: the worker process simulating it died "
            f"{deaths} times (killed, or crashed in the physics engine); gave up after "
            f"{retries} retr{'y' if retries == 1 else 'ies'} (simulate.retries). The complete "
            f"chunks in the folder are kept; a re-run resumes from them"
        )

    with Pool(workers, retries, finalizer=close_simulator, gave_up=gave_up, unit="chunk", prefix=f"{plan.task}: ",
              describe=lambda i: f"simulating {_chunk_range(plan, todo[i])}", log=log) as pool:
        for _, result in pool.run(simulate_chunk, [(plan, index, provenance) for index in todo]):
            yield result


def _iter_ray(
    plan: RunPlan, todo: list[int], provenance: dict[str, str], workers: int, retries: int = RETRIES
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
                    result = cluster.get(ray, done[0], f"{plan.task}: {_chunk_range(plan, index)}", retries,
                                         "simulate.retries")
                except SimulationError as e:
                    raise SimulationError(f"{e}. The complete chunks in the folder are kept; a re-run resumes "
                                          "from them") from None
                yield result
        finally:
            for ref in running:
                with contextlib.suppress(Exception):
                    ray.cancel(ref, force=True)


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
    retries: int = RETRIES,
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
