"""ingest: operator sheets validated all or nothing, real trials written to MCAP, idempotent."""

import re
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
# HEADER has no colorDown column: the operator says it was not recorded.
ALLOW = ("colorDown",)
ALLOW_ARGS = ["--allow-missing", "colorDown"]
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
    sheet = parse_sheet(_write(sheet_dir / "tiago.csv", [HEADER, *ROWS], bom=True, crlf=True), allow_missing=ALLOW)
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
    assert main(["ingest", str(sheet), "--out", str(out), *ALLOW_ARGS]) == 0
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
    assert main(["ingest", str(sheet), "--out", str(out), *ALLOW_ARGS]) == 0
    first = (out / "tiago.mcap").read_bytes()
    assert main(["ingest", str(sheet), "--out", str(out), *ALLOW_ARGS]) == 0
    assert (out / "tiago.mcap").read_bytes() == first
    assert sorted(p.name for p in out.iterdir()) == ["tiago.mcap"]


def _problems(sheet_dir, lines, **kw) -> list[tuple[int, str, str]]:
    with pytest.raises(SheetError) as e:
        parse_sheet(_write(sheet_dir / "s.csv", lines, **kw), allow_missing=ALLOW)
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
    assert main(["ingest", str(sheet), "--out", str(out), *ALLOW_ARGS]) == 2
    err = capsys.readouterr().err
    assert "bad.csv: rejected, 3 problem(s); nothing was written" in err
    assert "line 2, column 'xOff'" in err and "centimetres typed as metres" in err
    assert "line 4, column 'onTop'" in err and "line 5, column 'dropOff'" in err
    assert not out.exists() or not list(out.glob("*.mcap"))


def test_different_outcome_already_ingested_is_rejected(sheet_dir, tmp_path, capsys):
    out = tmp_path / "real"
    assert main(["ingest", str(_write(sheet_dir / "a.csv", [HEADER, *ROWS])), "--out", str(out), *ALLOW_ARGS]) == 0
    before = (out / "a.mcap").read_bytes()
    flipped = [HEADER, ROWS[0], ROWS[1].replace("Failure", "success")]
    # the same sheet re-ingested with r2's outcome changed
    assert main(["ingest", str(_write(sheet_dir / "a.csv", flipped)), "--out", str(out), *ALLOW_ARGS]) == 2
    assert ("line 3, column 'onTop': trial 'r2': onTop False in a.mcap, True in this sheet; pass --overwrite "
            "to replace the ingested outcome") in capsys.readouterr().err
    # another sheet repeating r1 (same outcome) would duplicate it
    assert main(["ingest", str(_write(sheet_dir / "b.csv", [HEADER, ROWS[0]])), "--out", str(out), *ALLOW_ARGS]) == 2
    assert "already ingested from another sheet, in a.mcap" in capsys.readouterr().err
    assert (out / "a.mcap").read_bytes() == before and not (out / "b.mcap").exists()


def test_a_corrected_outcome_replaces_its_own_output_with_overwrite(sheet_dir, tmp_path, caplog):
    out = tmp_path / "real"
    assert main(["ingest", str(_write(sheet_dir / "a.csv", [HEADER, *ROWS])), "--out", str(out), *ALLOW_ARGS]) == 0
    assert [t["onTop"] for t in read_recording(out / "a.mcap").trials] == [True, False, False, True]
    # the operator fixes r2's outcome in the same sheet at the same path
    fixed = _write(sheet_dir / "a.csv", [HEADER, ROWS[0], ROWS[1].replace("Failure", "success"), *ROWS[2:]])
    with caplog.at_level("WARNING"):
        assert main(["ingest", str(fixed), "--out", str(out), "--overwrite", *ALLOW_ARGS]) == 0
    assert [t["onTop"] for t in read_recording(out / "a.mcap").trials] == [True, True, False, True]
    warned = [r.getMessage() for r in caplog.records if "outcome corrected" in r.getMessage()]
    assert len(warned) == 1 and "a.csv: line 3: trial 'r2': onTop False in a.mcap, True in this sheet" in warned[0]
    # a trial of another sheet's output is not this sheet's to correct, even with --overwrite
    other = _write(sheet_dir / "b.csv", [HEADER, ROWS[2].replace(",blue,0,", ",blue,1,")])
    before = (out / "a.mcap").read_bytes()
    assert main(["ingest", str(other), "--out", str(out), "--overwrite", *ALLOW_ARGS]) == 2
    assert (out / "a.mcap").read_bytes() == before and not (out / "b.mcap").exists()


def test_one_bad_sheet_writes_nothing(sheet_dir, tmp_path):
    good = _write(sheet_dir / "good.csv", [HEADER, *ROWS])
    bad = _write(sheet_dir / "bad.csv", [HEADER, ROWS[0].replace("r1", "r9").replace("yes", "perhaps")])
    out = tmp_path / "real"
    assert main(["ingest", str(good), str(bad), "--out", str(out), *ALLOW_ARGS]) == 2
    assert not (out / "good.mcap").exists()


def test_sphere_sheet_keeps_curvature_missing(tmp_path):
    lines = [
        "trial_id,task,robot,operator,timestamp,xOff,yOff,contType,contSize,contHeight,inCont",
        "s1,sphere_dropping,tiago,bob,2026-12-02T09:00:00Z,0.03,0,bowl,0.18,0.06,success",
    ]
    sheet = parse_sheet(_write(tmp_path / "sphere.csv", lines), allow_missing=("contCurvature", "contColor"))
    t = sheet.trials[0].trial
    assert t["contType"] == "Bowl" and t["contCurvature"] is None and t["scalingFactor"] is None
    assert t["inCont"] is True and t["contSize"] == pytest.approx(0.18)


# --- columns of model variables, fixed relations of the spec --------------------------------


def test_missing_model_column_is_refused_naming_it(sheet_dir, tmp_path, capsys):
    no_x = [HEADER.replace(",xOff", ""), *[",".join(r.split(",")[:5] + r.split(",")[6:]) for r in ROWS]]
    problems = _problems(sheet_dir, no_x)
    assert [(ln, col) for ln, col, _ in problems] == [(1, "xOff")], problems
    assert "--allow-missing xOff" in problems[0][2]
    # colorDown too when it is not allowed: each absent model variable is named
    with pytest.raises(SheetError) as e:
        parse_sheet(sheet_dir / "s.csv")
    assert sorted(col for _, col, _ in e.value.problems) == ["colorDown", "xOff"]
    # allowed: stored as missing; an empty cell stays a missing value as before
    sheet = parse_sheet(sheet_dir / "s.csv", allow_missing=("xOff", "colorDown"))
    assert all(rt.trial["xOff"] is None for rt in sheet.trials) and sheet.trials[0].trial["yOff"] == 0.0
    out = tmp_path / "real"
    assert main(["ingest", str(sheet_dir / "s.csv"), "--out", str(out), *ALLOW_ARGS]) == 2
    err = capsys.readouterr().err
    assert "line 1, column 'xOff': no column for xOff, a variable of the cube_stacking model" in err
    assert not out.exists() or not list(out.glob("*.mcap"))
    assert main(["ingest", str(sheet_dir / "s.csv"), "--out", str(out), "--allow-missing", "xOff,colorDown"]) == 0
    assert main(["ingest", str(sheet_dir / "s.csv"), "--out", str(out), "--allow-missing", "xOff",
                 "--allow-missing", "colorDown"]) == 0


def test_allow_missing_names_a_variable_of_the_task(sheet_dir):
    with pytest.raises(SheetError) as e:
        parse_sheet(_write(sheet_dir / "s.csv", [HEADER, ROWS[0]]), allow_missing=("colorDown", "contType"))
    assert [(ln, col) for ln, col, _ in e.value.problems] == [(1, "")]
    assert "--allow-missing contType: not a variable of cube_stacking" in e.value.problems[0][2]


def test_a_variable_outside_the_model_may_be_absent(tmp_path):
    # scalingFactor is an experiment knob (model: false): no column needed, no flag needed
    lines = [
        "trial_id,task,robot,operator,timestamp,xOff,yOff,contType,contSize,contHeight,contCurvature,contColor,inCont",
        "s1,sphere_dropping,tiago,bob,2026-12-02T09:00:00Z,0.03,0,bowl,0.18,0.06,High,Red,success",
    ]
    sheet = parse_sheet(_write(tmp_path / "sphere.csv", lines))
    assert sheet.trials[0].trial["scalingFactor"] is None and sheet.warnings == ()


SPHERE_HEADER = "trial_id,task,robot,operator,timestamp,xOff,yOff,contType,contSize,contHeight,contCurvature,contColor,inCont"


def _sphere_row(tid, cont, curvature):
    return f"{tid},sphere_dropping,tiago,bob,2026-12-02T09:00:00Z,0.03,0,{cont},0.18,0.06,{curvature},Red,success"


def test_category_contradicting_the_spec_relation_warns_listing_rows(tmp_path, caplog):
    lines = [SPHERE_HEADER, _sphere_row("s1", "Glass", "None"), _sphere_row("s2", "Bowl", "low"),
             _sphere_row("s3", "Plate", "High"), _sphere_row("s4", "Glass", ""), _sphere_row("s5", "bowl", "High")]
    path = _write(tmp_path / "tiago-2026-12-02.csv", lines)
    sheet = parse_sheet(path)
    assert len(sheet.warnings) == 1
    w = sheet.warnings[0]
    assert w.startswith("2 row(s) contradict the spec's fixed relation of contCurvature to contType "
                        "(Glass has None, Plate has Low, Bowl has High)")
    assert "line 3 (contType Bowl, contCurvature Low); line 4 (contType Plate, contCurvature High)" in w
    assert "line 2 " not in w and "line 5 " not in w and "line 6 " not in w
    # a warning, not an error: the rows are kept as the operator wrote them
    assert [rt.trial["contCurvature"] for rt in sheet.trials] == ["None", "Low", "High", None, "High"]
    with caplog.at_level("WARNING", logger="whyfail"):
        assert main(["ingest", str(path), "--out", str(tmp_path / "real")]) == 0
    assert any("tiago-2026-12-02.csv: 2 row(s) contradict" in r.getMessage() for r in caplog.records)


def test_spec_relation_is_checked_when_the_spec_is_read():
    import yaml
    from importlib import resources

    from pipeline.errors import SpecError
    from pipeline.tasks import parse_task

    raw = yaml.safe_load(resources.files("pipeline.tasks").joinpath("sphere_dropping", "task.yaml").read_text())
    curv = next(v for v in raw["variables"] if "determined_by" in v)
    for bad, message in [({"contType": {"Glass": "None", "Plate": "Low"}}, "must map each of contType's categories"),
                         ({"contType": {"Glass": "None", "Plate": "Low", "Bowl": "Steep"}}, "['Steep'] are not categories"),
                         ({"xOff": {"a": "None"}}, "must be a categorical variable")]:
        curv["determined_by"] = bad
        with pytest.raises(SpecError, match=re.escape(message)):
            parse_task(raw)


def test_spec_relation_is_what_the_simulator_measures(tmp_path):
    """The relation the ingest checks is the physics' own: each simulated container type has it."""
    from pipeline.simulate import make_plan, run_simulation
    from pipeline.tasks import load_task

    run_simulation(make_plan("sphere_dropping", 12, seed=1, chunk_size=12, trajectories="none"), tmp_path, {}, workers=1)
    trials = read_recording(tmp_path / schema.chunk_name(0), trajectories=False).trials
    parent, mapping = load_task("sphere_dropping").variable("contCurvature").determined_by
    seen = {(t[parent], t["contCurvature"]) for t in trials}
    assert {a for a, _ in seen} == set(mapping)  # every type drawn in 12 trials (seed 1)
    assert seen == set(mapping.items())


# --- sheet names and outputs that cannot collide -------------------------------------------

REPO = Path(__file__).resolve().parents[1]


def test_shipped_sheets_are_named_robot_date_and_listed_in_params_yaml():
    import yaml

    sheets = sorted(p.relative_to(REPO).as_posix() for p in (REPO / "recordings" / "real").glob("*/*.csv"))
    assert len(sheets) == 4  # cube: tiago, ur3; sphere: tiago; tower: tiago
    # dvc.yaml's ingest runs one stage per params.yaml real.sheets entry: every shipped sheet
    # is one, under its task and robot, and every entry is a shipped sheet.
    params = yaml.safe_load((REPO / "params.yaml").read_text())
    entries = params["real"]["sheets"]
    listed = sorted(f"recordings/real/{e['task']}/{e['sheet']}.csv" for e in entries.values())
    assert listed == sheets
    assert all(key == f"{e['task']}-{e['robot']}" and e["sheet"].startswith(f"{e['robot']}-") for key, e in entries.items())
    stage = yaml.safe_load((REPO / "dvc.yaml").read_text())["stages"]["ingest"]
    assert stage["foreach"] == "${real.sheets}"
    assert "recordings/real/${item.task}/${item.sheet}.csv" in stage["do"]["deps"]
    assert stage["do"]["outs"] == ["recordings/real/${item.task}/${item.sheet}.mcap"]
    # every task with real trials is one of the pipeline's, and its tabulate reads its real folder
    assert set(params["real"]["tasks"]) == {e["task"] for e in entries.values()} <= set(params["tasks"])
    assert all(params["tasks"][t]["real"] == f"recordings/real/{t}" for t in params["real"]["tasks"])
    for rel in sheets:
        sheet = parse_sheet(REPO / rel)  # every model column present, nothing contradicts the spec
        assert sheet.warnings == ()
        robots = {rt.trial["robot"] for rt in sheet.trials}
        days = {rt.trial["timestamp"][:10] for rt in sheet.trials}
        assert Path(rel).name == f"{robots.pop()}-{days.pop()}.csv" and not robots and not days


def _ingest(sheet: Path, out: Path, *extra) -> int:
    return main(["ingest", str(sheet), "--out", str(out), *ALLOW_ARGS, *extra])


def test_refuses_to_replace_the_output_of_another_sheet(tmp_path, capsys):
    from pipeline.recording.reader import read_metadata

    out = tmp_path / "real"
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    first = _write(tmp_path / "a" / "tiago.csv", [HEADER, *[r.replace(",bags/r1.mcap", ",") for r in ROWS]])
    assert _ingest(first, out) == 0
    before = (out / "tiago.mcap").read_bytes()
    meta = read_metadata(out / "tiago.mcap")[schema.RUN_METADATA]
    assert meta["sheet"] == "../a/tiago.csv" and len(meta["sheet_sha256"]) == 64
    # the same file name from another folder, other trials: refused, naming the first sheet
    other = _write(tmp_path / "b" / "tiago.csv", [HEADER, ROWS[2].replace("r3", "q1")])
    assert _ingest(other, out) == 2
    err = capsys.readouterr().err
    assert "would replace tiago.mcap, but it was written from another sheet, ../a/tiago.csv" in err
    assert (out / "tiago.mcap").read_bytes() == before
    # the same content from another folder is the same sheet
    copy = tmp_path / "b" / "same" / "tiago.csv"
    copy.parent.mkdir()
    copy.write_bytes(first.read_bytes())
    assert _ingest(copy, out) == 0
    assert _ingest(first, out) == 0
    assert read_metadata(out / "tiago.mcap")[schema.RUN_METADATA]["sheet"] == "../a/tiago.csv"
    # a new sheet saved over the old one at the same path (no trial in common): refused
    first.write_text("\n".join([HEADER, ROWS[2].replace("r3", "n1")]) + "\n")
    assert _ingest(first, out) == 2
    assert "holds 4 trials of an earlier sheet at this path" in capsys.readouterr().err
    # the same sheet edited (a row fixed, a row added, a row removed): replaces its own output
    first.write_text("\n".join([HEADER, ROWS[0].replace(",bags/r1.mcap", ","), ROWS[2], ROWS[3].replace("Green", "Red"),
                                ROWS[2].replace("r3", "r5")]) + "\n")
    assert _ingest(first, out) == 0
    assert [t["trial_id"] for t in read_recording(out / "tiago.mcap").trials] == ["r1", "r3", "r4", "r5"]
    # --overwrite replaces what another sheet wrote
    assert _ingest(other, out) == 2
    assert _ingest(other, out, "--overwrite") == 0
    assert [t["trial_id"] for t in read_recording(out / "tiago.mcap").trials] == ["q1"]
