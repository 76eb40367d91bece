"""The simulate stage's process pool: one pipe a worker, a dead worker replaced and its chunk
retried, never a hang."""

from __future__ import annotations

import contextlib
import logging
import os
import pickle
import signal
import traceback
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass
from multiprocessing import get_context
from multiprocessing.connection import wait as wait_any
from typing import Any

from pipeline.errors import SimulationError
from pipeline.simulate.chunk import ChunkResult, close_simulator, simulate_chunk
from pipeline.simulate.plan import RunPlan, _chunk_range
from pipeline.workers import die_with_parent

log = logging.getLogger("pipeline.simulate")

# The process pool.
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
