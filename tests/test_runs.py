"""One folder, one complete run: what simulate and tabulate refuse, so that no table is built
on a partial or mixed set of recordings. Real pybullet, real MCAP, real Parquet, small N."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import pandas as pd
import pyarrow.parquet as pq
import pytest

from pipeline import schema
from pipeline.cli import main
from pipeline.errors import RecordingError, SimulationError, TableError
from pipeline.provenance import code_hash, simulating_code
from pipeline.recording.reader import read_metadata
from pipeline.simulate import check_complete, folder_lock, make_plan, run_simulation

PROV = {"whyfail_version": "test"}


def _chunks(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.glob(schema.CHUNK_GLOB))


def _seeds(folder: Path) -> set[int]:
    return {json.loads(read_metadata(p)[schema.RUN_METADATA]["params"])["seed"] for p in folder.glob(schema.CHUNK_GLOB)}


class Interrupt(Exception):
    """Stands in for Ctrl-C or a kill after some chunks are written."""


def _stop_after(n_chunks: int):
    seen = []

    def progress(trials: int) -> None:
        seen.append(trials)
        if len(seen) >= n_chunks:
            raise Interrupt()

    return progress


def _tabulate(out: Path, *inputs: Path | str) -> int:
    return main(["tabulate", *map(str, inputs), "--task", "cube_stacking", "--out", str(out)])


@pytest.fixture(scope="module")
def six(tmp_path_factory):
    """A complete run: 12 cube trials, seed 3, six chunks of 2."""
    folder = tmp_path_factory.mktemp("six")
    run_simulation(make_plan("cube_stacking", 12, seed=3, chunk_size=2), folder, PROV, workers=1)
    return folder


def test_an_interrupted_overwrite_leaves_one_run_which_tabulate_refuses_until_finished(six, tmp_path, capsys):
    folder = tmp_path / "rec"
    shutil.copytree(six, folder)
    plan = make_plan("cube_stacking", 12, seed=9, chunk_size=2)
    with pytest.raises(Interrupt):
        run_simulation(plan, folder, PROV, workers=1, overwrite=True, progress=_stop_after(2))
    # the old run's chunks went before anything was written: only seed 9 is left, two chunks
    assert _seeds(folder) == {9} and _chunks(folder) == [schema.chunk_name(0), schema.chunk_name(1)]
    assert _tabulate(tmp_path / "data", folder) == 2
    err = capsys.readouterr().err
    assert "run default/s9 of cube_stacking (12 trials in 6 chunks of 2" in err and "is incomplete: 4 of 6" in err
    assert "chunk 2 (trials 4-5); chunk 3 (trials 6-7); chunk 4 (trials 8-9); chunk 5 (trials 10-11)" in err
    assert not (tmp_path / "data" / schema.TRIALS_FILE).exists()
    # the same command again finishes the run; then the table holds its 12 trials
    summary = run_simulation(plan, folder, PROV, workers=1)
    assert (summary.chunks_resumed, summary.chunks_written) == (2, 4)
    assert _tabulate(tmp_path / "data", folder) == 0
    trials = pd.read_parquet(tmp_path / "data" / schema.TRIALS_FILE)
    assert len(trials) == 12 and set(trials.seed) == {9}


def test_another_profile_with_overwrite_replaces_the_run_whole(six, tmp_path):
    folder = tmp_path / "rec"
    shutil.copytree(six, folder)
    run_simulation(make_plan("cube_stacking", 4, seed=3, chunk_size=2, profile="reality-gap"), folder, PROV,
                   workers=1, overwrite=True)
    profiles = {json.loads(read_metadata(p)[schema.RUN_METADATA]["params"])["profile"]
                for p in folder.glob(schema.CHUNK_GLOB)}
    assert profiles == {"reality-gap"} and _chunks(folder) == [schema.chunk_name(0), schema.chunk_name(1)]


def test_tabulate_refuses_an_incomplete_run_and_partial_says_so(six, tmp_path, capsys):
    folder = tmp_path / "rec"
    shutil.copytree(six, folder)
    for i in (2, 4, 5):
        (folder / schema.chunk_name(i)).unlink()
    assert _tabulate(tmp_path / "data", folder) == 2
    err = capsys.readouterr().err
    assert "is incomplete: 3 of 6 chunks missing: chunk 2 (trials 4-5); chunk 4 (trials 8-9); chunk 5 (trials 10-11)" in err
    assert "tabulate --partial" in err
    assert main(["tabulate", str(folder), "--task", "cube_stacking", "--out", str(tmp_path / "data"), "--partial"]) == 0
    meta = pq.read_schema(tmp_path / "data" / schema.TRIALS_FILE).metadata
    partial = json.loads(meta[schema.PARTIAL_METADATA.encode()])
    assert partial["default/s3"]["missing_chunks"] == [2, 4, 5]
    assert partial["default/s3"]["trials_planned"] == 12 and partial["default/s3"]["chunks_planned"] == 6
    assert len(pd.read_parquet(tmp_path / "data" / schema.TRIALS_FILE)) == 6
    # a complete run's table carries no such key
    assert _tabulate(tmp_path / "whole", six) == 0
    assert schema.PARTIAL_METADATA.encode() not in pq.read_schema(tmp_path / "whole" / schema.TRIALS_FILE).metadata


def test_the_last_chunk_missing_is_seen_too(six, tmp_path, capsys):
    folder = tmp_path / "rec"
    shutil.copytree(six, folder)
    (folder / schema.chunk_name(5)).unlink()
    assert _tabulate(tmp_path / "data", folder) == 2
    assert "1 of 6 chunks missing: chunk 5 (trials 10-11)" in capsys.readouterr().err


def test_tabulate_refuses_a_folder_a_simulate_still_writes(six, tmp_path, capsys):
    folder = tmp_path / "rec"
    shutil.copytree(six, folder)
    with folder_lock(folder):
        assert _tabulate(tmp_path / "data", folder) == 2
        err = capsys.readouterr().err
        assert f"{folder}: a whyfail simulate (pid " in err and "is still writing this folder" in err
    # the lock released (its file removed), the folder tabulates
    assert _tabulate(tmp_path / "data", folder) == 0


def test_a_lock_file_left_by_a_dead_run_does_not_block_tabulate(six, tmp_path):
    folder = tmp_path / "rec"
    shutil.copytree(six, folder)
    (folder / ".whyfail-simulate.lock").write_text('{"pid": 1, "host": "gone"}')  # nobody holds its flock
    assert _tabulate(tmp_path / "data", folder) == 0


def test_a_folder_of_two_runs_is_refused_naming_both(six, tmp_path, capsys):
    folder = tmp_path / "rec"
    shutil.copytree(six, folder)
    other = tmp_path / "other"
    run_simulation(make_plan("cube_stacking", 4, seed=4, chunk_size=2), other, PROV, workers=1)
    # an older release's interrupted overwrite: chunks 0-1 of seed 4 over a seed-3 run
    for name in _chunks(other):
        shutil.copy(other / name, folder / name)
    assert _tabulate(tmp_path / "data", folder) == 2
    err = capsys.readouterr().err
    assert f"{folder}: holds chunks of two simulate runs" in err and "one folder is one run" in err


def test_runs_of_other_seeds_and_profiles_mix_only_when_declared(six, tmp_path, capsys):
    s4, rg = tmp_path / "s4", tmp_path / "rg"
    run_simulation(make_plan("cube_stacking", 4, seed=4, chunk_size=2), s4, PROV, workers=1)
    run_simulation(make_plan("cube_stacking", 4, seed=3, chunk_size=4, profile="reality-gap"), rg, PROV, workers=1)
    assert _tabulate(tmp_path / "data", six, s4, rg) == 2
    err = capsys.readouterr().err
    assert "the recordings hold 3 simulate runs" in err
    for name in ("run default/s3", "run default/s4", "run reality-gap/s3"):
        assert name in err
    # declared: the table holds the three, each row with its run
    mix = ["default/s3", "default/s4", "reality-gap/s3"]
    out = tmp_path / "data"
    assert main(["tabulate", str(six), str(s4), str(rg), "--task", "cube_stacking", "--out", str(out),
                 "--mix", *mix]) == 0
    trials = pd.read_parquet(out / schema.TRIALS_FILE)
    assert len(trials) == 20
    fp = {f: read_metadata(next(f.glob(schema.CHUNK_GLOB)))[schema.RUN_METADATA]["fingerprint"] for f in (six, s4, rg)}
    by_run = trials.groupby("run", observed=True).agg(n=("trial_id", "size"), seed=("seed", "first"),
                                                      profile=("profile", "first"))
    assert by_run.loc[fp[six]].tolist() == [12, 3, "default"]
    assert by_run.loc[fp[s4]].tolist() == [4, 4, "default"]
    assert by_run.loc[fp[rg]].tolist() == [4, 3, "reality-gap"]
    # a declaration is the whole list: one run short, or one too many, is refused
    assert main(["tabulate", str(six), str(s4), str(rg), "--task", "cube_stacking", "--out", str(out),
                 "--mix", "default/s3", "default/s4"]) == 2
    assert "but the declared mix is ['default/s3', 'default/s4']" in capsys.readouterr().err
    # the same from params.yaml (tabulate.mix.<task>)
    params = tmp_path / "params.yaml"
    params.write_text("tabulate:\n  mix:\n    cube_stacking: [default/s3, default/s4, reality-gap/s3]\n")
    assert main(["tabulate", "--params", str(params), str(six), str(s4), str(rg), "--task", "cube_stacking",
                 "--out", str(tmp_path / "p")]) == 0
    assert (tmp_path / "p" / schema.TRIALS_FILE).read_bytes() == (out / schema.TRIALS_FILE).read_bytes()
    assert main(["tabulate", str(six), "--task", "cube_stacking", "--out", str(out), "--mix", "default3"]) == 2
    assert "'default3' is not a run name of the form PROFILE/sSEED" in capsys.readouterr().err


def test_real_sheets_beside_one_run_need_no_declaration(six, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    Path("ur3.csv").write_text(
        "trial_id,task,robot,operator,timestamp,xOff,yOff,dropOff,onTop\n"
        "u1,cube_stacking,ur3,eve,2026-12-01T10:00:00Z,0.01,0,0.02,no\n"
    )
    assert main(["ingest", "ur3.csv", "--out", "real", "--allow-missing", "colorUp,colorDown"]) == 0
    assert main(["tabulate", str(six), "real", "--task", "cube_stacking", "--out", "data"]) == 0
    trials = pd.read_parquet("data/" + schema.TRIALS_FILE)
    real = trials[trials.source == "real"]
    sha = read_metadata("real/ur3.mcap")[schema.RUN_METADATA]["sheet_sha256"]
    assert real.run.tolist() == [sha[:16]]


def test_a_resume_with_other_code_is_refused_naming_the_field(tmp_path):
    plan = make_plan("cube_stacking", 4, seed=1, chunk_size=2)
    older = dataclasses.replace(plan, code={**plan.code, "whyfail": "0.0.9", "sha256": "0" * 16})
    run_simulation(older, tmp_path, PROV, workers=1, progress=None)
    with pytest.raises(RecordingError) as e:
        run_simulation(plan, tmp_path, PROV, workers=1)
    msg = str(e.value)
    assert "refusing to mix them" in msg and "code.whyfail: '0.0.9' in the file" in msg
    assert "code.sha256: '0000000000000000' in the file" in msg


def test_the_code_hash_follows_every_simulating_file_and_the_task_folder_alone(tmp_path):
    base = tmp_path / "pkg"
    (base / "sim").mkdir(parents=True)
    (base / "tasks" / "a").mkdir(parents=True)
    (base / "tasks" / "b").mkdir()
    (base / "sim" / "bullet.py").write_text("x = 1\n")
    (base / "tasks" / "a" / "task.yaml").write_text("name: a\n")
    (base / "tasks" / "b" / "task.yaml").write_text("name: b\n")
    paths = [base / "sim", base / "tasks" / "a"]
    h = code_hash(paths, base)
    (base / "tasks" / "b" / "task.yaml").write_text("name: b2\n")
    assert code_hash(paths, base) == h  # another task's folder is not this task's code
    (base / "sim" / "bullet.py").write_text("x = 2\n")
    h2 = code_hash(paths, base)
    assert h2 != h
    (base / "sim" / "bullet.py").rename(base / "sim" / "other.py")
    assert code_hash(paths, base) != h2  # a file's name counts, not only its bytes
    # the real package: the hash is the same twice and differs between tasks
    a, b = simulating_code("pipeline.tasks.cube_stacking"), simulating_code("pipeline.tasks.cube_tower")
    assert a == simulating_code("pipeline.tasks.cube_stacking") and a["sha256"] != b["sha256"]
    assert len(a["sha256"]) == 16 and a["pybullet"] and a["numpy"]


def test_simulate_checks_that_every_planned_chunk_is_in_the_folder(tmp_path):
    plan = make_plan("cube_stacking", 7, seed=2, chunk_size=2)
    run_simulation(plan, tmp_path, PROV, workers=1)
    check_complete(plan, tmp_path, set(range(4)))  # complete: no error
    with pytest.raises(SimulationError) as e:
        check_complete(plan, tmp_path, {0, 1, 3})  # an executor that never handed back chunk 2
    assert ("1 of 4 chunks missing" in str(e.value)
            and "chunk 2 (trials 4-5, cube_stacking-default-s2-0000004 to cube_stacking-default-s2-0000005)" in str(e.value))
    (tmp_path / schema.chunk_name(3)).unlink()  # gone from the folder since it was written
    with pytest.raises(SimulationError, match=r"chunk 3 \(trials 6-6,"):
        check_complete(plan, tmp_path, set(range(4)))


def test_a_chunk_removed_during_the_run_makes_it_fail_and_a_rerun_redoes_it(tmp_path):
    plan = make_plan("cube_stacking", 6, seed=2, chunk_size=2)
    removed = []

    def progress(trials: int) -> None:
        if not removed and (tmp_path / schema.chunk_name(0)).exists():
            (tmp_path / schema.chunk_name(0)).unlink()
            removed.append(0)

    with pytest.raises(SimulationError, match=r"1 of 3 chunks missing .*chunk 0 \(trials 0-1"):
        run_simulation(plan, tmp_path, PROV, workers=1, progress=progress)
    summary = run_simulation(plan, tmp_path, PROV, workers=1)
    assert (summary.chunks_resumed, summary.chunks_written) == (2, 1)
    assert _chunks(tmp_path) == [schema.chunk_name(i) for i in range(3)]


def test_tabulate_errors_write_nothing(six, tmp_path):
    folder = tmp_path / "rec"
    shutil.copytree(six, folder)
    (folder / schema.chunk_name(0)).unlink()
    out = tmp_path / "data"
    with pytest.raises(TableError):
        from pipeline.tables import ParquetSink, find_recordings, tabulate

        sink = ParquetSink(out / "t.parquet", out / "j.parquet")
        out.mkdir()
        tabulate(find_recordings([folder]), sink, task="cube_stacking")
    assert list(out.iterdir()) == []


RELEASE_BEFORE = "7bde440"  # the last release whose chunks carried no code identity


def test_chunks_of_the_release_before_are_refused_on_resume(tmp_path):
    """The previous release's own code simulates half a run; this release refuses to resume it."""
    import subprocess
    import sys

    repo = Path(__file__).resolve().parents[1]
    old = tmp_path / "old"
    old.mkdir()
    archive = subprocess.run(["git", "-C", str(repo), "archive", RELEASE_BEFORE, "pipeline"], capture_output=True)
    if archive.returncode != 0:
        pytest.skip(f"commit {RELEASE_BEFORE} is not in this clone's history")
    subprocess.run(["tar", "-x", "-C", str(old)], input=archive.stdout, check=True)
    out = tmp_path / "rec"
    code = ("import sys; from pipeline.cli import main; "
            "sys.exit(main(['simulate', 'cube_stacking', '--trials', '4', '--chunk-size', '2', '--workers', '1', "
            f"'--out', {str(out)!r}]))")
    subprocess.run([sys.executable, "-c", code], cwd=old, env={"PYTHONPATH": str(old), "PATH": "/usr/bin:/bin",
                                                             "CI": "true"}, check=True, capture_output=True)
    assert _chunks(out) == [schema.chunk_name(0), schema.chunk_name(1)]
    with pytest.raises(RecordingError, match=r"refusing to mix them.*code: None in the file"):
        run_simulation(make_plan("cube_stacking", 8, seed=0, chunk_size=2), out, PROV, workers=1)
    # and tabulate names the old run's chunks as a run of their own only with the new one beside them
    new = tmp_path / "new"
    run_simulation(make_plan("cube_stacking", 4, seed=0, chunk_size=2), new, PROV, workers=1)
    assert _tabulate(tmp_path / "data", out, new) == 2


def test_more_than_ten_missing_chunks_are_counted_after_the_first_ten(tmp_path, capsys):
    folder = tmp_path / "rec"
    run_simulation(make_plan("cube_stacking", 13, seed=3, chunk_size=1), folder, PROV, workers=1)
    for i in range(1, 13):  # 12 of 13 chunks gone
        (folder / schema.chunk_name(i)).unlink()
    assert _tabulate(tmp_path / "data", folder) == 2
    err = capsys.readouterr().err
    shown = "; ".join(f"chunk {i} (trials {i}-{i})" for i in range(1, 11))
    assert f"12 of 13 chunks missing: {shown}; and 2 more." in err
    # eleven missing: ten named, "1 more"
    run_simulation(make_plan("cube_stacking", 13, seed=3, chunk_size=1), folder, PROV, workers=1)
    for i in range(2, 13):
        (folder / schema.chunk_name(i)).unlink()
    assert _tabulate(tmp_path / "data", folder) == 2
    assert "11 of 13 chunks missing: " in (err := capsys.readouterr().err) and "(trials 11-11); and 1 more." in err
    # ten missing: all named, no "more"
    (folder / schema.chunk_name(0)).unlink()
    run_simulation(make_plan("cube_stacking", 13, seed=3, chunk_size=1), folder, PROV, workers=1)
    for i in range(3, 13):
        (folder / schema.chunk_name(i)).unlink()
    assert _tabulate(tmp_path / "data", folder) == 2
    err = capsys.readouterr().err
    assert "10 of 13 chunks missing: " + "; ".join(f"chunk {i} (trials {i}-{i})" for i in range(3, 13)) + ". Run" in err
    assert "more." not in err


def test_two_undeclared_runs_are_refused_and_real_files_first_change_nothing(six, tmp_path, capsys, monkeypatch):
    other = tmp_path / "s4"
    run_simulation(make_plan("cube_stacking", 2, seed=4, chunk_size=2), other, PROV, workers=1)
    assert _tabulate(tmp_path / "data", six, other) == 2
    assert "the recordings hold 2 simulate runs" in capsys.readouterr().err
    # a real sheet listed before the simulated chunks: the chunks are still surveyed (an
    # incomplete run behind it is still refused)
    monkeypatch.chdir(tmp_path)
    Path("ur3.csv").write_text(
        "trial_id,task,robot,operator,timestamp,xOff,yOff,dropOff,onTop\n"
        "u1,cube_stacking,ur3,eve,2026-12-01T10:00:00Z,0.01,0,0.02,no\n"
    )
    assert main(["ingest", "ur3.csv", "--out", "real", "--allow-missing", "colorUp,colorDown"]) == 0
    partial = tmp_path / "partial"
    shutil.copytree(six, partial)
    (partial / schema.chunk_name(3)).unlink()
    assert main(["tabulate", "real", str(partial), "--task", "cube_stacking", "--out", "data"]) == 2
    assert "1 of 6 chunks missing: chunk 3 (trials 6-7)" in capsys.readouterr().err
    # a declared mix, but only real recordings: named as none
    assert main(["tabulate", "real", "--task", "cube_stacking", "--out", "data", "--mix", "default/s0"]) == 2
    assert "the recordings hold the simulate runs none, but the declared mix is ['default/s0']" in capsys.readouterr().err


def test_declared_run_names_are_profile_slash_s_seed():
    from pipeline.runs import parse_declared

    assert parse_declared(["default/s0", "reality-gap/s12", "a/b/s007"], "x") == ["default/s0", "reality-gap/s12",
                                                                                "a/b/s7"]
    for bad in ("default/0", "/s3", "s3", "default/s-1", "default/sx", "default/"):
        with pytest.raises(TableError, match=rf"x: {bad!r} is not a run name"):
            parse_declared([bad], "x")
    with pytest.raises(TableError, match="declared twice"):
        parse_declared(["default/s1", "default/s01"], "x")


def test_a_chunk_that_lost_its_chunk_record_is_no_run_and_unreadable_run_metadata_is_named():
    from pipeline.runs import run_of

    run = {"fingerprint": "f" * 16, "params": json.dumps({"task": "t", "profile": "p", "seed": 1, "chunk_size": 2}),
           "trials": "4"}
    # a chunk cut before its whyfail.chunk record (salvage): not counted as a run's chunk
    assert run_of({schema.RUN_METADATA: run}, "cut.mcap") is None
    # a real recording: run metadata without a fingerprint, no chunk record
    assert run_of({schema.RUN_METADATA: {"sheet": "a.csv"}}, "a.mcap") is None
    params, index = run_of({schema.RUN_METADATA: run, schema.CHUNK_METADATA: {"index": "1"}}, "c.mcap")
    assert (index, params["trials"], params["seed"], params["chunk_size"]) == (1, 4, 1, 2)
    broken = {**run, "params": json.dumps({"task": "t", "profile": "p", "seed": 1})}  # no chunk_size
    with pytest.raises(RecordingError, match=r"c\.mcap: unreadable simulate run metadata \(KeyError"):
        run_of({schema.RUN_METADATA: broken, schema.CHUNK_METADATA: {"index": "1"}}, "c.mcap")
