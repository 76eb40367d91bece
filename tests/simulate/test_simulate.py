"""The simulate stage: chunks read back whole, determinism across workers and chunk sizes,
resume after a real kill, refusal to mix runs, bad input. Real pybullet, real MCAP, small N."""

from __future__ import annotations

import contextlib
import json
import os
import platform
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from pipeline import schema
from tests.factories import kill_a_ray_chunk_worker
from pipeline.cli import main
from pipeline.cli.simulate import provenance
from pipeline.errors import FolderLockedError, ParamsError, RecordingError, SimulationError, SpecError
from pipeline.recording.reader import read_metadata, read_recording
from pipeline.simulate import (LOCK_FILE, _iter_pool, _RemoteTraceback, check_folder, close_simulator, folder_lock,
                               make_plan, run_simulation,
                               simulate_chunk)

CLI = "import sys; from pipeline.cli import main; sys.exit(main(sys.argv[1:]))"
# Fields that depend on where a trial sits in its file, not on the trial.
PLACEMENT = {"t_start_ns", "t_end_ns"}


def read_folder(folder: Path) -> tuple[dict[str, dict], dict]:
    """trial_id -> trial message (placement fields dropped), and trial_id -> trajectory."""
    trials, trajs = {}, {}
    for path in sorted(folder.glob(schema.CHUNK_GLOB)):
        rec = read_recording(path)  # CRCs validated
        for t in rec.trials:
            assert t["trial_id"] not in trials, f"duplicate {t['trial_id']} in {path}"
            trials[t["trial_id"]] = {k: v for k, v in t.items() if k not in PLACEMENT}
        trajs.update(rec.trajectories)
    return trials, trajs


@pytest.fixture(scope="module")
def prov():
    return provenance()


@pytest.fixture(scope="module")
def reference(tmp_path_factory, prov):
    """30 cube trials, one worker, chunks of 8, every trajectory kept."""
    out = tmp_path_factory.mktemp("ref")
    plan = make_plan("cube_stacking", 30, seed=3, chunk_size=8, trajectories="all")
    summary = run_simulation(plan, out, prov, workers=1)
    return plan, out, summary


def test_chunks_hold_exactly_n_trials_with_crcs(reference):
    plan, out, summary = reference
    files = sorted(out.glob(schema.CHUNK_GLOB))
    assert [f.name for f in files] == [schema.chunk_name(i) for i in range(4)]
    trials, trajs = read_folder(out)
    assert sorted(trials) == [plan.trial_id(k) for k in range(30)]
    assert summary.trials == summary.simulated == 30
    assert summary.successes == sum(t["onTop"] for t in trials.values())
    t = trials[plan.trial_id(0)]
    assert (t["source"], t["robot"], t["operator"], t["task"], t["seed"], t["profile"]) == (
        "sim", None, None, "cube_stacking", 3, "default"
    )
    assert t["steps"] > 0 and t["sim_seconds"] == pytest.approx(t["steps"] / 240.0)
    for v in plan.spec.variables:
        assert v.name in t
    assert -0.03 <= t["xOff"] <= 0.03 and t["colorUp"] in ("Red", "Blue", "Green", "Orange")
    # every trial kept its trajectory ("all"), both bodies, starting at release
    assert set(trajs) == set(trials)
    tr = trajs[plan.trial_id(0)]
    assert tr.bodies == ("cube_down", "cube_up") and tr.t[0] == 0.0 and len(tr) > 2
    meta = read_metadata(files[0])
    run = meta[schema.RUN_METADATA]
    assert json.loads(run["params"])["seed"] == 3
    assert run["fingerprint"] == plan.fingerprint()
    for key in ("pybullet_version", "whyfail_version"):
        assert run[key]
    # what differs between two runs of one commit goes to the side log, not the file
    for key in ("git_commit", "python_version", "created_utc", "host"):
        assert key not in run
    chunk = meta[schema.CHUNK_METADATA]
    assert (chunk["index"], chunk["trials"], chunk["first_trial_id"]) == ("0", "8", plan.trial_id(0))
    assert read_metadata(files[-1])[schema.CHUNK_METADATA]["trials"] == "6"


def test_same_trials_whatever_workers_and_chunk_size(reference, tmp_path, prov):
    plan, out, _ = reference
    other = make_plan("cube_stacking", 30, seed=3, chunk_size=7, trajectories="all")
    run_simulation(other, tmp_path, prov, workers=2)
    assert len(list(tmp_path.glob(schema.CHUNK_GLOB))) == 5
    want, want_traj = read_folder(out)
    got, got_traj = read_folder(tmp_path)
    assert got == want
    for tid, tr in want_traj.items():
        np.testing.assert_array_equal(got_traj[tid].positions, tr.positions)
        np.testing.assert_array_equal(got_traj[tid].t, tr.t)


def test_other_seed_gives_other_trials(reference, tmp_path, prov):
    plan, out, _ = reference
    run_simulation(make_plan("cube_stacking", 8, seed=4, chunk_size=8), tmp_path, prov, workers=1)
    a, _ = read_folder(out)
    b, _ = read_folder(tmp_path)
    assert [t["xOff"] for t in b.values()] != [a[plan.trial_id(k)]["xOff"] for k in range(8)]


def test_trajectory_modes(tmp_path, prov):
    plan = make_plan("cube_stacking", 24, seed=1, chunk_size=24, trajectories="failures")
    run_simulation(plan, tmp_path / "f", prov, workers=1)
    trials, trajs = read_folder(tmp_path / "f")
    assert 0 < len(trajs) < 24  # this seed has both successes and failures
    assert set(trajs) == {tid for tid, t in trials.items() if not t["onTop"]}
    assert all(t["has_trajectory"] == (not t["onTop"]) for t in trials.values())

    run_simulation(make_plan("cube_stacking", 24, seed=1, chunk_size=24, trajectories="none"), tmp_path / "n", prov, workers=1)
    none_trials, none_trajs = read_folder(tmp_path / "n")
    assert none_trajs == {} and not any(t["has_trajectory"] for t in none_trials.values())
    # outcomes do not depend on whether a trajectory was recorded
    assert {k: v["onTop"] for k, v in none_trials.items()} == {k: v["onTop"] for k, v in trials.items()}

    kept = []
    for run in ("a", "b"):
        p = make_plan("cube_stacking", 24, seed=1, chunk_size=24, trajectories="fraction", trajectory_fraction=0.5)
        run_simulation(p, tmp_path / run, prov, workers=1)
        kept.append(set(read_folder(tmp_path / run)[1]))
    assert kept[0] == kept[1] and 3 <= len(kept[0]) <= 21


def _wait_for_chunk(proc: subprocess.Popen, out: Path, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if out.exists() and any(out.glob(schema.CHUNK_GLOB)):
            return
        if proc.poll() is not None:
            raise AssertionError(f"run ended before the kill: {proc.communicate()}")
        time.sleep(0.002)
    raise AssertionError("no chunk appeared")


def test_resume_after_kill(tmp_path, prov):
    out = tmp_path / "run"
    args = ["simulate", "cube_stacking", "--trials", "1000", "--chunk-size", "20", "--seed", "5",
            "--workers", "1", "--out", str(out)]
    env = {**os.environ, "CI": "true"}
    proc = subprocess.Popen([sys.executable, "-c", CLI, *args], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    _wait_for_chunk(proc, out)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    landed = sorted(out.glob(schema.CHUNK_GLOB))
    assert 1 <= len(landed) < 50
    # what a crash can leave besides: a temporary file, and a damaged chunk (cut short)
    (out / ".chunk-000099.mcap.abc.tmp").write_bytes(b"partial")
    damaged = landed[0]
    damaged.write_bytes(damaged.read_bytes()[:500])

    assert main(args) == 0
    assert not list(out.glob(".chunk-*.tmp"))
    trials, _ = read_folder(out)
    plan = make_plan("cube_stacking", 1000, seed=5, chunk_size=20)
    assert sorted(trials) == [plan.trial_id(k) for k in range(1000)]
    # exactly the trials of an uninterrupted run (first two chunks' worth compared)
    ref = tmp_path / "ref"
    run_simulation(make_plan("cube_stacking", 40, seed=5, chunk_size=20), ref, prov, workers=1)
    want, _ = read_folder(ref)
    assert {k: trials[k] for k in want} == want


def test_dvc_stage_entry_reads_params_yaml(tmp_path, capsys):
    """stages/simulate.py as DVC runs it: params.yaml of the working folder, a spawned pool."""
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(
        {"simulate": {"trials": {"cube_stacking": 6}, "chunk_size": 3, "workers": 2, "seed": 9}}
    ))
    stage = Path(__file__).resolve().parents[2] / "stages" / "simulate.py"
    done = subprocess.run([sys.executable, str(stage), "cube_stacking", "--out", "rec"], cwd=tmp_path,
                          capture_output=True, text=True, env={**os.environ, "CI": "true"}, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "6 trials (6 simulated, 0 resumed)" in done.stdout and "2 worker(s)" in done.stdout
    # neither the stage nor its two spawned workers print pybullet's banner
    assert "pybullet build time" not in done.stdout + done.stderr
    trials, _ = read_folder(tmp_path / "rec")
    assert sorted(trials) == [f"cube_stacking-default-s9-{k:07d}" for k in range(6)]
    capsys.readouterr()
    assert main(["simulate", "--params", str(tmp_path / "params.yaml"), "cube_stacking", "--out", str(tmp_path / "rec")]) == 0
    again = capsys.readouterr().out
    assert "6 trials (0 simulated, 6 resumed)" in again and "nothing left to simulate" in again


def test_grow_then_refuse_shrink(tmp_path, prov):
    run_simulation(make_plan("cube_stacking", 10, seed=2, chunk_size=4), tmp_path, prov, workers=1)
    summary = run_simulation(make_plan("cube_stacking", 14, seed=2, chunk_size=4), tmp_path, prov, workers=1)
    # chunks 0 and 1 are kept; chunk 2 (2 trials before, 4 now) is redone; chunk 3 is new
    assert (summary.chunks_resumed, summary.chunks_written, summary.simulated) == (2, 2, 6)
    trials, _ = read_folder(tmp_path)
    assert len(trials) == 14
    with pytest.raises(RecordingError, match=r"chunk-000002\.mcap: chunk 2 lies beyond this run.s 8 trials"):
        run_simulation(make_plan("cube_stacking", 8, seed=2, chunk_size=4), tmp_path, prov, workers=1)


def test_damaged_chunk_beyond_the_run_is_removed(tmp_path, prov):
    (tmp_path / schema.chunk_name(5)).write_bytes(b"\x89MCAP0\r\n garbage")
    summary = run_simulation(make_plan("cube_stacking", 4, chunk_size=2), tmp_path, prov, workers=1)
    assert summary.chunks_written == 2
    assert sorted(p.name for p in tmp_path.glob(schema.CHUNK_GLOB)) == [schema.chunk_name(0), schema.chunk_name(1)]


def test_refuses_to_mix_params(tmp_path, prov, capsys):
    run_simulation(make_plan("cube_stacking", 6, seed=0, chunk_size=3), tmp_path, prov, workers=1)
    before = {p.name: p.read_bytes() for p in tmp_path.glob(schema.CHUNK_GLOB)}
    with pytest.raises(RecordingError, match=r"chunk-000000\.mcap.*seed: 0 in the file, 1 now"):
        check_folder(tmp_path, make_plan("cube_stacking", 6, seed=1, chunk_size=3))
    overrides = {"default": {"cube_stacking": {"friction": 0.9}}}
    with pytest.raises(RecordingError, match=r"physics\.friction: 0\.4 in the file, 0\.9 now"):
        check_folder(tmp_path, make_plan("cube_stacking", 6, chunk_size=3, physics_overrides=overrides))
    code = main(["simulate", "cube_stacking", "--trials", "6", "--chunk-size", "2", "--out", str(tmp_path)])
    assert code == 2
    err = capsys.readouterr().err
    assert "chunk-000000.mcap" in err and "chunk_size: 3 in the file, 2 now" in err
    assert {p.name: p.read_bytes() for p in tmp_path.glob(schema.CHUNK_GLOB)} == before
    # --overwrite replaces them
    assert main(["simulate", "cube_stacking", "--trials", "4", "--chunk-size", "2", "--out", str(tmp_path),
                 "--overwrite", "--workers", "1"]) == 0
    assert sorted(p.name for p in tmp_path.glob(schema.CHUNK_GLOB)) == [schema.chunk_name(0), schema.chunk_name(1)]


def _params_file(tmp_path: Path, section: dict) -> str:
    path = tmp_path / "params.yaml"
    path.write_text(yaml.safe_dump({"simulate": section}))
    return str(path)


@pytest.mark.parametrize(
    "argv, section, message",
    [
        (["simulate", "cube_stack", "--trials", "5"], None, "unknown task 'cube_stack'"),
        (["simulate", "cube_stacking", "--trials", "0"], None, "trials must be a positive integer"),
        (["simulate", "cube_stacking", "--trials", "-3"], None, "trials must be a positive integer"),
        (["simulate", "cube_stacking", "--trials", "5", "--profile", "moon"], None, "unknown physics profile 'moon'"),
        (["simulate", "cube_stacking", "--trials", "5", "--chunk-size", "0"], None, "chunk size must be a positive"),
        (["simulate", "cube_stacking", "--trials", "5"], {"seeed": 1}, "seeed"),
        (["simulate", "cube_stacking", "--trials", "5"], {"trials": {"cube_stacking": -1}}, "trials.cube_stacking"),
        (["simulate", "cube_stacking", "--trials", "5"], {"ranges": {"cube_stacking": {"xOff": [0.02, -0.02]}}},
         "ranges.cube_stacking.xOff: range min 0.02 >= max -0.02"),
        (["simulate", "cube_stacking", "--trials", "5"], {"ranges": {"cube_stacking": {"colorUp": [0, 1]}}},
         "not a uniformly sampled variable"),
        (["simulate", "cube_stacking", "--trials", "5"], {"physics": {"default": {"cube_stacking": {"frcition": 1}}}},
         "physics.default.cube_stacking: invalid params: frcition"),
        (["simulate", "cube_stacking", "--trials", "5"], {"physics": {"default": {"cube_stacking": {"friction": -1}}}},
         "friction"),
        (["simulate", "cube_stacking", "--trials", "5"], {"physics": {"lunar": {}}}, "unknown physics profile 'lunar'"),
        (["simulate", "cube_stacking", "--trials", "5"], {"trials": {"cube_stackin": 5}},
         "simulate.trials: unknown task 'cube_stackin'"),
        (["simulate", "cube_stacking", "--trials", "5"], {"trajectory_fraction": {"cube_stacking": 1.5}},
         "trajectory_fraction must lie in [0, 1]"),
    ],
)
def test_bad_input_exits_2_before_simulating(tmp_path, capsys, argv, section, message):
    out = tmp_path / "out"
    argv = [*argv, "--out", str(out)]
    if section is not None:
        argv = [argv[0], "--params", _params_file(tmp_path, section), *argv[1:]]
    assert main(argv) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_plan_errors_are_typed():
    with pytest.raises(SpecError):
        make_plan("juggling", 5)
    with pytest.raises(ParamsError, match="trajectories must be one of"):
        make_plan("cube_stacking", 5, trajectories="some")
    with pytest.raises(ParamsError, match=r"seed must be below 2\*\*63"):
        make_plan("cube_stacking", 5, seed=2**63)
    assert make_plan("cube_stacking", 5, seed=2**63 - 1).seed == 2**63 - 1
    with pytest.raises(ParamsError, match="executor must be one of"):
        run_simulation(make_plan("cube_stacking", 1), "unused", {}, executor="dask")


def test_ranges_override_narrows_sampling(tmp_path, prov):
    plan = make_plan("cube_stacking", 12, chunk_size=12, ranges={"cube_stacking": {"xOff": [0.0, 0.001]}})
    run_simulation(plan, tmp_path, prov, workers=1)
    trials, _ = read_folder(tmp_path)
    assert all(0.0 <= t["xOff"] <= 0.001 for t in trials.values())


def test_ray_missing_is_a_clear_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # makes `import ray` fail
    with pytest.raises(ParamsError, match=r"pip install 'whyfail\[ray\]'"):
        run_simulation(make_plan("cube_stacking", 1), "unused", {}, executor="ray")


def test_ray_executor_gives_the_same_trials(reference, tmp_path, prov, monkeypatch):
    """Without RAY_ADDRESS the stage starts a local Ray, runs the chunks as tasks, shuts it down."""
    ray = pytest.importorskip("ray")
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    plan, out, _ = reference
    run_simulation(make_plan("cube_stacking", 16, seed=3, chunk_size=8, trajectories="all"), tmp_path, prov,
                   executor="ray", workers=2)
    assert not ray.is_initialized()
    got, got_traj = read_folder(tmp_path)
    want, want_traj = read_folder(out)
    assert len(got) == 16 and got == {k: want[k] for k in got}
    for tid, tr in got_traj.items():
        np.testing.assert_array_equal(tr.positions, want_traj[tid].positions)


# --- a worker that dies, two runs on one folder ---------------------------------------------


def _pool_workers(pid: int) -> list[int]:
    """The multiprocessing workers (spawned) among the children of process `pid`."""
    try:
        children = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
    except OSError:
        return []
    out = []
    for c in children:
        try:
            if b"spawn_main" in Path(f"/proc/{c}/cmdline").read_bytes():
                out.append(int(c))
        except OSError:
            pass
    return out


def _start(args: list[str]) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", CLI, *args], env={**os.environ, "CI": "true"},
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_a_killed_worker_is_replaced_and_its_chunk_retried(tmp_path, prov):
    out = tmp_path / "run"
    args = ["simulate", "cube_stacking", "--trials", "600", "--chunk-size", "75", "--seed", "8",
            "--workers", "2", "--out", str(out)]
    proc = _start(args)
    _until("two workers", proc, lambda: len(_pool_workers(proc.pid)) == 2)
    (killed,) = _kill_worker_at("mid-chunk", proc, out, 8)  # a real pybullet worker, in the middle of a chunk
    stdout, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 0, stderr
    assert "600 trials (600 simulated, 0 resumed)" in stdout
    m = re.search(r"worker pid (\d+) \(SIG\w+\) died while simulating chunk (\d+) \(trials (\d+)-(\d+), "
                  r"cube_stacking-default-s8-\d{7} to cube_stacking-default-s8-\d{7}\); starting a new worker, retry 1 of 2", stderr)
    assert m and int(m.group(1)) == killed, stderr
    index = int(m.group(2))
    assert (int(m.group(3)), int(m.group(4))) == (75 * index, 75 * index + 74)
    trials, _ = read_folder(out)
    plan = make_plan("cube_stacking", 600, seed=8, chunk_size=75)
    assert sorted(trials) == [plan.trial_id(k) for k in range(600)]
    # the retried chunk holds exactly what an undisturbed run writes
    ref = tmp_path / "ref"
    ref.mkdir()
    (ref / schema.chunk_name(index)).write_bytes(simulate_chunk(plan, index, prov).data)
    close_simulator()
    want, _ = read_folder(ref)
    assert {k: trials[k] for k in want} == want and len(want) == 75
    assert not (out / LOCK_FILE).exists()


def test_a_chunk_whose_worker_keeps_dying_is_an_error_naming_it(tmp_path):
    out = tmp_path / "run"
    args = ["simulate", "cube_stacking", "--trials", "600", "--chunk-size", "75", "--seed", "8",
            "--workers", "2", "--retries", "1", "--out", str(out)]
    proc = _start(args)
    _wait_for_chunk(proc, out, timeout=120)
    killed: set[int] = set()
    deadline = time.monotonic() + 240
    while proc.poll() is None and time.monotonic() < deadline:
        for w in _pool_workers(proc.pid):  # every worker, as soon as it appears
            with contextlib.suppress(ProcessLookupError):
                os.kill(w, signal.SIGKILL)
            killed.add(w)
        time.sleep(0.02)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 2, (stdout, stderr)
    m = re.search(r"error: cube_stacking: chunk (\d+) \(trials (\d+)-(\d+), [^)]*\): the worker process simulating it "
                  r"died 2 times \(killed, or crashed in the physics engine\); gave up after 1 retry \(simulate\.retries\)\. "
                  r"The complete chunks in the folder are kept", stderr)
    assert m, stderr
    index = int(m.group(1))
    assert (int(m.group(2)), int(m.group(3))) == (75 * index, 75 * index + 74)
    # the complete chunks are kept, whole; no temporary file or lock is left behind
    checks = check_folder(out, make_plan("cube_stacking", 600, seed=8, chunk_size=75))
    assert checks and all(c.status == "complete" for c in checks) and index not in {c.index for c in checks}
    assert not list(out.glob(".*.tmp")) and not (out / LOCK_FILE).exists()
    # no worker outlives the run
    time.sleep(0.5)
    assert len(killed) >= 2 and not [w for w in killed if Path(f"/proc/{w}").exists()
                                     and " Z " not in Path(f"/proc/{w}/stat").read_text()]


# Kills of a pool worker at chosen moments. Each run is a real `whyfail simulate` on two
# pybullet workers; the moments are made exact by stopping processes (SIGSTOP) and reading
# /proc/PID/syscall: which system call a sleeping or stopped process is in (-1: user code).
_SYSCALLS = {  # write, writev, sendto, sendmsg / read, readv, recvfrom, recvmsg / poll, ppoll
    "x86_64": ({"1", "20", "44", "46"}, {"0", "19", "45", "47"}, {"7", "271"}),
    "aarch64": ({"64", "66", "206", "211"}, {"63", "65", "207", "212"}, {"73"}),
}
# moment -> (trials, chunk size, trajectories, record_hz): "mid-send" needs a chunk's result
# larger than a socket's buffer (~460 KB here); "result-sent" one that fits in it (~5 KB).
# Each run has chunks left to give when the kill lands (no worker is stopping then).
KILL_RUNS = {
    "start-up": (40, 10, "none", 30.0),
    "mid-chunk": (160, 20, "all", 240.0),
    "mid-send": (160, 40, "all", 240.0),
    "result-sent": (80, 10, "none", 30.0),
}


def _in_syscall(pid: int) -> tuple[str, str, int]:
    """(process state, what it sleeps in, CPU ticks): "write" / "read" on a pipe or socket other
    than stdin, stdout, stderr (a worker's to the driver), "poll" (the driver's wait), "user"
    (its own code), or ""."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        call = Path(f"/proc/{pid}/syscall").read_text().split()
    except OSError:
        return "", "", 0
    writes, reads, polls = _SYSCALLS.get(platform.machine(), (set(), set(), set()))
    kind = "user" if call[:1] == ["-1"] else "poll" if call[:1] and call[0] in polls else ""
    if call[:1] and call[0] in writes | reads:
        with contextlib.suppress(OSError, IndexError, ValueError):
            fd = int(call[1], 16)
            if fd > 2 and os.readlink(f"/proc/{pid}/fd/{fd}").startswith(("socket:", "pipe:")):
                kind = "write" if call[0] in writes else "read"
    return stat[0], kind, int(stat[11]) + int(stat[12])


def _state(pid: int) -> str:
    """Process state letter (R, S, T, Z, ...), "" if the process is gone."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return ""


def _until(what: str, proc: subprocess.Popen, check, timeout: float = 60.0):
    """check()'s first true value, polled; fails (not hangs) after `timeout` s."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert proc.poll() is None, f"the run ended before {what}"
        if got := check():
            return got
        time.sleep(0.002)
    pytest.fail(f"no {what} within {timeout} s")


def _kill_worker_at(moment: str, proc: subprocess.Popen, out: Path, n_chunks: int) -> set[int]:
    """SIGKILL pool worker(s) of the run `proc` (of `n_chunks` chunks) at `moment`; the pids killed."""
    if moment == "start-up":
        # each of the first two workers the moment it exists (starting Python, importing)
        # (a replacement is started only after both, so the first two pids are the two)
        killed: set[int] = set()
        while len(killed) < 2:
            new = _until("new worker", proc, lambda: sorted(set(_pool_workers(proc.pid)) - killed), 60)
            for w in new[: 2 - len(killed)]:
                os.kill(w, signal.SIGKILL)
                killed.add(w)
        return killed
    _until("chunk file", proc, lambda: list(out.glob("chunk-*.mcap")), 120)
    if moment == "mid-chunk":
        # a worker frozen (SIGSTOP) in its own code, not in a system call: simulating. Only
        # while at most n_chunks - 3 chunk files are written: a worker is told to stop (and
        # runs its own code closing down, a death nobody needs to retry) once every chunk is
        # given out, and by then the driver has written all but the last two (two workers).
        def frozen_in_user_code():
            for w in _pool_workers(proc.pid):
                before = _in_syscall(w)[2]
                time.sleep(0.03)
                os.kill(w, signal.SIGSTOP)
                time.sleep(0.01)
                _, kind, ticks = _in_syscall(w)
                # and it was running just before, with chunks still to give out
                if kind == "user" and ticks > before and len(list(out.glob("chunk-*.mcap"))) <= n_chunks - 3:
                    return w
                os.kill(w, signal.SIGCONT)
            return None

        w = _until("worker in its own code", proc, frozen_in_user_code)
        os.kill(w, signal.SIGKILL)
        return {w}
    # the driver stopped, so nothing reads the workers' results; for "result-sent" stopped
    # waiting on its workers (so every chunk it gave was sent in full)
    def driver_stopped():
        os.kill(proc.pid, signal.SIGSTOP)
        time.sleep(0.01)
        if moment == "mid-send" or _in_syscall(proc.pid)[1] == "poll":
            return True
        os.kill(proc.pid, signal.SIGCONT)
        return False

    _until("driver stopped waiting", proc, driver_stopped)
    try:
        if moment == "mid-send":
            # blocked writing a result the socket cannot hold whole: killed half-way through it
            def blocked(w):
                return _in_syscall(w)[:2] == ("S", "write")
        else:
            # "result-sent": its result written whole, waiting (no CPU used) for the next chunk
            def blocked(w):
                a = _in_syscall(w)
                time.sleep(0.2)
                return a[:2] == ("S", "read") and _in_syscall(w) == a

        w = _until(f"worker {moment}", proc,
                   lambda: next((w for w in _pool_workers(proc.pid) if blocked(w)), None), 60)
        os.kill(w, signal.SIGKILL)
        # dead (a zombie: every descriptor closed) before the driver runs on, so it sees the
        # death before it could give the dead worker another chunk
        _until("killed worker gone", proc, lambda: _state(w) in ("Z", "X", ""), 30)
    finally:
        os.kill(proc.pid, signal.SIGCONT)
    return {w}


@pytest.fixture(scope="module")
def undisturbed_chunks(prov):
    """Per KILL_RUNS entry: the chunk files (name -> bytes) an undisturbed run writes."""
    out = {}
    for key in set(KILL_RUNS.values()):
        trials, chunk, trajectories, hz = key
        plan = make_plan("cube_stacking", trials, seed=6, chunk_size=chunk, trajectories=trajectories, record_hz=hz)
        out[key] = {schema.chunk_name(i): simulate_chunk(plan, i, prov).data for i in range(plan.n_chunks)}
    close_simulator()
    return out


def _syscalls_readable() -> bool:
    try:
        return bool(Path(f"/proc/{os.getpid()}/syscall").read_text())
    except OSError:
        return False


@pytest.mark.skipif(platform.machine() not in _SYSCALLS or not _syscalls_readable(),
                    reason="needs /proc/PID/syscall, with the system call numbers of x86_64 or aarch64")
@pytest.mark.parametrize("moment", list(KILL_RUNS))
def test_a_worker_killed_at_any_moment_neither_hangs_nor_changes_a_byte(moment, tmp_path, undisturbed_chunks):
    """A worker killed starting up, mid-chunk, half-way through sending its result (the
    moment that used to hang the run forever), or after sending it whole: the run completes,
    retries exactly the chunks whose result was lost, and writes the undisturbed run's bytes."""
    trials, chunk, trajectories, hz = KILL_RUNS[moment]
    out = tmp_path / "run"
    (tmp_path / "params.yaml").write_text(yaml.safe_dump({"simulate": {"record_hz": hz}}))
    proc = subprocess.Popen(
        [sys.executable, "-c", CLI, "simulate", "cube_stacking", "--trials", str(trials), "--chunk-size", str(chunk),
         "--seed", "6", "--workers", "2", "--trajectories", trajectories, "--params", str(tmp_path / "params.yaml"),
         "--out", str(out)],
        env={**os.environ, "CI": "true"}, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        start_new_session=True)
    stdout = stderr = ""
    try:
        killed = _kill_worker_at(moment, proc, out, -(-trials // chunk))
        stdout, stderr = proc.communicate(timeout=90)
    except subprocess.TimeoutExpired:
        pytest.fail(f"whyfail simulate hung after a worker was killed {moment}")
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
    assert proc.returncode == 0, stderr
    assert f"{trials} trials ({trials} simulated, 0 resumed)" in stdout
    retried = {int(pid): int(index) for pid, index in re.findall(
        r"worker pid (\d+) \(SIGKILL\) died while simulating chunk (\d+) \(trials \d+-\d+, [^)]*\); "
        r"starting a new worker, retry 1 of 2", stderr)}
    # a lost result is retried once. A result sent whole before the death is kept, not redone,
    # unless the driver's read of it failed on the dead worker's socket (seen once in a CI run:
    # the reply then counts as lost and the chunk is redone; the bytes are the same either way).
    if moment == "result-sent":
        assert set(retried) <= killed, stderr
        if not retried:
            assert f"worker pid {min(killed)} (SIGKILL) died after sending its chunk (nothing lost)" in stderr, stderr
    else:
        assert set(retried) == killed, stderr
    assert stderr.count(" died ") == len(killed), stderr
    want = undisturbed_chunks[KILL_RUNS[moment]]
    assert {p.name: p.read_bytes() for p in out.glob("chunk-*.mcap")} == want
    assert sorted(p.name for p in out.iterdir()) == sorted(want)  # no temporary file, no lock
    for w in killed:
        assert not Path(f"/proc/{w}").exists() or " Z " in Path(f"/proc/{w}/stat").read_text()


def test_a_python_error_in_a_pool_chunk_is_raised_with_the_workers_traceback(prov):
    """A chunk that raises in a worker (here: a chunk index beyond the plan) raises the same
    exception in the driver, the worker's traceback as its cause; the chunks finished before
    it are still handed on."""
    plan = make_plan("cube_stacking", 8, seed=2, chunk_size=4)
    got = []
    with pytest.raises(IndexError, match="chunk 99 is outside the run's chunks 0-1") as e:
        for res in _iter_pool(plan, [0, 1, 99], prov, workers=2):
            got.append(res.index)
    assert isinstance(e.value.__cause__, _RemoteTraceback)
    assert "in simulate_chunk" in str(e.value.__cause__) and "IndexError" in str(e.value.__cause__)
    assert set(got) <= {0, 1}


def test_a_second_run_on_a_folder_refuses_and_a_dead_runs_lock_is_taken_over(tmp_path, capsys, caplog):
    out = tmp_path / "run"
    args = ["simulate", "cube_stacking", "--trials", "400", "--chunk-size", "20", "--seed", "4",
            "--workers", "1", "--out", str(out)]
    first = _start(args)
    deadline = time.monotonic() + 120
    while not (out / LOCK_FILE).exists():
        assert first.poll() is None and time.monotonic() < deadline, first.communicate()
        time.sleep(0.002)
    # a second run on the folder: refused at once, naming the owner; it touches nothing
    assert main(args) == 2
    err = capsys.readouterr().err
    assert f"{out}: another whyfail simulate (pid {first.pid} on host {socket.gethostname()}) is writing to this folder" in err
    assert first.poll() is None, "the first run ended before it could be killed"
    first.send_signal(signal.SIGKILL)
    first.wait(timeout=30)
    assert json.loads((out / LOCK_FILE).read_text()) == {"pid": first.pid, "host": socket.gethostname()}
    # the dead run's lock is taken over with a message; the run resumes and completes
    caplog.clear()
    with caplog.at_level("WARNING", logger="pipeline.simulate"):
        assert main(args) == 0
    assert any(f"took over the stale lock of a run that no longer holds it (pid {first.pid} on host" in r.getMessage()
               for r in caplog.records)
    trials, _ = read_folder(out)
    assert len(trials) == 400 and not (out / LOCK_FILE).exists()


def test_the_lock_is_released_when_the_run_fails(tmp_path, prov):
    run_simulation(make_plan("cube_stacking", 4, seed=2, chunk_size=4), tmp_path, prov, workers=1)
    with pytest.raises(RecordingError, match="made with other params"):
        run_simulation(make_plan("cube_stacking", 4, seed=3, chunk_size=4), tmp_path, prov, workers=1)
    assert not (tmp_path / LOCK_FILE).exists()
    with folder_lock(tmp_path):
        with pytest.raises(FolderLockedError, match=rf"pid {os.getpid()} on host"):
            run_simulation(make_plan("cube_stacking", 4, seed=2, chunk_size=4), tmp_path, prov, workers=1)
    with pytest.raises(ParamsError, match="retries must be >= 0"):
        run_simulation(make_plan("cube_stacking", 4), tmp_path, prov, retries=-1)


def test_ray_retries_are_simulate_retries(tmp_path, prov, monkeypatch):
    """With retries 0, a Ray worker killed mid-chunk is an error naming the chunk (Ray's own
    default would retry it three times)."""
    pytest.importorskip("ray")
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    killed = []

    killer = threading.Thread(target=kill_a_ray_chunk_worker, args=(killed,), daemon=True)
    killer.start()
    error = None
    try:
        run_simulation(make_plan("cube_stacking", 4000, seed=3, chunk_size=1000), tmp_path, prov,
                       executor="ray", workers=2, retries=0)
    except SimulationError as e:
        error = e
    killer.join(timeout=5)
    if not killed:
        # on a loaded host (two test workers) the run can end before a Ray worker is seen
        # running a chunk twice: nothing was killed, so there is nothing to check
        pytest.skip("no Ray worker was caught running a chunk")
    assert error is not None, f"a Ray worker (pid {killed[0]}) was killed mid-chunk and the run did not fail"
    assert re.search(r"cube_stacking: chunk \d+ \(trials \d+-\d+, .*\): its Ray worker died 1 times "
                     r"\(WorkerCrashedError\); gave up after 0 retries", str(error)), str(error)


@pytest.mark.parametrize("task", ["cube_stacking", "sphere_dropping"])
def test_poses_of_a_sample_are_reused_by_the_check_of_the_same_step(task, monkeypatch):
    # The early-outcome check of a step with a trajectory sample reads the poses just sampled
    # (World.memo) instead of asking pybullet again: the same trials, fewer queries.
    import numpy as np

    from pipeline.sim import Simulator
    from pipeline.sim import bullet
    from pipeline.simulate import make_plan
    from pipeline.tasks import sample_values, trial_rng

    plan = make_plan(task, 1)
    calls = {"n": 0}
    real = bullet.p.getBasePositionAndOrientation

    def counted(*a, **kw):
        calls["n"] += 1
        return real(*a, **kw)

    monkeypatch.setattr(bullet.p, "getBasePositionAndOrientation", counted)

    def run(memo: bool):
        sim = Simulator(plan.spec, plan.physics, record_hz=plan.record_hz)
        if not memo:  # a World that never keeps poses
            type(sim.world).memo = property(lambda self: None, lambda self, v: None)
        calls["n"] = 0
        try:
            out = []
            for k in range(12):
                rng = trial_rng(plan.seed, k)
                out.append(sim.run_trial(sample_values(plan.spec, rng), rng, record=True))
            return out, calls["n"]
        finally:
            sim.close()
            if not memo:
                del type(sim.world).memo

    with_memo, n_memo = run(True)
    without, n_plain = run(False)
    for a, b in zip(with_memo, without):
        assert (a.outcome, a.steps, a.values) == (b.outcome, b.steps, b.values)
        np.testing.assert_array_equal(a.trajectory.positions, b.trajectory.positions)
        np.testing.assert_array_equal(a.trajectory.quaternions, b.trajectory.quaternions)
    assert n_memo < n_plain
