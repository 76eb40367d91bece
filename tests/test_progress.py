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


def _run_in_pty(cmd, env, timeout=180.0, stdout=None, cwd=None):
    """Run `cmd` with stdin, stdout and stderr on a new pseudo-terminal (stdout into the open
    file `stdout` if given); (exit code, what the terminal received)."""
    import pty  # noqa: F401 (POSIX only; os.openpty is its primitive)

    master, slave = os.openpty()
    proc = subprocess.Popen(cmd, stdin=slave, stdout=stdout or slave, stderr=slave, env=env, close_fds=True, cwd=cwd)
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


# --- the long stages on small inputs: prevent, sim2real, review ----------------------------
WHYFAIL = [sys.executable, "-c", "import sys; from pipeline.cli import main; sys.exit(main())"]


@pytest.fixture(scope="module")
def stage_inputs(tmp_path_factory):
    """A cube model (planted rows), a trials table with real rows at 8 points of one robot,
    and 40 simulated trials (pybullet, MCAP, Parquet) with their trajectories."""
    import pandas as pd
    import yaml

    from pipeline.causal.model import fit_model
    from pipeline.cli import main
    from planted import write_trials

    root = tmp_path_factory.mktemp("stages")
    sim = cube_frame(3000, seed=8)
    fit_model(sim, CUBE).save(root / "model")
    real = cube_frame(24, seed=9)
    grid = [(x, y, d) for x in (0.0, 0.01) for y in (0.0, 0.01) for d in (0.005, 0.05)]
    real[["xOff", "yOff", "dropOff"]] = [grid[i % 8] for i in range(24)]
    real = real.assign(source="real", robot="tiago", trial_id=[f"real-{i}" for i in range(24)])
    write_trials(root / "trials.parquet", pd.concat([sim, real], ignore_index=True), CUBE)
    assert main(["simulate", "cube_stacking", "--trials", "40", "--out", str(root / "rec"), "--workers", "1",
                 "--trajectories", "all"]) == 0
    assert main(["tabulate", str(root / "rec"), "--out", str(root / "data")]) == 0
    ids = pd.read_parquet(root / "data" / "trials.parquet")["trial_id"].head(3).tolist()
    (root / "params.yaml").write_text(yaml.safe_dump({
        "prevent": {"resamples": 50},
        "advise": {"min_support": 5},
        "sim2real": {"resamples": 100, "sim_trials_per_point": 2, "adapted": False},
        "review": {"replay_hz": 60.0, "rate_hz": 15.0},
    }))
    return root, ids


def _stage_case(name, root, ids, out):
    """(command, [(bar description, total, unit)], the output files) of a stage on small inputs."""
    model, params = str(root / "model"), str(root / "params.yaml")
    if name.startswith("prevent"):
        # 6 episodes in each of 2 physics profiles: 2 parts, run on 2 worker processes (or, in
        # one process, the bar advancing episode by episode).
        workers = "1" if name == "prevent_in_one_process" else "2"
        return ([*WHYFAIL, "prevent", model, "--episodes", "6", "--workers", workers, "--params", params,
                 "--out", str(out / "prevention.json")], [("prevent", 12, "episode")], ["prevention.json"])
    if name == "sim2real":
        # The task twice: 2 tasks on 2 worker processes.
        pair = [model, str(root / "trials.parquet")]
        return ([*WHYFAIL, "sim2real", *pair, *pair, "--workers", "2", "--params", params, "--out", str(out / "m")],
                [("sim2real", 2, "task")], ["m/sim2real.json", "m/sim2real_cube_stacking.csv"])
    assert name == "review"
    trials = [a for i in ids for a in ("--trial", i)]
    return ([*WHYFAIL, "review", model, "--data", str(root / "data"), *trials, "--params", params,
             "--save", str(out / "r.rrd")],
            [("cube_stacking: replay", 3, "trial"), ("cube_stacking: write r.rrd", 3, "trial")], ["r.rrd"])


def _same_output(name, a, b, files):
    """The files two runs wrote are the same (an .rrd: the same content, rerun's ids aside)."""
    for f in files:
        if f.endswith(".rrd"):
            from pipeline.review.digest import rrd_content

            assert rrd_content(a / f) == rrd_content(b / f), f
        else:
            assert (a / f).read_bytes() == (b / f).read_bytes(), f"{name}: {f} differs with the bar on"


def _last_line(out, desc):
    lines = [x for x in out.replace("\r", "\n").split("\n") if x.startswith(desc + ":")]
    assert lines, f"no bar {desc!r} drawn:\n{out}"
    return lines[-1]


@pytest.mark.parametrize("name", ["prevent", "prevent_in_one_process", "sim2real", "review"])
def test_long_stage_bars_count_their_units_and_change_no_output(name, stage_inputs, tmp_path):
    root, ids = stage_inputs
    on, off = tmp_path / "on", tmp_path / "off"
    cmd, bars, files = _stage_case(name, root, ids, on)
    on.mkdir()
    with open(tmp_path / "stdout_on", "wb") as so:
        rc, term = _run_in_pty(cmd, _env(), stdout=so, cwd=tmp_path)
    assert rc == 0, term
    for desc, total, unit in bars:
        last = _last_line(term, desc)
        assert "100%" in last and f"| {total}/{total} {unit} [" in last, last
    stdout_on = (tmp_path / "stdout_on").read_bytes()
    assert b"\r" not in stdout_on and b"%|" not in stdout_on
    # The same command, stderr a pipe: no bar, and the same outputs byte for byte.
    cmd, _, _ = _stage_case(name, root, ids, off)
    off.mkdir()
    r = subprocess.run(cmd, env=_env(), capture_output=True, timeout=180, cwd=tmp_path)
    assert r.returncode == 0, r.stderr.decode()
    assert b"%|" not in r.stderr and b"\r" not in r.stderr and b" episode [" not in r.stderr
    assert r.stdout.replace(bytes(off), bytes(on)) == stdout_on
    _same_output(name, on, off, files)


@pytest.mark.parametrize("name", ["prevent", "sim2real", "review"])
def test_long_stage_draws_no_bar_in_ci_on_a_terminal(name, stage_inputs, tmp_path):
    root, ids = stage_inputs
    cmd, bars, _ = _stage_case(name, root, ids, tmp_path)
    cmd = ["1" if a == "2" and b == "--workers" else a for b, a in zip(["", *cmd], cmd)]  # in one process: faster
    rc, term = _run_in_pty(cmd, _env(CI="true"), cwd=tmp_path)
    assert rc == 0, term
    assert "%|" not in term and "\r" not in term.replace("\r\n", "\n")
    for desc, total, unit in bars:
        assert f"{total}/{total} {unit}" not in term


def test_prevent_episodes_advance_one_by_one(stage_inputs):
    from pipeline.cli.predict import Params, make_advisor
    from pipeline.prevent import run_episodes
    from pipeline.sim import resolve_profile

    root, _ = stage_inputs
    advisor = make_advisor(str(root / "model"), Params(min_support=5))
    calls = []
    eps = run_episodes(CUBE, advisor, resolve_profile("default", CUBE.name), range(3, 6), 1000, progress=calls.append)
    assert calls == [1, 1, 1] and len(eps) == 3


def test_bar_shows_under_dvc_repro_on_a_terminal(stage_inputs, tmp_path):
    """`dvc repro` hands the stage's command the terminal: the stage's bar shows there."""
    import yaml

    root, _ = stage_inputs
    (tmp_path / "run.py").write_text("import sys\nfrom pipeline.cli import main\nsys.exit(main())\n")
    cmd = (f"{sys.executable} run.py prevent {root / 'model'} --episodes 3 --workers 1 "
           f"--params {root / 'params.yaml'} --out out.json")
    (tmp_path / "dvc.yaml").write_text(yaml.safe_dump({"stages": {"prevent": {"cmd": cmd, "outs": ["out.json"]}}}))
    r = subprocess.run([sys.executable, "-m", "dvc", "init", "--no-scm", "-q"], cwd=tmp_path, env=_env(),
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    rc, term = _run_in_pty([sys.executable, "-m", "dvc", "repro"], _env(), cwd=tmp_path)
    assert rc == 0, term
    assert "100%" in _last_line(term, "prevent") and "| 6/6 episode [" in _last_line(term, "prevent")
    assert (tmp_path / "out.json").exists()


def test_map_in_order_keeps_the_jobs_order_and_reports_each_job_once():
    from pipeline.progress import map_in_order

    # job 0 takes far longer than the others, so on two workers it finishes last
    jobs = [(range(20_000_000),), (range(10),), (range(20),), (range(30),)]
    want = [sum(*j) for j in jobs]
    for workers in (1, 2):
        seen: list[int] = []
        assert map_in_order(sum, jobs, workers, seen.append) == want
        assert sorted(seen) == [0, 1, 2, 3]
    assert seen[-1] == 0  # finished last on the pool: the results were still put back in order


@pytest.mark.parametrize("ordered", ["map_in_order", "imap_in_order"])
def test_a_worker_that_dies_is_a_named_error(ordered):
    """A worker killed mid-run (here it exits at once, as under SIGKILL or the OOM killer) is
    replaced and its job run again; a job that kills every worker it is given is, once its
    retries are spent, a WorkerDiedError (exit 2 in the CLI) naming it."""
    import pipeline.progress as progress
    from pipeline.errors import WhyfailError, WorkerDiedError
    from pipeline.workers import RETRIES

    jobs = [("2",), ("__import__('os')._exit(9)",), ("3",)]
    with pytest.raises(WorkerDiedError, match=r"a worker process died .* with [123] of 3 jobs unfinished") as e:
        out = getattr(progress, ordered)(eval, jobs, 2)
        list(out)
    assert isinstance(e.value, WhyfailError)
    assert f"{RETRIES + 1} time(s) running job 2 of 3, gave up after {RETRIES} retries" in str(e.value)
    # the same jobs without the dying one run to the end, in order
    assert list(getattr(progress, ordered)(eval, [jobs[0], jobs[2]], 2)) == [2, 3]
