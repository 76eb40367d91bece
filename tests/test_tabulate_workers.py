"""tabulate --workers: files decoded on worker processes, written in file order. The Parquet
bytes, the salvage report and the first error do not depend on the number of workers."""

import shutil
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from pipeline import schema
from pipeline.cli import main
from pipeline.recording.reader import scan_recording
from pipeline.simulate import make_plan, run_simulation

OUTPUTS = (schema.TRIALS_FILE, schema.TRAJECTORIES_FILE)


@pytest.fixture(scope="module")
def recs(tmp_path_factory) -> Path:
    """Real pybullet cube trials in 4 files of 40 (several MCAP chunks each), sphere trials in
    2 files, and a real robot's sheet ingested to MCAP."""
    root = tmp_path_factory.mktemp("recs")
    plan = make_plan("cube_stacking", 160, seed=11, chunk_size=40, trajectories="all")
    run_simulation(plan, root / "sim", {"git_commit": "test"}, workers=1)
    plan = make_plan("sphere_dropping", 80, seed=12, chunk_size=40, trajectories="all")
    run_simulation(plan, root / "sphere", {"git_commit": "test"}, workers=1)
    sheet = root / "ur3.csv"
    sheet.write_text(
        "trial_id,task,robot,operator,timestamp,xOff,yOff,dropOff,onTop\n"
        "u1,cube_stacking,ur3,eve,2026-12-01T10:00:00Z,0.01,0.02,0.035,no\n"
        "u2,cube_stacking,ur3,eve,2026-12-01T10:01:00Z,0,0,0.005,yes\n"
    )
    assert main(["ingest", str(sheet), "--out", str(root / "real"), "--allow-missing", "colorUp,colorDown"]) == 0
    (root / "params.yaml").write_text("tabulate:\n  batch_rows: 37\n")  # many row groups
    assert len(list((root / "sim").glob("*.mcap"))) == 4
    assert len(scan_recording(root / "sim" / schema.chunk_name(0)).good) >= 2
    return root


def _run(root: Path, out: Path, workers: int, *inputs: str, extra=()) -> int:
    return main(["tabulate", "--params", str(root / "params.yaml"), *inputs, "--out", str(out),
                 "--workers", str(workers), *extra])


def _bytes(out: Path, names=OUTPUTS) -> list[bytes]:
    return [(out / n).read_bytes() for n in names]


@pytest.mark.parametrize("task", ["cube_stacking", "sphere_dropping"])
def test_same_bytes_whatever_the_workers(recs, tmp_path, task, monkeypatch):
    monkeypatch.chdir(recs)  # the recording column holds paths relative to the cwd
    inputs = ["sim", "real"] if task == "cube_stacking" else ["sphere"]
    outs = {}
    counts = (1, 2, 3) if task == "cube_stacking" else (1, 2)
    for w in counts:
        assert _run(recs, tmp_path / f"w{w}", w, *inputs) == 0
        outs[w] = _bytes(tmp_path / f"w{w}")
    assert all(outs[w] == outs[1] for w in counts)
    trials = pq.read_table(tmp_path / "w2" / schema.TRIALS_FILE)
    traj = pq.ParquetFile(tmp_path / "w2" / schema.TRAJECTORIES_FILE)
    n = 162 if task == "cube_stacking" else 80
    assert trials.num_rows == n and len(set(trials.column("trial_id").to_pylist())) == n
    # rows in the files' order, the files in the order given
    recording = trials.column("recording").to_pylist()
    expected = sorted(f"{inputs[0]}/{p.name}" for p in (recs / inputs[0]).glob("*.mcap"))
    if task == "cube_stacking":
        expected.append("real/ur3.mcap")
    assert list(dict.fromkeys(recording)) == expected
    meta = pq.read_metadata(tmp_path / "w2" / schema.TRIALS_FILE)
    sizes = [meta.row_group(i).num_rows for i in range(meta.num_row_groups)]
    assert len(sizes) >= 2 and min(sizes[:-1]) >= 37  # a group is written once 37 rows are buffered
    assert traj.num_row_groups >= 2 and traj.metadata.num_rows > 0


def test_salvage_same_bytes_and_report(recs, tmp_path, caplog):
    data = bytearray((recs / "sim" / schema.chunk_name(1)).read_bytes())
    data[scan_recording(recs / "sim" / schema.chunk_name(1)).good[1][1] + 500] ^= 0xFF
    folder = tmp_path / "rec"
    shutil.copytree(recs / "sim", folder)
    (folder / schema.chunk_name(1)).write_bytes(bytes(data))
    outs = []
    for w in (1, 2):
        out = tmp_path / f"w{w}"
        assert _run(recs, out, w, str(folder), extra=["--salvage"]) == 0
        outs.append(_bytes(out, (*OUTPUTS, schema.SALVAGE_REPORT_FILE)))
        # the warning is logged by this process (a worker has no log handler), once
        warned = [r.getMessage() for r in caplog.records if "damaged, salvaged" in r.getMessage()]
        assert len(warned) == 1 and f"{schema.chunk_name(1)}: damaged, salvaged 1 intact chunk(s): chunk 1 at byte offset" in warned[0], (w, warned)
        caplog.clear()
    assert outs[0] == outs[1]
    assert b'"damaged_files": 1' in outs[1][2] and schema.chunk_name(1).encode() in outs[1][2]
    assert 0 < pq.read_metadata(tmp_path / "w2" / schema.TRIALS_FILE).num_rows < 160


def _late_damage(tmp_path: Path) -> Path:
    """4000 trials with trajectories, the file cut inside its last chunk: its error comes after
    every other chunk is read (about half a second)."""
    import numpy as np

    from pipeline.recording.writer import TrialWriter
    from pipeline.tasks import load_task
    from pipeline.trajectory import Trajectory

    spec = load_task("cube_stacking")
    full = tmp_path / "full.mcap"
    t = np.arange(30) / 30.0
    with open(full, "wb") as f:
        w = TrialWriter(f, spec, {})
        for k in range(4000):
            trial = {"trial_id": f"late-{k}", "task": "cube_stacking", "source": "sim", "xOff": 0.01, "yOff": 0.0,
                     "dropOff": 0.05, "colorUp": "Red", "colorDown": "Blue", "onTop": bool(k % 2)}
            pos = np.stack([np.zeros((30, 3)), np.c_[np.zeros(30), np.zeros(30), 0.1 - 0.05 * t]])
            w.write_trial(trial, Trajectory(spec.bodies, t, pos, np.tile([0.0, 0.0, 0.0, 1.0], (2, 30, 1))))
        w.finish()
    last = scan_recording(full).good[-1][1]
    p = tmp_path / "late.mcap"
    p.write_bytes(full.read_bytes()[: last + 100])
    return p


def test_a_workers_error_is_the_first_files_and_nothing_is_written(recs, tmp_path, capsys):
    late = _late_damage(tmp_path)
    quick = tmp_path / "quick.mcap"
    quick.write_bytes(b"not an MCAP file at all")  # fails at once, on the other worker, before late.mcap does
    out = tmp_path / "data"
    out.mkdir()
    for name in OUTPUTS:  # the tables of an earlier run stay as they were
        (out / name).write_bytes(b"earlier")
    errors = {}
    for w in (1, 2):
        assert _run(recs, out, w, str(late), str(quick), "--task", "cube_stacking") == 2
        errors[w] = capsys.readouterr().err
        assert _bytes(out) == [b"earlier", b"earlier"]
        assert sorted(p.name for p in out.iterdir()) == sorted(OUTPUTS)  # no temporary file left
    assert errors[1] == errors[2]
    assert "late.mcap: damaged MCAP" in errors[2] and "quick.mcap" not in errors[2]
    assert "--salvage keeps the intact chunks" in errors[2]


def test_a_file_without_trials_in_a_worker(recs, tmp_path, capsys):
    from pipeline.rosbag import write_tf_bag
    from pipeline.recording.reader import read_recording

    rec = read_recording(recs / "sim" / schema.chunk_name(3))
    bag = tmp_path / "bag.mcap"
    with open(bag, "wb") as f:
        write_tf_bag(f, next(iter(rec.trajectories.values())), {"cube_down": "cube_down", "cube_up": "cube_up"})
    errors = []
    for w in (1, 2):
        assert _run(recs, tmp_path / "data", w, str(recs / "sim"), str(bag)) == 2
        errors.append(capsys.readouterr().err)
    assert errors[0] == errors[1] and "bag.mcap: holds no trial messages" in errors[1]
    assert not (tmp_path / "data" / schema.TRIALS_FILE).exists()


def test_duplicates_across_files_on_workers(recs, tmp_path, capsys):
    folder = tmp_path / "rec"
    shutil.copytree(recs / "sim", folder)
    shutil.copy(folder / schema.chunk_name(1), folder / "zz-copy.mcap")
    errors = []
    for w in (1, 2):
        assert _run(recs, tmp_path / "data", w, str(folder)) == 2
        errors.append(capsys.readouterr().err)
    assert errors[0] == errors[1]
    assert f"{schema.chunk_name(1)} and in " in errors[1] and "zz-copy.mcap" in errors[1]
    assert "(40 duplicate(s) in all)" in errors[1]
    assert not (tmp_path / "data" / schema.TRIALS_FILE).exists()


def test_workers_must_not_be_negative(recs, tmp_path, capsys):
    assert _run(recs, tmp_path / "data", -1, str(recs / "sim")) == 2
    assert "--workers -1" in capsys.readouterr().err


def test_imap_in_order_keeps_the_jobs_order():
    from pipeline.progress import imap_in_order

    jobs = [(i,) for i in range(9)]
    got = list(imap_in_order(int, jobs, 2, ahead=3))
    assert got == list(range(9))
    assert list(imap_in_order(abs, [(-3,), (4,)], 1)) == [3, 4]


def test_tables_sent_back_keep_their_chunks():
    import pyarrow as pa

    from pipeline.tables import _pack, _unpack

    one = pa.table({"a": [1, 2, 3], "b": pa.array(["x", "y", "x"]).dictionary_encode()})
    assert isinstance(_pack(one), bytes) and _unpack(_pack(one)).equals(one)
    two = pa.concat_tables([one, one])  # columns of two chunks: sent as they are
    back = _unpack(_pack(two))
    assert back.equals(two) and [c.num_chunks for c in back.columns] == [2, 2]


def test_the_bar_counts_every_file_with_workers(recs, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("WHYFAIL_PROGRESS", "1")
    assert _run(recs, tmp_path / "data", 2, str(recs / "sim"), str(recs / "real")) == 0
    err = capsys.readouterr().err
    assert "tabulate: 100%" in err and "5/5 file" in err
