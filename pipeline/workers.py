"""The process pool of every parallel stage (simulate, explain, tabulate, prevent, sim2real),
worker processes that end with the command that started them, and a command that ends cleanly
on SIGTERM.

`Pool` runs jobs on spawned worker processes, each with its own pipe, one job at a time: a
worker that dies at any moment is replaced and its job run again (`retries` times), results
come back as they finish or in the jobs' order, and the bytes a stage writes do not depend on
the number of workers (docs/workers.md).

A `kill PID`, a job scheduler's time limit or `dvc exp` stopping a stage sends SIGTERM to the
command's process alone. By default Python dies at once: no `finally` runs, so a pool's
workers live on, orphaned, until their job is done, and the folder lock stays. The CLI turns
SIGTERM into `Terminated` (the command unwinds like Ctrl-C, exit 143), and every worker asks
the kernel to kill it when its parent dies (Linux `prctl(PR_SET_PDEATHSIG)`), which also
covers a driver killed with SIGKILL.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import os
import pickle
import signal
import sys
import threading
import traceback
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from multiprocessing import get_context
from multiprocessing.connection import wait as wait_any
from typing import Any, TypeVar

T = TypeVar("T")

# prctl option: the signal a process receives when its parent dies (linux/prctl.h).
_PR_SET_PDEATHSIG = 1


class Terminated(BaseException):
    """SIGTERM reached the command (raised in its main thread, like KeyboardInterrupt)."""


@functools.cache
def _prctl():
    """libc's prctl (Linux), else None; looked up once, so that a child between fork and exec
    (`die_with_parent_preexec`) imports and loads nothing."""
    if not sys.platform.startswith("linux"):
        return None
    import ctypes

    try:
        return ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None


def die_with_parent(parent: int, sig: int = signal.SIGKILL) -> None:
    """Have the kernel send this process `sig` (SIGKILL by default) when its parent process
    `parent` dies (Linux; a no-op elsewhere). If `parent` is already gone, exit now."""
    prctl = _prctl()
    if prctl is None:
        return
    prctl(_PR_SET_PDEATHSIG, sig, 0, 0, 0)
    # the parent may have died before the call: then this process was already re-parented
    if os.getppid() != parent:
        os._exit(1)


def die_with_parent_preexec(sig: int = signal.SIGKILL) -> Callable[[], None] | None:
    """A `preexec_fn` for subprocess.Popen: the child gets `sig` when this process dies (even
    by SIGKILL); None where the kernel has no such call."""
    if _prctl() is None:
        return None
    return functools.partial(die_with_parent, os.getpid(), sig)


# The pool.
#
# Each worker has its own pipe to the driver and runs one job at a time; nothing is shared
# between workers. The driver waits on every busy worker's pipe and process sentinel together,
# so a worker that dies at any moment (starting up, mid-job, half-way through sending its
# result) breaks only its own pipe: the driver sees its sentinel, or the end of file of a
# half-sent message (only the worker holds the other end), and never blocks on it.
# concurrent.futures' pool was not kept: its workers share one result pipe, and a worker
# killed while writing its result there left a partial message that the pool's manager thread
# waited to complete forever (CPython 3.11; reproduced by SIGKILL of a simulate worker blocked
# writing its chunk), so the run hung with no error; and a worker it spawned while it tore
# down a broken pool was never stopped, and joined forever (reproduced by kills at start-up).

# Retries of a job whose worker process died, unless the command says otherwise
# (simulate.retries; Ray's max_retries in pipeline.cluster).
RETRIES = 2

# Seconds a worker told to stop (or whose pipe closed) may take to exit before it is killed.
_EXIT_GRACE = 10.0

_log = logging.getLogger("pipeline.workers")


class _RemoteTraceback(Exception):
    """A pool worker's traceback: the cause of the error its job raised."""

    def __str__(self) -> str:
        return str(self.args[0])


@dataclass
class _Worker:
    """A pool worker: its process, the driver's end of its own pipe, the job it runs."""

    process: Any
    conn: Any
    # The job it was given and has not answered yet (None: idle).
    index: int | None = None


def _error_message(index: int, e: BaseException) -> tuple:
    tb = "".join(traceback.format_exception(e))
    try:
        exc = pickle.dumps(e)
    except Exception:
        exc = None
    return ("error", index, (exc, tb))


def _pool_worker(conn: Any, parent: int, initializer: Callable | None, initargs: tuple,
                 finalizer: Callable | None) -> None:
    """A pool worker's loop: a job (index, fn, args) from `conn`, then ("done", index,
    fn(*args)) or ("error", index, (pickled exception or None, traceback)) back on it; ends on
    None, or when the driver's end closes. `finalizer()` runs as it ends."""
    # Ctrl-C reaches the whole process group: the driver stops the workers itself.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # a driver killed outright (SIGKILL, the OOM killer) takes its workers along
    die_with_parent(parent)
    try:
        if initializer is not None:
            initializer(*initargs)
        while True:
            try:
                task = conn.recv()
            except (EOFError, OSError):
                return
            if task is None:
                return
            index, fn, args = task
            try:
                msg: tuple = ("done", index, fn(*args))
            except Exception as e:
                msg = _error_message(index, e)
            try:
                conn.send(msg)
            except OSError:  # the driver is gone
                return
            except Exception as e:  # a result that cannot be pickled
                try:
                    conn.send(_error_message(index, e))
                except OSError:
                    return
            del msg
    finally:
        if finalizer is not None:
            finalizer()


def _end_worker(process: Any, grace: float) -> int | None:
    """Wait up to `grace` s for a worker process to exit, then kill it; its exit code."""
    process.join(grace)
    if process.exitcode is None:
        process.kill()
        process.join(_EXIT_GRACE)
    return process.exitcode


def _remote_error(payload: tuple[bytes | None, str]) -> BaseException:
    """The exception a worker's job raised, its traceback as the cause."""
    from pipeline.errors import WorkerError

    data, tb = payload
    try:
        exc = pickle.loads(data) if data is not None else None
    except Exception:
        exc = None
    if not isinstance(exc, BaseException):
        last = tb.strip().splitlines()[-1] if tb.strip() else "unknown error"
        exc = WorkerError(f"a worker process failed: {last}")
    exc.__cause__ = _RemoteTraceback(tb)
    return exc


def exit_words(code: int | None) -> str:
    """" (SIGKILL)" for a process killed by a signal, " (exit code 3)" for an exit, else ""."""
    if code is None or code == 0:
        return ""
    if code < 0:
        try:
            return f" ({signal.Signals(-code).name})"
        except ValueError:
            return f" (signal {-code})"
    return f" (exit code {code})"


def worker_died(index: int, deaths: int, retries: int, unfinished: int, jobs: int) -> Exception:
    """The error of a pool that gave up on job `index` (0-based) of `jobs`: its worker process
    died `deaths` times, `retries` retries."""
    from pipeline.errors import WorkerDiedError

    return WorkerDiedError(
        f"a worker process died (killed by a signal, or out of memory) {deaths} time(s) running job "
        f"{index + 1} of {jobs}, gave up after {retries} retr{'y' if retries == 1 else 'ies'}, with "
        f"{unfinished} of {jobs} jobs unfinished; the command did not finish: run it again (--workers 1 "
        "runs in this process)"
    )


class Pool:
    """`workers` spawned processes that run jobs `fn(*args)` one at a time each and end with
    this process (`die_with_parent`, even if it is killed); a context manager (leaving it ends
    every worker). `run` gives out the jobs and yields their results.

    A worker that dies (SIGKILL, the OOM killer, a segfault in a native library), at whatever
    moment, is replaced and the job it was given is run again (the death counts against that
    job); a result it sent whole before dying is kept; the other workers run on. After
    `retries` retries of one job, `gave_up(index, deaths, retries, unfinished, jobs)` (default
    `worker_died`: WorkerDiedError) is the run's error. A Python error in a job is raised in
    this process, with the worker's traceback as its cause.

    Each worker runs `initializer(*initargs)` as it starts and `finalizer()` as it ends. Idle
    workers stop as soon as a run has no job left for them, unless `keep_idle` (then they
    wait for the next run, keeping whatever their process holds, until the pool is closed).
    Log lines name a job with `describe(index)` ("running job 3 of 9"), after `prefix`.
    """

    def __init__(self, workers: int, retries: int = RETRIES, *, initializer: Callable | None = None,
                 initargs: tuple = (), finalizer: Callable | None = None, keep_idle: bool = False,
                 gave_up: Callable[..., BaseException] = worker_died, describe: Callable[[int], str] | None = None,
                 unit: str = "result", prefix: str = "", log: logging.Logger = _log):
        self.workers = max(1, workers)
        self.retries = retries
        self._init = (initializer, initargs, finalizer)
        self.keep_idle = keep_idle
        self.gave_up = gave_up
        self.describe = describe
        self.unit = unit
        self.prefix = prefix
        self.log = log
        # spawn: workers start without the parent's state (no pybullet client, no threads).
        self._ctx = get_context("spawn")
        self._busy: list[_Worker] = []  # the workers with a job
        self._idle: list[_Worker] = []  # alive, waiting for a job
        self._stopping: list[Any] = []  # processes told to stop
        self._run: object | None = None  # the run giving out jobs now

    def __enter__(self) -> "Pool":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """End every worker: one mid-job is terminated, an idle one sees the end of its pipe
        and exits; returns once all have exited."""
        busy, idle, stopping = self._busy, self._idle, self._stopping
        self._busy, self._idle, self._stopping = [], [], []
        for w in busy + idle:
            if w.index is not None and w.process.exitcode is None:
                w.process.terminate()  # mid-job: the run is failing or was stopped
            w.conn.close()
        for p in [w.process for w in busy + idle] + stopping:
            _end_worker(p, _EXIT_GRACE)

    def _start_worker(self) -> _Worker:
        """A new spawned worker with its own pipe (OSError if it could not be started)."""
        mine, theirs = self._ctx.Pipe(duplex=True)
        process = self._ctx.Process(target=_pool_worker, args=(theirs, os.getpid(), *self._init), daemon=True,
                                    name="whyfail-worker")
        try:
            process.start()
        except BaseException:
            mine.close()
            raise
        finally:
            # Only the worker holds its end now: once it dies, a read here ends at once.
            theirs.close()
        return _Worker(process, mine)

    def run(self, fn: Callable[..., T], jobs: Sequence[tuple], ordered: bool = False,
            ahead: int | None = None) -> Iterator[tuple[int, T]]:
        """(index, fn(*jobs[index])) for every job: as each finishes (a job's error raised as
        it arrives, after the results that arrived with it), or, if `ordered`, in the jobs'
        order with at most `ahead` (default 2 x workers) jobs running or done ahead of the
        one awaited (a job's error raised when its turn comes: the first in the jobs' order).
        Stopping early (an error, the caller's) ends the pool's workers."""
        if self._busy:  # an earlier run was left unfinished: its jobs' workers end
            self.close()
        me = self._run = object()  # this run owns the pool until another one starts
        total = len(jobs)
        window = (ahead or 2 * self.workers) if ordered else total
        retry: deque[int] = deque()  # jobs whose worker died, given again first
        deaths: dict[int, int] = {}  # job -> times the worker running it died
        new = 0  # the first job never given
        out = 0  # ordered: the next job to yield
        held: dict[int, tuple[bool, Any]] = {}  # ordered: job -> (ok, result or error)
        arrived: list[tuple[int, Any]] = []  # unordered: results to yield
        failure: BaseException | None = None  # unordered: the first error
        busy, idle = self._busy, self._idle
        describe = self.describe or (lambda i: f"running job {i + 1} of {total}")

        def has_job() -> bool:
            if failure is not None:
                return False
            if retry:
                return True
            return new < total and new - out < window and not any(not ok for ok, _ in held.values())

        def take_job() -> int:
            nonlocal new
            if retry:
                return retry.popleft()
            new += 1
            return new - 1

        def fail(index: int, exc: BaseException) -> None:
            nonlocal failure
            if ordered:
                held[index] = (False, exc)
            else:
                failure = failure or exc

        def died(index: int, who: str) -> None:
            deaths[index] = deaths.get(index, 0) + 1
            if deaths[index] > self.retries:
                unfinished = total - (out if ordered else done_count)
                fail(index, self.gave_up(index, deaths[index], self.retries, unfinished, total))
                return
            self.log.warning("%s%s died while %s; starting a new worker, retry %d of %d",
                             self.prefix, who, describe(index), deaths[index], self.retries)
            retry.appendleft(index)

        def give(w: _Worker, index: int) -> None:
            w.index = index
            busy.append(w)
            with contextlib.suppress(OSError):  # it died: its sentinel tells at the next wait
                w.conn.send((index, fn, jobs[index]))

        done_count = 0
        complete = False
        try:
            while True:
                # Every job that may go out goes to an idle worker, else to a new one.
                while idle and has_job():
                    w = idle.pop()
                    if w.process.exitcode is None:
                        give(w, take_job())
                    else:
                        w.conn.close()
                        self.log.warning("%sworker pid %d%s died after sending its %s (nothing lost)", self.prefix,
                                         w.process.pid, exit_words(_end_worker(w.process, 0)), self.unit)
                while has_job() and len(busy) < self.workers:
                    try:
                        w = self._start_worker()
                    except OSError as e:  # e.g. the new process died before it read its start-up data
                        died(take_job(), f"a new worker ({type(e).__name__}: {e})")
                        continue
                    give(w, take_job())
                # Idle workers with nothing left to do stop (running their finalizer).
                if failure is not None or (not self.keep_idle and not retry and new == total):
                    for w in idle:
                        with contextlib.suppress(OSError):
                            w.conn.send(None)
                        w.conn.close()
                        self._stopping.append(w.process)
                    idle.clear()
                # Results are handed on only now, so each worker already has its next job; the
                # complete ones are handed on before a failure is raised.
                if ordered:
                    while out in held:
                        ok, value = held.pop(out)
                        if not ok:
                            raise value
                        out += 1
                        yield out - 1, value
                else:
                    while arrived:
                        yield arrived.pop(0)
                    if failure is not None:
                        raise failure
                if has_job() and (idle or len(busy) < self.workers):
                    continue  # the results handed on made room for more jobs
                if not busy:
                    break
                ready = set(wait_any([w.conn for w in busy] + [w.process.sentinel for w in busy]))
                for w in list(busy):
                    dead = w.process.sentinel in ready
                    if not dead and w.conn not in ready:
                        continue
                    code = None
                    if dead:
                        # Reaped first: a dying process closes its sentinel and its pipe one
                        # after the other; once reaped, every descriptor of it is closed.
                        code = _end_worker(w.process, _EXIT_GRACE)
                    msg = None
                    try:
                        # A dead worker's pipe reads its last complete message, else end of
                        # file (also half-way through a message): never a wait.
                        if w.conn.poll():
                            msg = w.conn.recv()
                    except (EOFError, OSError):
                        msg = None
                    if msg is not None:
                        kind, index, payload = msg
                        busy.remove(w)
                        w.index = None
                        done_count += 1
                        if kind == "error":
                            fail(index, _remote_error(payload))
                        elif ordered:
                            held[index] = (True, payload)
                        else:
                            arrived.append((index, payload))
                        if not dead:
                            idle.append(w)
                            continue
                    # The worker died (its sentinel, or the end of its pipe), after its result
                    # if it had sent one.
                    if w in busy:
                        busy.remove(w)
                    w.conn.close()
                    if not dead:
                        code = _end_worker(w.process, _EXIT_GRACE)
                    who = f"worker pid {w.process.pid}{exit_words(code)}"
                    if w.index is not None:
                        died(w.index, who)
                    else:
                        self.log.warning("%s%s died after sending its %s (nothing lost)", self.prefix, who, self.unit)
            complete = True
        finally:
            if self._run is not me:
                pass  # a later run took the pool over (and ended this one's workers)
            elif not complete:
                self.close()
            else:
                for p in self._stopping:
                    _end_worker(p, _EXIT_GRACE)
                self._stopping.clear()

def _raise_terminated(signum, frame) -> None:
    raise Terminated()


@contextlib.contextmanager
def sigterm_unwinds() -> Iterator[None]:
    """While inside, SIGTERM raises `Terminated` in the main thread (so `finally` blocks and
    context managers run); the previous handler is restored on exit. Does nothing outside
    the main thread (signal handlers can only be set there)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
