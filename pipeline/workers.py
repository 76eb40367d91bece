"""Worker processes that end with the command that started them, and a command that ends
cleanly on SIGTERM.

A `kill PID`, a job scheduler's time limit or `dvc exp` stopping a stage sends SIGTERM to the
command's process alone. By default Python dies at once: no `finally` runs, so a pool's
workers live on, orphaned, until their chunk is done, and the folder lock stays. The CLI turns
SIGTERM into `Terminated` (the command unwinds like Ctrl-C, exit 143), and every worker asks
the kernel to kill it when its parent dies (Linux `prctl(PR_SET_PDEATHSIG)`), which also
covers a driver killed with SIGKILL.
"""

from __future__ import annotations

import contextlib
import functools
import os
import signal
import sys
import threading
from collections.abc import Callable, Iterator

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


def spawn_pool(workers: int):
    """A pool of `workers` spawned processes that end with this one (`die_with_parent`): the
    pool of every parallel stage but simulate (which has its own, pipeline/simulate/pool.py)."""
    import concurrent.futures as cf
    import multiprocessing as mp

    return cf.ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"),
                                  initializer=die_with_parent, initargs=(os.getpid(),))


def worker_died(unfinished: int, jobs: int) -> Exception:
    """The error of a pool whose worker process died (concurrent.futures' BrokenProcessPool)."""
    from pipeline.errors import WorkerDiedError

    return WorkerDiedError(
        f"a worker process died (killed by a signal, or out of memory) with {unfinished} of "
        f"{jobs} jobs unfinished; the command did not finish: run it again (--workers 1 runs in "
        "this process)"
    )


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
