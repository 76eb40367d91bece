"""Progress bars for the stages: a tqdm bar on stderr when it is a terminal, nothing otherwise.

A bar shows when stderr is a TTY and the environment is not CI (`CI` set to 1/true/yes, as
GitHub Actions, GitLab and most CI services set it); `WHYFAIL_PROGRESS=1` forces it on and
`WHYFAIL_PROGRESS=0` off. `dvc repro` runs a stage's command with the terminal's stderr, so
the bars show there too. Nothing a bar prints goes to stdout or into an output file.
"""

from __future__ import annotations

import os
import shutil
import sys
import threading
from contextlib import contextmanager
from typing import Callable, Iterable, Iterator, TypeVar

T = TypeVar("T")
_TRUE = ("1", "true", "yes", "on")


def show_progress(stream=None) -> bool:
    """Whether progress bars are drawn on `stream` (default: stderr)."""
    forced = os.environ.get("WHYFAIL_PROGRESS", "").strip().lower()
    if forced:
        return forced in _TRUE
    stream = sys.stderr if stream is None else stream
    try:
        tty = stream.isatty()
    except (AttributeError, ValueError):
        return False
    return tty and os.environ.get("CI", "").strip().lower() not in _TRUE


# tqdm's formats with the unit named after the count ("120/500 episode"), not only in the rate.
_BAR = "{l_bar}{bar}| {n_fmt}/{total_fmt} {unit} [{elapsed}<{remaining}, {rate_fmt}{postfix}]"
_COUNTER = "{desc}: {n_fmt} {unit} [{elapsed}, {rate_fmt}{postfix}]"


def _tqdm(total: int | None, desc: str, unit: str):
    from tqdm import tqdm

    # A pty without a size reports 0 x 0, and tqdm then draws nothing: fall back to 100 x 24.
    size = shutil.get_terminal_size((100, 24))
    return tqdm(total=total, desc=desc, unit=unit, smoothing=0.1, file=sys.stderr, dynamic_ncols=False,
                bar_format=_BAR if total else _COUNTER,
                ncols=size.columns if size.columns > 20 else 100, nrows=size.lines if size.lines > 2 else 24,
                mininterval=0.2, leave=True)


@contextmanager
def progress(total: int | None, desc: str, unit: str = "it") -> Iterator[Callable[[int], None]]:
    """A context giving `advance(n)`; draws a bar of `total` steps when `show_progress()`."""
    if not show_progress():
        yield lambda n=1: None
        return
    bar = _tqdm(total, desc, unit)
    # Redrawn every second between updates, so that the elapsed time moves while a long unit
    # of work (a task in a worker process) runs.
    stop = threading.Event()
    ticker = threading.Thread(target=_tick, args=(bar, stop), daemon=True)
    ticker.start()
    try:
        yield bar.update
    finally:
        stop.set()
        ticker.join()
        bar.close()


def _tick(bar, stop: threading.Event, every: float = 1.0) -> None:
    while not stop.wait(every):
        bar.refresh()


def track(items: Iterable[T], total: int | None, desc: str, unit: str = "it") -> Iterator[T]:
    """`items`, advancing a bar (when `show_progress()`) as each one is taken."""
    with progress(total, desc, unit) as advance:
        for item in items:
            yield item
            advance(1)


def map_in_order(fn: Callable[..., T], jobs: list[tuple], workers: int,
                 done: Callable[[int], None] | None = None, executor: str = "process",
                 retries: int | None = None) -> list[T]:
    """`fn(*job)` for every job, in this process (`workers` <= 1), on `workers` spawned
    processes (pipeline.workers.Pool), or as Ray tasks (`executor` "ray": pipeline.cluster);
    a job whose worker died is retried `retries` times (default pipeline.workers.RETRIES).
    The results come in the jobs' order whatever order they finish in, `done(i)` is called
    here as job i finishes (to advance a bar), and a job's error is raised as soon as it
    arrives."""
    from pipeline.workers import RETRIES, Pool

    retries = RETRIES if retries is None else retries
    if executor == "ray":
        from pipeline.cluster import map_in_order as ray_map

        return list(ray_map(fn, jobs, workers, retries, done))
    if workers <= 1:
        out = []
        for i, job in enumerate(jobs):
            out.append(fn(*job))
            if done:
                done(i)
        return out
    results: dict[int, T] = {}
    # the workers end with this process, even if it is killed (pipeline.workers)
    with Pool(min(workers, len(jobs)), retries) as pool:
        for i, result in pool.run(fn, jobs):
            results[i] = result
            if done:
                done(i)
    return [results[i] for i in range(len(jobs))]


def imap_in_order(fn: Callable[..., T], jobs: list[tuple], workers: int, ahead: int | None = None) -> Iterator[T]:
    """`fn(*job)` for every job, yielded one by one in the jobs' order: in this process
    (`workers` <= 1) or on `workers` spawned processes (pipeline.workers.Pool) with at most
    `ahead` (default 2 x workers) jobs running or done ahead of the one awaited, so memory
    holds a few results, not all. A job's error is raised when its turn comes, after every
    earlier job's result: the first error in the jobs' order, the same as in one process. A
    job whose worker died is retried (pipeline.workers.RETRIES times). Stopping early (an
    error, the caller's) ends the workers, the running jobs with them."""
    if workers <= 1:
        for job in jobs:
            yield fn(*job)
        return
    from pipeline.workers import Pool

    with Pool(min(workers, len(jobs))) as pool:
        for _, result in pool.run(fn, jobs, ordered=True, ahead=ahead):
            yield result
