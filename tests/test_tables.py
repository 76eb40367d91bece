"""tabulate: real simulated MCAP files -> Parquet, read back by pandas, pyarrow, polars, DuckDB;
damaged files (cut, flipped bytes) rejected or salvaged."""

import json
import shutil
from pathlib import Path

import duckdb
import numpy as np
import pandas as pd
import polars as pl
import pyarrow.parquet as pq
import pytest

from pipeline import schema
from pipeline.cli import main
from pipeline.errors import RecordingError, TableError
from pipeline.recording.reader import iter_chunks, read_metadata, read_recording, scan_recording
from pipeline.recording.writer import TrialWriter
from pipeline.simulate import make_plan, run_simulation
from pipeline.tables import ParquetSink, find_recordings, tabulate
from pipeline.tasks import load_task


@pytest.fixture(scope="module")
def sim(tmp_path_factory) -> Path:
    """Real pybullet trials: one 300-trial file (several MCAP chunks) and one of 60."""
    root = tmp_path_factory.mktemp("sim")
    for name, n in (("big", 300), ("small", 60)):
        plan = make_plan("cube_stacking", n, seed=7 if name == "big" else 8, chunk_size=n, trajectories="all")
        run_simulation(plan, root / name, {"git_commit": "test"}, workers=1)
    big = root / "big" / schema.chunk_name(0)
    assert len(scan_recording(big).good) >= 3  # the damage tests need several chunks
    return root


def _files(sim: Path) -> list[Path]:
    return [sim / "big" / schema.chunk_name(0), sim / "small" / schema.chunk_name(0)]


# The two runs of the fixture, declared as a mix (a table holds one run unless declared).
MIX = ["default/s7", "default/s8"]


def _tabulate(tmp_path, files, salvage=False, batch_rows=65536, name="out", mix=None):
    out = tmp_path / name
    out.mkdir(exist_ok=True)
    sink = ParquetSink(out / schema.TRIALS_FILE, out / schema.TRAJECTORIES_FILE)
    try:
        result = tabulate(find_recordings(files, cwd=tmp_path), sink, batch_rows=batch_rows, salvage=salvage,
                          mix=mix)
    finally:
        sink.close()
    return result, pd.read_parquet(out / schema.TRIALS_FILE), pd.read_parquet(out / schema.TRAJECTORIES_FILE)


@pytest.fixture(scope="module")
def clean(sim, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("clean")
    return _tabulate(tmp, _files(sim), mix=MIX)


def test_round_trip_matches_the_recordings(sim, clean):
    result, trials, traj = clean
    recs = [read_recording(f) for f in _files(sim)]
    expected = [t for r in recs for t in r.trials]
    assert result.trials == len(trials) == len(expected) == 360
    assert list(trials.trial_id) == [t["trial_id"] for t in expected]
    spec = load_task("cube_stacking")
    for v in spec.variables:
        got = trials[v.name].astype(object).tolist()
        assert got == [t[v.name] for t in expected], v.name
    assert trials.onTop.tolist() == [t["onTop"] for t in expected]
    assert set(trials.source) == {"sim"} and set(trials.task) == {"cube_stacking"}
    assert trials.seed.tolist() == [t["seed"] for t in expected]
    # each row names its run: the fingerprint its chunk's metadata carries
    runs = [read_metadata(f)[schema.RUN_METADATA]["fingerprint"] for f in _files(sim)]
    assert trials.run.tolist() == [runs[0]] * 300 + [runs[1]] * 60 and runs[0] != runs[1]
    # every trajectory sample of one trial, exactly
    tid = expected[123]["trial_id"]
    tr = recs[0].trajectories[tid]
    rows = traj[traj.trial_id == tid]
    assert len(rows) == len(tr) * len(tr.bodies)
    for b, body in enumerate(tr.bodies):
        r = rows[rows.body == body]
        np.testing.assert_allclose(r.t.to_numpy(), tr.t)
        np.testing.assert_allclose(r[["x", "y", "z"]].to_numpy(), tr.positions[b])
        np.testing.assert_allclose(r[["qx", "qy", "qz", "qw"]].to_numpy(), tr.quaternions[b])
    assert result.trajectory_rows == len(traj) == sum(len(t) * len(t.bodies) for r in recs for t in r.trajectories.values())


def test_schemas_and_other_readers(tmp_path, sim):
    out = tmp_path / "data"
    assert main(["tabulate", *map(str, _files(sim)), "--out", str(out), "--mix", *MIX]) == 0
    spec = load_task("cube_stacking")
    assert pq.read_schema(out / schema.TRIALS_FILE).remove_metadata().equals(schema.trials_schema(spec).remove_metadata())
    assert pq.read_schema(out / schema.TRAJECTORIES_FILE).equals(schema.TRAJECTORIES_SCHEMA)
    trials = pd.read_parquet(out / schema.TRIALS_FILE)
    assert trials.colorUp.dtype == "category" and trials.xOff.dtype == "float64" and trials.onTop.dtype == bool
    assert pl.read_parquet(out / schema.TRIALS_FILE).height == 360
    n = duckdb.sql(f"select count(*), count(distinct trial_id) from '{out / schema.TRAJECTORIES_FILE}'").fetchall()[0]
    assert n[0] > 0 and n[1] == trials.has_trajectory.sum()
    # the recording column names each file as given (here: absolute, outside the cwd)
    assert set(trials.recording) == {f.as_posix() for f in _files(sim)}


def test_batches_do_not_change_the_tables(tmp_path, sim, clean):
    _, trials, traj = clean
    result, t2, j2 = _tabulate(tmp_path, _files(sim), batch_rows=50, mix=MIX)
    pd.testing.assert_frame_equal(trials, t2)
    pd.testing.assert_frame_equal(traj, j2)
    assert pq.ParquetFile(tmp_path / "out" / schema.TRIALS_FILE).num_row_groups > 3


def test_folders_and_relative_labels(tmp_path, sim, monkeypatch):
    monkeypatch.chdir(sim)
    sources = find_recordings(["big", "small/" + schema.chunk_name(0)])
    assert [s.label for s in sources] == ["big/chunk-000000.mcap", "small/chunk-000000.mcap"]
    with pytest.raises(RecordingError, match="no such file"):
        find_recordings(["nope"])


def test_duplicate_trial_ids_name_both_files(tmp_path, sim):
    copy = tmp_path / "copy.mcap"
    shutil.copy(_files(sim)[1], copy)
    with pytest.raises(TableError, match=r"duplicate trial_id 'cube_stacking-default-s8-.*' in .*small.* and in .*copy\.mcap"):
        _tabulate(tmp_path, [_files(sim)[1], copy])


def test_mixed_tasks_rejected(tmp_path, sim):
    spec = load_task("sphere_dropping")
    other = tmp_path / "sphere.mcap"
    with open(other, "wb") as f:
        w = TrialWriter(f, spec, {})
        w.write_trial({"trial_id": "s1", "task": "sphere_dropping", "source": "sim", "inCont": True, "contType": "Bowl"})
        w.finish()
    out = tmp_path / "data"
    assert main(["tabulate", str(_files(sim)[1]), str(other), "--out", str(out)]) == 2
    assert not (out / schema.TRIALS_FILE).exists()
    with pytest.raises(RecordingError, match=r"sphere\.mcap.*trial 's1'.*task is not 'cube_stacking'"):
        _tabulate(tmp_path, [_files(sim)[1], other])


def _damaged(sim, tmp_path, how) -> Path:
    data = bytearray(_files(sim)[0].read_bytes())
    good = scan_recording(_files(sim)[0]).good
    second = good[1][1]  # byte offset of the second chunk
    if how == "cut":
        data = data[: second + 200]  # cut inside the second chunk
    elif how == "flip":
        data[second + 500] ^= 0xFF  # inside the second chunk's compressed records
    elif how == "index":
        # a byte of the first message index record (between chunk 0 and chunk 1)
        data[second - 5] ^= 0x01
    elif how == "length":
        # the record length of chunk 1: the walk loses the record boundaries and resumes at
        # the next chunk through the summary's chunk index
        data[second + 2] ^= 0x01
    elif how == "length-cut":
        # the same, in a file also cut inside chunk 3: no summary, the walk searches for the
        # next well-formed chunk record
        data[second + 2] ^= 0x01
        data = data[: good[3][1] + 300]
    p = tmp_path / f"{how}.mcap"
    p.write_bytes(bytes(data))
    return p


@pytest.mark.parametrize("how", ["cut", "flip", "index", "length"])
def test_damaged_files_rejected_and_nothing_written(tmp_path, sim, how, capsys):
    bad = _damaged(sim, tmp_path, how)
    out = tmp_path / "data"
    assert main(["tabulate", str(_files(sim)[1]), str(bad), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert f"{how}.mcap" in err and "byte offset" in err
    if how != "index":
        assert "chunk 1 at byte offset" in err
    assert not (out / schema.TRIALS_FILE).exists() and not (out / schema.TRAJECTORIES_FILE).exists()
    assert list(out.glob("*")) == [] if out.exists() else True
    with pytest.raises(RecordingError):
        read_recording(bad)


@pytest.mark.parametrize("how", ["cut", "flip", "index", "length", "length-cut"])
def test_salvage_keeps_intact_trials_exactly(tmp_path, sim, clean, how):
    _, trials, traj = clean
    bad = _damaged(sim, tmp_path, how)
    out = tmp_path / "data"
    assert main(["tabulate", str(bad), "--salvage", "--out", str(out)]) == 0
    got = pd.read_parquet(out / schema.TRIALS_FILE)
    got_traj = pd.read_parquet(out / schema.TRAJECTORIES_FILE)
    report = json.loads((out / "salvage.json").read_text())
    assert report["damaged_files"] == 1
    entry = report["damaged"][0]
    assert entry["file"].endswith(f"{how}.mcap") and entry["damage"]
    # simulate's chunk metadata sits after the chunks: lost with a cut
    assert entry["trials_expected"] == (None if how.endswith("cut") else 300)
    big = trials[trials.recording.str.endswith("big/chunk-000000.mcap")]
    if how == "index":  # damage outside the chunks: every trial survives
        assert len(got) == len(big) and entry["trials_dropped_incomplete"] == []
    else:
        assert 0 < len(got) < len(big)
        assert entry["trials_kept"] == len(got)
        assert entry["missing_trial_indexes"] or entry["trials_after_the_cut_unknown"]
        assert entry["trials_after_the_cut_unknown"] == how.endswith("cut")
    if how.startswith("length"):  # chunk 1 lost; chunk 2 found again (and, uncut, the rest)
        assert entry["intact_chunks"] == (2 if how == "length-cut" else len(scan_recording(_files(sim)[0]).good) - 1)
    # every kept row is exactly the clean row; no kept trajectory is partial
    ref = big.set_index("trial_id").loc[got.trial_id]
    cols = [c for c in got.columns if c not in ("trial_id", "recording")]
    pd.testing.assert_frame_equal(got.set_index("trial_id")[cols], ref[cols], check_categorical=False)
    ref_traj = traj[traj.trial_id.isin(got.trial_id)].reset_index(drop=True)
    pd.testing.assert_frame_equal(got_traj.reset_index(drop=True), ref_traj, check_categorical=False)
    lost = set(big.trial_id) - set(got.trial_id)
    assert set(entry["trials_dropped_incomplete"]) <= lost


def test_iter_chunks_strict_names_the_chunk(tmp_path, sim):
    bad = _damaged(sim, tmp_path, "flip")
    with pytest.raises(RecordingError, match=r"flip\.mcap: damaged MCAP: chunk 1 at byte offset \d+: chunk (CRC mismatch|cannot be decompressed)"):
        for _ in iter_chunks(bad):
            pass


def test_sim_and_real_mixed(tmp_path, sim, monkeypatch):
    sheet = tmp_path / "ur3.csv"
    sheet.write_text(
        "trial_id,task,robot,operator,timestamp,xOff,yOff,dropOff,onTop\n"
        "u1,cube_stacking,ur3,eve,2026-12-01T10:00:00Z,0.01,0.02,0.035,no\n"
        "u2,cube_stacking,ur3,eve,2026-12-01T10:01:00Z,0,0,0.005,yes\n"
    )
    monkeypatch.chdir(tmp_path)
    assert main(["ingest", "ur3.csv", "--out", "real", "--allow-missing", "colorUp,colorDown"]) == 0
    assert main(["tabulate", str(_files(sim)[1]), "real", "--out", "data"]) == 0
    trials = pd.read_parquet(tmp_path / "data" / schema.TRIALS_FILE)
    assert trials.source.value_counts().to_dict() == {"sim": 60, "real": 2}
    real = trials[trials.source == "real"]
    assert real.recording.tolist() == ["real/ur3.mcap"] * 2
    assert real.robot.tolist() == ["ur3", "ur3"] and real.seed.isna().all() and real.colorUp.isna().all()
    assert real.onTop.tolist() == [False, True] and real.xOff.tolist() == [0.01, 0.0]


def test_same_inputs_same_bytes(tmp_path, sim):
    outs = []
    for name in ("a", "b"):
        out = tmp_path / name
        # the folder and a file inside it: the file is read once
        assert main(["tabulate", str(sim / "small"), str(_files(sim)[1]), "--out", str(out)]) == 0
        outs.append([(out / f).read_bytes() for f in (schema.TRIALS_FILE, schema.TRAJECTORIES_FILE)])
    assert outs[0] == outs[1]
    assert len(pd.read_parquet(tmp_path / "a" / schema.TRIALS_FILE)) == 60


def test_a_ros_bag_is_not_a_trial_recording(tmp_path, sim):
    from pipeline.rosbag import write_tf_bag

    rec = read_recording(_files(sim)[1])
    bag = tmp_path / "bag.mcap"
    with open(bag, "wb") as f:
        write_tf_bag(f, next(iter(rec.trajectories.values())), {"cube_down": "cube_down", "cube_up": "cube_up"})
    with pytest.raises(RecordingError, match=r"bag\.mcap: holds no trial messages"):
        _tabulate(tmp_path, [_files(sim)[1], bag])
