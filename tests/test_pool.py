"""pipeline.workers.Pool on its own: real spawned processes, real deaths (a job that SIGKILLs
its own worker, as the OOM killer would), results in order or as they finish."""

from __future__ import annotations

import functools
import logging
import os
import re
import signal
import time
from pathlib import Path

import pytest

from pipeline.errors import WhyfailError, WorkerDiedError
from pipeline.workers import RETRIES, Pool, _RemoteTraceback


def square(x: int) -> int:
    return x * x


def die_first_times(x: int, folder: str, times: int) -> int:
    """x + 100, but the first `times` calls with this x kill their worker process (SIGKILL)."""
    marks = Path(folder) / str(x)
    marks.mkdir(exist_ok=True)
    if len(list(marks.iterdir())) < times:
        (marks / str(os.getpid())).touch()
        os.kill(os.getpid(), signal.SIGKILL)
    return x + 100


def started(x: int, folder: str) -> list[str]:
    """Mark job x started, then the jobs started so far."""
    (Path(folder) / str(x)).touch()
    time.sleep(0.5)
    return sorted(p.name for p in Path(folder).iterdir())


def mark_end(folder: str) -> None:
    (Path(folder) / f"ended-{os.getpid()}").touch()


@pytest.mark.parametrize("ordered", [False, True])
def test_results_whatever_the_number_of_workers(ordered):
    jobs = [(x,) for x in range(12)]
    for workers in (1, 2, 3):
        with Pool(workers) as pool:
            got = list(pool.run(square, jobs, ordered=ordered))
        if ordered:
            assert got == [(x, x * x) for x in range(12)]
        else:
            assert sorted(got) == [(x, x * x) for x in range(12)]


@pytest.mark.parametrize("ordered", [False, True])
def test_a_worker_that_dies_is_replaced_and_its_job_run_again(ordered, tmp_path, caplog):
    caplog.set_level(logging.WARNING, logger="pipeline.workers")
    jobs = [(x, str(tmp_path), 2 if x == 1 else 0) for x in range(4)]  # job 2 of 4 kills 2 workers
    with Pool(2) as pool:
        got = dict(pool.run(die_first_times, jobs, ordered=ordered))
    assert got == {x: x + 100 for x in range(4)}
    dead = sorted(int(p.name) for p in (tmp_path / "1").iterdir())
    assert len(dead) == 2 and not any(list((tmp_path / str(x)).iterdir()) for x in (0, 2, 3))
    # one warning a death, in order, naming the worker (either may have died first) and the job
    said = [re.fullmatch(rf"worker pid (\d+) \(SIGKILL\) died while running job 2 of 4; starting a new worker, "
                         rf"retry (\d) of {RETRIES}", r.getMessage()) for r in caplog.records]
    assert all(said) and sorted(int(m[1]) for m in said) == dead and [m[2] for m in said] == ["1", "2"]


@pytest.mark.parametrize("retries", [0, 1])
def test_a_job_whose_worker_dies_more_than_retries_times_is_a_named_error(retries, tmp_path):
    jobs = [(0, str(tmp_path), 0), (1, str(tmp_path), retries + 1), (2, str(tmp_path), 0)]
    with Pool(2, retries) as pool, pytest.raises(WorkerDiedError) as e:
        list(pool.run(die_first_times, jobs))
    assert isinstance(e.value, WhyfailError)
    word = "retry" if retries == 1 else "retries"
    assert (f"a worker process died (killed by a signal, or out of memory) {retries + 1} time(s) running job 2 of 3, "
            f"gave up after {retries} {word}, with ") in str(e.value)
    assert len(list((tmp_path / "1").iterdir())) == retries + 1
    # one retry fewer than the deaths it needs: the run ends well
    (tmp_path / "again").mkdir()
    jobs = [(0, str(tmp_path / "again"), 0), (1, str(tmp_path / "again"), retries)]
    with Pool(2, retries) as pool:
        assert sorted(pool.run(die_first_times, jobs)) == [(0, 100), (1, 101)]


def test_ordered_errors_come_in_the_jobs_order():
    # job 0 fails late, job 1 at once: job 0's error is the one raised
    with Pool(2) as pool, pytest.raises(ValueError, match="job 0 failed"):
        list(pool.run(functools.partial(fail_unless, set()), [(0, 1.0), (1, 0.0)], ordered=True))
    # job 1 fails late, job 2 at once: job 0's result comes first, then job 1's error
    got = []
    with Pool(3) as pool, pytest.raises(ValueError, match="job 1 failed") as e:
        for item in pool.run(functools.partial(fail_unless, {0}), [(0, 0.0), (1, 1.0), (2, 0.0)], ordered=True):
            got.append(item)
    assert got == [(0, 0)]
    # the worker's traceback is the cause
    assert isinstance(e.value.__cause__, _RemoteTraceback) and "in fail_unless" in str(e.value.__cause__)


def fail_unless(ok: set, x: int, delay: float) -> int:
    time.sleep(delay)
    if x in ok:
        return x
    raise ValueError(f"job {x} failed")


def test_unordered_errors_come_as_they_arrive():
    with Pool(2) as pool, pytest.raises(ValueError, match="job 2 failed"):
        list(pool.run(functools.partial(fail_unless, {0}), [(0, 0.0), (1, 5.0), (2, 0.0)]))


def test_ahead_bounds_the_jobs_given_out(tmp_path):
    # at most one job running or done ahead of the one awaited: each starts after the one before
    with Pool(2) as pool:
        got = [r for _, r in pool.run(started, [(x, str(tmp_path)) for x in range(3)], ordered=True, ahead=1)]
    assert got == [["0"], ["0", "1"], ["0", "1", "2"]]


def test_idle_workers_wait_for_the_next_run_only_if_kept(tmp_path):
    for keep in (True, False):
        folder = tmp_path / str(keep)
        folder.mkdir()
        with Pool(2, keep_idle=keep, finalizer=functools.partial(mark_end, str(folder))) as pool:
            first = {pid for _, pid in pool.run(getpid, [(0.2,)] * 4)}
            ended_between = {p.name for p in folder.iterdir()}
            second = {pid for _, pid in pool.run(getpid, [(0.2,)] * 4)}
        ended = {p.name for p in folder.iterdir()}
        assert len(first) == 2 and len(second) == 2
        if keep:
            assert second == first and ended_between == set()
        else:
            # stopped (their finalizer ran) once the first run had nothing left for them
            assert not second & first and ended_between == {f"ended-{pid}" for pid in first}
        assert ended == {f"ended-{pid}" for pid in first | second}


def getpid(delay: float) -> int:
    time.sleep(delay)
    return os.getpid()


def test_stopping_early_ends_the_running_workers(tmp_path):
    pool = Pool(2)
    run = pool.run(getpid, [(0.0,), (60.0,), (60.0,)], ordered=True)
    assert next(run)[0] == 0
    workers = [w.process for w in pool._busy]
    assert workers and all(p.is_alive() for p in workers)
    run.close()  # the caller stops: the jobs still running end with their workers
    assert not any(p.is_alive() for p in workers) and pool._busy == [] and pool._idle == []


def test_a_run_left_unfinished_does_not_disturb_the_next(tmp_path):
    with Pool(2, keep_idle=True) as pool:
        first = pool.run(getpid, [(0.0,), (60.0,), (60.0,)], ordered=True)
        next(first)
        stale = [w.process for w in pool._busy]
        # the next run ends the first one's running jobs, and gets its own results only
        assert list(pool.run(square, [(x,) for x in range(6)], ordered=True)) == [(x, x * x) for x in range(6)]
        assert stale and not any(p.is_alive() for p in stale)
        kept = [w.process for w in pool._idle]
        first.close()  # the old run, closed late, leaves the pool's workers alone
        assert kept and all(p.is_alive() for p in kept) and [w.process for w in pool._idle] == kept
