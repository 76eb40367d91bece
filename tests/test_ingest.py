"""ingest: operator sheets validated all or nothing, real trials written to MCAP, idempotent."""

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from pipeline import schema
from pipeline.cli import main
from pipeline.errors import SheetError
from pipeline.ingest import parse_sheet
from pipeline.recording.reader import read_recording
from pipeline.rosbag import write_tf_bag
from pipeline.trajectory import Trajectory

HEADER = "trial_id,task,robot,operator,timestamp,xOff,yOff,dropOff,colorUp,onTop,recording,notes"
ROWS = [
    "r1,cube_stacking,tiago,ann,2026-12-01T10:00:00Z,0.01,0.0,0.02,Red,yes,bags/r1.mcap,first",
    "r2,cube_stacking,tiago,ann,2026-12-01T10:01:00+01:00,,0.01,0.05,,Failure,,",
    "r3,cube_stacking,tiago,ann,2026-12-01T10:02:00,0.02,0.02,0.035,blue,0,,",
    "r4,cube_stacking,tiago,ann,2026-12-01T10:03:00Z,-0.01,0,0.005,Green,TRUE,,",
]


def _trajectory() -> Trajectory:
    t = np.linspace(0.0, 0.6, 19)
    pos = np.zeros((2, 19, 3))
    pos[0, :, 2] = 0.025
    pos[1, :, 0] = 0.01
    pos[1, :, 2] = 0.095 - 0.02 * t
    return Trajectory(("cube_down", "cube_up"), t, pos, np.tile([0.0, 0, 0, 1], (2, 19, 1)))


def _write(path: Path, lines, bom=False, crlf=False) -> Path:
    nl = "\r\n" if crlf else "\n"
    text = nl.join(lines) + nl
    path.write_bytes((b"\xef\xbb\xbf" if bom else b"") + text.encode())
    return path


@pytest.fixture
def sheet_dir(tmp_path) -> Path:
    (tmp_path / "bags").mkdir()
    with open(tmp_path / "bags" / "r1.mcap", "wb") as f:
        write_tf_bag(f, _trajectory(), {"cube_down": "cube_down", "cube_up": "cube_up"}, start_ns=42_000_000_000)
    return tmp_path


def test_valid_sheet_with_bom_and_crlf(sheet_dir):
    sheet = parse_sheet(_write(sheet_dir / "tiago.csv", [HEADER, *ROWS], bom=True, crlf=True))
    assert sheet.spec.name == "cube_stacking"
    t = [rt.trial for rt in sheet.trials]
    assert [x["onTop"] for x in t] == [True, False, False, True]
    assert t[0]["source"] == "real" and t[0]["robot"] == "tiago" and t[0]["operator"] == "ann"
    assert t[0]["notes"] == "first" and t[1]["notes"] is None
    assert t[2]["colorUp"] == "Blue"  # any case, stored as the spec spells it
    # missing: empty cell (r2 xOff, colorUp) and absent column (colorDown) -> null, never invented
    assert t[1]["xOff"] is None and t[1]["colorUp"] is None and all(x["colorDown"] is None for x in t)
    assert sheet.trials[0].trajectory is not None and sheet.trials[1].trajectory is None
    np.testing.assert_allclose(sheet.trials[0].trajectory.positions, _trajectory().positions)


def test_ingest_then_tabulate_stores_missing_as_null(sheet_dir, tmp_path):
    sheet = _write(sheet_dir / "tiago.csv", [HEADER, *ROWS], crlf=True)
    out = tmp_path / "real"
    assert main(["ingest", str(sheet), "--out", str(out)]) == 0
    rec = read_recording(out / "tiago.mcap")
    assert [t["trial_id"] for t in rec.trials] == ["r1", "r2", "r3", "r4"]
    assert set(rec.trajectories) == {"r1"}
    data = tmp_path / "data"
    assert main(["tabulate", str(out), "--out", str(data)]) == 0
    trials = pd.read_parquet(data / schema.TRIALS_FILE)
    assert trials.xOff.isna().tolist() == [False, True, False, False]
    assert trials.colorDown.isna().all() and trials.seed.isna().all()
    assert trials.onTop.tolist() == [True, False, False, True]
    traj = pd.read_parquet(data / schema.TRAJECTORIES_FILE)
    assert set(traj.trial_id) == {"r1"} and len(traj) == 2 * 19
    np.testing.assert_allclose(traj[traj.body == "cube_up"].z.to_numpy(), _trajectory().positions[1, :, 2])


def test_reingest_is_idempotent(sheet_dir, tmp_path):
    sheet = _write(sheet_dir / "tiago.csv", [HEADER, *ROWS])
    out = tmp_path / "real"
    assert main(["ingest", str(sheet), "--out", str(out)]) == 0
    first = (out / "tiago.mcap").read_bytes()
    assert main(["ingest", str(sheet), "--out", str(out)]) == 0
    assert (out / "tiago.mcap").read_bytes() == first
    assert sorted(p.name for p in out.iterdir()) == ["tiago.mcap"]


def _problems(sheet_dir, lines, **kw) -> list[tuple[int, str, str]]:
    with pytest.raises(SheetError) as e:
        parse_sheet(_write(sheet_dir / "s.csv", lines, **kw))
    return e.value.problems


@pytest.mark.parametrize(
    "lines, line, column, message",
    [
        ([HEADER + ",color", *[r + ",x" for r in ROWS]], 1, "color", "unknown column"),
        ([HEADER.replace(",operator", ""), *[r.replace(",ann", "") for r in ROWS]], 1, "operator", "missing required column"),
        ([HEADER, ROWS[0], ROWS[1].replace("Failure", "maybe")], 3, "onTop", "'maybe' is not an outcome label"),
        ([HEADER, ROWS[0], ROWS[2].replace("0.02,0.02", "5cm,0.02")], 3, "xOff", "'5cm' is not a number"),
        ([HEADER, ROWS[0], ROWS[2].replace("0.035", "3.5")], 3, "dropOff", "outside the physical range"),
        ([HEADER, ROWS[0], ROWS[1], ROWS[0].replace("yes", "no")], 4, "trial_id", "duplicate trial_id 'r1' (first on line 2)"),
        ([HEADER, ROWS[1], ROWS[0].replace("bags/r1", "bags/none")], 3, "recording", "does not exist"),
        ([HEADER, ROWS[0].replace("bags/r1.mcap", "s.csv")], 2, "recording", "not a readable ROS 2 MCAP bag"),
        ([HEADER, ROWS[2].replace("2026-12-01T10:02:00", "yesterday")], 2, "timestamp", "not an ISO 8601"),
        ([HEADER, ROWS[2].replace("blue", "purple")], 2, "colorUp", "'purple' is not one of"),
        ([HEADER, ROWS[2].replace("cube_stacking", "cube_stack")], 2, "task", "unknown task 'cube_stack'"),
        ([HEADER, ROWS[2] + ",extra"], 2, "", "row has 13 cells, the header has 12"),
        ([HEADER], 1, "", "header but no trial rows"),
        ([""], 1, "", "empty"),
    ],
)
def test_each_validation_case(sheet_dir, lines, line, column, message):
    problems = _problems(sheet_dir, lines)
    assert any(ln == line and col == column and message in msg for ln, col, msg in problems), problems


def test_every_bad_row_listed_and_nothing_written(sheet_dir, tmp_path, capsys):
    lines = [
        HEADER,
        ROWS[0].replace("0.01", "1.5"),  # line 2: xOff in cm typed as m
        ROWS[1],
        ROWS[2].replace(",0,", ",nope,"),  # line 4: bad label
        ROWS[3].replace("0.005", "0.5cm"),  # line 5: not a number
    ]
    sheet = _write(sheet_dir / "bad.csv", lines, bom=True, crlf=True)
    out = tmp_path / "real"
    assert main(["ingest", str(sheet), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "bad.csv: rejected, 3 problem(s); nothing was written" in err
    assert "line 2, column 'xOff'" in err and "centimetres typed as metres" in err
    assert "line 4, column 'onTop'" in err and "line 5, column 'dropOff'" in err
    assert not out.exists() or not list(out.glob("*.mcap"))


def test_different_outcome_already_ingested_is_rejected(sheet_dir, tmp_path, capsys):
    out = tmp_path / "real"
    assert main(["ingest", str(_write(sheet_dir / "a.csv", [HEADER, *ROWS])), "--out", str(out)]) == 0
    before = (out / "a.mcap").read_bytes()
    flipped = [HEADER, ROWS[0], ROWS[1].replace("Failure", "success")]
    # the same sheet re-ingested with r2's outcome changed
    assert main(["ingest", str(_write(sheet_dir / "a.csv", flipped)), "--out", str(out)]) == 2
    assert "line 3, column 'onTop': trial 'r2' was already ingested in a.mcap with onTop=False" in capsys.readouterr().err
    # another sheet repeating r1 (same outcome) would duplicate it
    assert main(["ingest", str(_write(sheet_dir / "b.csv", [HEADER, ROWS[0]])), "--out", str(out)]) == 2
    assert "already ingested from another sheet, in a.mcap" in capsys.readouterr().err
    assert (out / "a.mcap").read_bytes() == before and not (out / "b.mcap").exists()


def test_one_bad_sheet_writes_nothing(sheet_dir, tmp_path):
    good = _write(sheet_dir / "good.csv", [HEADER, *ROWS])
    bad = _write(sheet_dir / "bad.csv", [HEADER, ROWS[0].replace("r1", "r9").replace("yes", "perhaps")])
    out = tmp_path / "real"
    assert main(["ingest", str(good), str(bad), "--out", str(out)]) == 2
    assert not (out / "good.mcap").exists()


def test_sphere_sheet_keeps_curvature_missing(tmp_path):
    lines = [
        "trial_id,task,robot,operator,timestamp,xOff,yOff,contType,contSize,contHeight,inCont",
        "s1,sphere_dropping,tiago,bob,2026-12-02T09:00:00Z,0.03,0,bowl,0.18,0.06,success",
    ]
    sheet = parse_sheet(_write(tmp_path / "sphere.csv", lines))
    t = sheet.trials[0].trial
    assert t["contType"] == "Bowl" and t["contCurvature"] is None and t["scalingFactor"] is None
    assert t["inCont"] is True and t["contSize"] == pytest.approx(0.18)
