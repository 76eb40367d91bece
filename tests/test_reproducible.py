"""Byte-reproducible outputs: what differs between runs (host, wall time, git commit, timings)
goes to `<output>.provenance.json` side logs, never into an output; the review's .rrd is
tracked by a digest of its decoded content. (Two whole clones: tests/test_end_to_end.py.)"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from pipeline import schema
from pipeline.cli import main
from pipeline.provenance import SUFFIX, provenance_path, run_context
from pipeline.recording.reader import read_metadata
from pipeline.review.digest import RrdError, main as digest_main, rrd_content, write_digest


def test_side_log_sits_beside_the_output_with_the_suffix_git_ignores():
    assert provenance_path("recordings/sim/cube_stacking") == Path("recordings/sim/cube_stacking.provenance.json")
    assert provenance_path("explanations/cube_stacking") == Path("explanations/cube_stacking.provenance.json")
    assert provenance_path("recordings/sim/cube_stacking/") == Path("recordings/sim/cube_stacking.provenance.json")
    ignored = (Path(__file__).resolve().parents[1] / ".gitignore").read_text().splitlines()
    assert "*" + SUFFIX in ignored
    assert set(run_context()) == {"host", "python_version", "platform", "git_commit", "created_utc"}


def test_two_simulate_runs_write_the_same_bytes_and_their_provenance_beside(tmp_path, capsys):
    outs = []
    for run in ("a", "b"):
        out = tmp_path / run / "cube_stacking"
        assert main(["simulate", "cube_stacking", "--trials", "6", "--chunk-size", "4", "--workers", "1", "--seed", "2", "--out", str(out)]) == 0
        outs.append(out)
    capsys.readouterr()
    files = [sorted(o.glob(schema.CHUNK_GLOB)) for o in outs]
    assert [p.name for p in files[0]] == [p.name for p in files[1]] and len(files[0]) == 2
    for a, b in zip(*files):
        assert a.read_bytes() == b.read_bytes(), a.name
    run = read_metadata(files[0][0])[schema.RUN_METADATA]
    assert not {"created_utc", "git_commit", "host", "python_version"} & set(run)
    side = json.loads((tmp_path / "a" / "cube_stacking.provenance.json").read_text())
    assert side["stage"] == "simulate" and side["trials"] == 6 and side["simulated"] == 6 and side["chunks_written"] == 2
    assert side["created_utc"] and side["host"] == run_context()["host"]
    # the side log is not inside the output folder (DVC hashes the folder)
    assert not list(outs[0].glob("*.json"))


def test_rrd_digest_names_a_missing_or_damaged_file(tmp_path, capsys):
    with pytest.raises(RrdError, match="nope.rrd: .rrd file not found"):
        rrd_content(tmp_path / "nope.rrd")
    bad = tmp_path / "bad.rrd"
    bad.write_bytes(b"not an rrd at all" * 10)
    with pytest.raises(RrdError, match="bad.rrd: not a readable .rrd file"):
        write_digest(bad)
    assert not (tmp_path / "bad.rrd.digest.json").exists()
    assert digest_main([str(bad)]) == 2
    assert "bad.rrd" in capsys.readouterr().err


def test_two_recordings_of_the_same_data_have_one_digest_and_other_data_another(tmp_path):
    import rerun as rr

    def record(path: Path, z: float) -> None:
        rec = rr.RecordingStream("whyfail", recording_id="digest-test")
        rec.save(str(path))
        rec.log("world/box", rr.Boxes3D(half_sizes=[[0.1, 0.1, 0.1]]), static=True)
        for i in range(5):
            rec.set_time("sim_time", duration=i * 0.1)
            rec.log("world/box", rr.Transform3D(translation=[0.0, 0.0, z * i]))
        rec.flush()
        rec.disconnect()

    paths = [tmp_path / f"{n}.rrd" for n in ("a", "b", "c")]
    record(paths[0], 0.01)
    record(paths[1], 0.01)
    record(paths[2], 0.02)
    assert paths[0].read_bytes() != paths[1].read_bytes()  # rerun's fresh ids
    a, b, c = (rrd_content(p) for p in paths)
    # 1 static box + 5 poses + the recording's properties (its start time left out)
    assert a == b and a["rows"] == 7 and a["entities"] == 2
    assert c["sha256"] != a["sha256"] and c["rows"] == a["rows"]
    d = json.loads(write_digest(paths[0]).read_text())
    assert d["sha256"] == a["sha256"] and d["rrd"] == "a.rrd"
