"""Worker processes end with their command: SIGTERM unwinds it, SIGKILL of the driver takes
its workers along (real processes, real pybullet, real chunk files)."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pipeline import schema
from pipeline.simulate import LOCK_FILE

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc, uses prctl")

CLI = "import sys; from pipeline.cli import main; sys.exit(main(sys.argv[1:]))"


def children(pid: int) -> list[int]:
    """Live processes whose parent is `pid` (from /proc)."""
    out = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        # pid (comm) state ppid ...: comm may hold spaces, so split after its ")"
        fields = stat[stat.rindex(")") + 2:].split()
        if int(fields[1]) == pid and fields[0] != "Z":
            out.append(int(entry.name))
    return out


def alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat[stat.rindex(")") + 2] != "Z"


def wait_for(cond, timeout: float, what: str) -> None:
    end = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > end:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.05)


def kill_all(pids: list[int]) -> None:
    for pid in pids:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)


def spawned_workers(pid: int, n: int) -> list[int]:
    """The `n` spawned worker processes of `pid` (multiprocessing's resource tracker aside)."""
    def workers() -> list[int]:
        return [c for c in children(pid) if b"spawn_main" in Path(f"/proc/{c}/cmdline").read_bytes()]
    wait_for(lambda: len(workers()) >= n, 60, f"{n} workers of {pid}")
    return workers()


def assert_killing_takes_the_workers(parent: subprocess.Popen, settle: float) -> None:
    """SIGKILL `parent` once its two spawned workers run (and `settle` s more): the workers
    must end within 10 s."""
    workers: list[int] = []
    try:
        workers = spawned_workers(parent.pid, 2)
        time.sleep(settle)
        parent.kill()
        parent.wait(10)
        wait_for(lambda: not any(alive(w) for w in workers), 10, "the workers to end")
    finally:
        parent.kill()
        kill_all(workers)  # orphans, should the check above have failed


def test_map_in_order_workers_die_with_a_killed_parent(tmp_path):
    # a parent running two long jobs on two spawned workers, then SIGKILLed: the kernel ends
    # the workers too (without die_with_parent they sleep on for a minute)
    code = ("import time; from pipeline.progress import map_in_order; "
            "map_in_order(time.sleep, [(60,), (60,)], workers=2)")
    assert_killing_takes_the_workers(subprocess.Popen([sys.executable, "-c", code], cwd=tmp_path), settle=0.0)


def _simulate(tmp_path: Path, trials: int, chunk: int) -> subprocess.Popen:
    env = {**os.environ, "CI": "true"}
    return subprocess.Popen(
        [sys.executable, "-c", CLI, "simulate", "sphere_dropping", "--trials", str(trials), "--chunk-size", str(chunk),
         "--workers", "2", "--out", str(tmp_path / "rec")],
        cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )


def test_sigterm_unwinds_simulate_its_workers_and_its_lock(tmp_path):
    run = _simulate(tmp_path, 6000, 1500)
    try:
        workers = spawned_workers(run.pid, 2)
        time.sleep(1.0)  # the workers are inside their first chunks
        run.send_signal(signal.SIGTERM)
        out, err = run.communicate(timeout=60)
    finally:
        run.kill()
    assert run.returncode == 143, err
    assert "whyfail simulate: terminated (SIGTERM)" in err
    wait_for(lambda: not any(alive(w) for w in workers), 10, "the workers to end")
    rec = tmp_path / "rec"
    assert not (rec / LOCK_FILE).exists()
    assert [p.name for p in rec.iterdir() if p.name.endswith(".tmp") or ".tmp" in p.name] == []
    # the next run resumes: whatever chunks were written are complete, the rest is simulated
    done = subprocess.run([sys.executable, "-c", CLI, "simulate", "sphere_dropping", "--trials", "6000",
                           "--chunk-size", "1500", "--workers", "2", "--out", str(rec)],
                          cwd=tmp_path, env={**os.environ, "CI": "true"}, capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr
    assert "6000 trials" in done.stdout
    assert len(list(rec.glob(schema.CHUNK_GLOB))) == 4


def test_a_killed_simulate_driver_takes_its_workers_along(tmp_path):
    assert_killing_takes_the_workers(_simulate(tmp_path, 6000, 3000), settle=1.0)
