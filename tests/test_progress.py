"""Progress bars: drawn on a terminal (a real pseudo-terminal here), never without one or in CI."""

import os
import select
import subprocess
import sys
import time

import pyarrow.parquet as pq
import pytest

from pipeline.progress import show_progress
from pipeline.tasks import load_task
from planted import cube_frame, to_arrow

CUBE = load_task("cube_stacking")


@pytest.fixture(scope="module")
def table(tmp_path_factory):
    path = tmp_path_factory.mktemp("progress") / "trials.parquet"
    pq.write_table(to_arrow(cube_frame(3000, seed=8), CUBE), path)
    return path


def _learn_cmd(table, out):
    return [sys.executable, "-c", "import sys; from pipeline.cli import main; sys.exit(main())", "learn", str(table), "--out", str(out)]


def _env(**extra):
    env = {k: v for k, v in os.environ.items() if k not in ("CI", "WHYFAIL_PROGRESS")}
    return {**env, **extra}


def _run_in_pty(cmd, env, timeout=180.0):
    """Run `cmd` with stdin, stdout and stderr on a new pseudo-terminal; (exit code, output)."""
    import pty  # noqa: F401 (POSIX only; os.openpty is its primitive)

    master, slave = os.openpty()
    proc = subprocess.Popen(cmd, stdin=slave, stdout=slave, stderr=slave, env=env, close_fds=True)
    os.close(slave)
    out, deadline = b"", time.monotonic() + timeout
    try:
        while time.monotonic() < deadline:
            ready, _, _ = select.select([master], [], [], 1.0)
            if ready:
                try:
                    data = os.read(master, 65536)
                except OSError:  # EIO: the child closed the terminal
                    break
                if not data:
                    break
                out += data
            elif proc.poll() is not None:
                break
        rc = proc.wait(timeout=max(1.0, deadline - time.monotonic()))
    finally:
        if proc.poll() is None:
            proc.kill()
        os.close(master)
    return rc, out.decode("utf-8", "replace")


def test_learn_draws_bars_on_a_terminal(table, tmp_path):
    rc, out = _run_in_pty(_learn_cmd(table, tmp_path / "m"), _env())
    assert rc == 0, out
    assert "cube_stacking: read: 100%" in out and "3000/3000" in out
    assert "cube_stacking: 10-fold CV: 100%" in out and "10/10" in out


def test_no_bar_in_ci_even_on_a_terminal(table, tmp_path):
    rc, out = _run_in_pty(_learn_cmd(table, tmp_path / "m"), _env(CI="true"))
    assert rc == 0, out
    assert "%|" not in out and "10/10" not in out
    assert "10-fold CV: pred" in out  # the log line still shows: the output was captured


def test_no_bar_without_a_terminal(table, tmp_path):
    r = subprocess.run(_learn_cmd(table, tmp_path / "m"), env=_env(), capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr
    assert "%|" not in r.stderr and "10/10" not in r.stderr and "\r" not in r.stderr
    assert "10-fold CV: pred" in r.stderr


def test_show_progress_rules(monkeypatch):
    class Tty:
        def isatty(self):
            return True

    class Pipe:
        def isatty(self):
            return False

    monkeypatch.delenv("CI", raising=False)
    monkeypatch.delenv("WHYFAIL_PROGRESS", raising=False)
    assert show_progress(Tty()) and not show_progress(Pipe())
    for ci in ("true", "1", "yes", "TRUE"):
        monkeypatch.setenv("CI", ci)
        assert not show_progress(Tty())
    monkeypatch.setenv("CI", "false")
    assert show_progress(Tty())
    monkeypatch.setenv("WHYFAIL_PROGRESS", "1")
    assert show_progress(Pipe())
    monkeypatch.setenv("WHYFAIL_PROGRESS", "0")
    assert not show_progress(Tty())
