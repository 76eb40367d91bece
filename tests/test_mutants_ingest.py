"""ingest: the behaviours the broader tests let through, on small real sheets (CSV files):
values of an action after a failed one, the task a mixed sheet is read as, unknown
columns, the hint of a value that is not a number, an unreadable sheet, and outcome
corrections refused unless asked for."""

from __future__ import annotations

from pathlib import Path

import pytest

from pipeline.errors import SheetError
from pipeline.ingest import action_problems, check_against_ingested, parse_sheet
from pipeline.tasks import load_task

CUBE_HEADER = "trial_id,task,robot,operator,timestamp,xOff,yOff,dropOff,colorUp,colorDown,onTop"
CUBE_ROW = "{tid},cube_stacking,tiago,ann,2026-12-01T10:00:00Z,{x},0.0,0.02,Red,Blue,{ok}"
TOWER_HEADER = ("trial_id,task,robot,operator,timestamp,xOff_1,yOff_1,dropOff_1,onTop_1,xOff_2,yOff_2,dropOff_2,"
                "onTop_2,xOff_3,yOff_3,dropOff_3,onTop_3,towerX_1,towerX_2,towerStands")


def write(path: Path, *lines: str) -> Path:
    path.write_text("\n".join(lines) + "\n")
    return path


def problems(path: Path, **kw) -> list[tuple[int, str, str]]:
    with pytest.raises(SheetError) as e:
        parse_sheet(path, **kw)
    return e.value.problems


def test_values_of_an_action_after_a_failed_one_are_refused_naming_the_column():
    tower = load_task("cube_tower")
    # Action 2 failed; action 3 has an offset and an outcome other than not_attempted.
    values = {"onTop_1": "success", "onTop_2": "failure", "xOff_3": 0.01, "onTop_3": "failure"}
    got = dict(action_problems(tower, values))
    assert set(got) == {"xOff_3", "onTop_3"}
    assert got["xOff_3"] == ("0.01 given for action 3, but action 2 did not succeed (onTop_2 = failure): an action "
                             "after a failed one is not attempted; leave it empty")
    assert got["onTop_3"].endswith("leave it empty or not_attempted")
    # not_attempted, or nothing, is what such an action has.
    assert action_problems(tower, {**values, "xOff_3": None, "onTop_3": "not_attempted"}) == []


def test_a_sheet_row_with_an_action_after_a_failed_one_is_refused(tmp_path):
    ok = "t1,cube_tower,tiago,ann,2026-11-30T09:00:00Z,0,0,0.005,success,0.02,0,0.005,failure,,,,not_attempted,0.002,0.06,failure"
    bad = "t2,cube_tower,tiago,ann,2026-11-30T09:01:00Z,0,0,0.005,success,0.02,0,0.005,failure,0.01,,,not_attempted,0.002,0.06,failure"
    assert len(parse_sheet(write(tmp_path / "ok.csv", TOWER_HEADER, ok), allow_missing=["towerX_1", "towerX_2"]).trials) == 1
    got = problems(write(tmp_path / "bad.csv", TOWER_HEADER, ok, bad))
    assert [(ln, col) for ln, col, _ in got] == [(3, "xOff_3")]


def test_a_sheet_is_read_as_its_first_known_task_and_names_that_row(tmp_path):
    sphere = "s1,sphere_dropping,tiago,ann,2026-12-01T10:00:00Z,0.0,0.0,0.02,Red,Blue,1"  # the cube's columns
    got = problems(write(tmp_path / "mixed.csv", CUBE_HEADER, "x1,no_such_task,tiago,ann,2026-12-01T10:00:00Z,0,0,0.02,Red,Blue,1",
                         CUBE_ROW.format(tid="c1", x=0.0, ok=1), sphere))
    # Line 2's task is unknown; line 3's (cube_stacking) is the first known one: the sheet's task,
    # and the message names the first row's line.
    assert (2, "task") == got[0][:2] and "unknown task 'no_such_task'" in got[0][2]
    assert (4, "task", "'sphere_dropping': every row of a sheet must be the same task ('cube_stacking', as on line 2)") in got


def test_an_unknown_column_is_named(tmp_path):
    got = problems(write(tmp_path / "s.csv", CUBE_HEADER + ",weather", CUBE_ROW.format(tid="c1", x=0.0, ok=1) + ",sunny"))
    assert [(ln, col) for ln, col, _ in got] == [(1, "weather")] and got[0][2].startswith("unknown column (the cube_stacking")


def test_a_value_that_is_not_a_number_gives_the_unit_to_write_it_in(tmp_path):
    got = problems(write(tmp_path / "s.csv", CUBE_HEADER, CUBE_ROW.format(tid="c1", x="2cm", ok=1)))
    assert got == [(2, "xOff", "'2cm' is not a number (write plain numbers in m, e.g. 0.02)")]
    # A unitless variable (unit "1") gives no unit.
    header = "trial_id,task,robot,operator,timestamp,xOff,yOff,contType,scalingFactor,contSize,contHeight,contCurvature,contColor,inCont"
    row = "s1,sphere_dropping,tiago,ann,2026-12-01T10:00:00Z,0.0,0.0,Glass,big,0.12,0.15,None,Blue,success"
    got = problems(write(tmp_path / "p.csv", header, row))
    assert got == [(2, "scalingFactor", "'big' is not a number (write plain numbers, e.g. 0.02)")]


def test_an_unreadable_sheet_says_why_in_words(tmp_path):
    got = problems(tmp_path / "absent.csv")
    assert got == [(0, "", "cannot read the sheet: No such file or directory")]


def test_a_corrected_outcome_is_refused_by_default(tmp_path):
    sheet = parse_sheet(write(tmp_path / "tiago.csv", CUBE_HEADER, CUBE_ROW.format(tid="c1", x=0.0, ok=1)))
    ingested = {"c1": (False, sheet.output_name)}
    with pytest.raises(SheetError, match="pass --overwrite to replace the ingested outcome"):
        check_against_ingested(sheet, ingested)
    assert check_against_ingested(sheet, ingested, overwrite=True) == [
        "line 2: trial 'c1': onTop False in tiago.mcap, True in this sheet"]


def test_a_row_too_short_to_have_a_task_is_a_problem_of_its_line(tmp_path):
    # Line 3 has one cell: no task cell (the task column is the second), and too few cells.
    got = problems(write(tmp_path / "s.csv", CUBE_HEADER, CUBE_ROW.format(tid="c1", x=0.0, ok=1), "c2"))
    assert got == [(3, "", "row has 1 cells, the header has 11")]


def test_a_file_the_csv_reader_refuses_is_a_problem_of_no_line(tmp_path):
    # A cell above the csv module's field size limit (131072 characters).
    got = problems(write(tmp_path / "s.csv", CUBE_HEADER, CUBE_ROW.format(tid="c1", x=0.0, ok=1) + "," + "x" * 200_000))
    assert got == [(0, "", "not a readable CSV file: field larger than field limit (131072)")]


def test_every_outcome_label_reads_as_its_outcome(tmp_path):
    labels = {"true": True, "1": True, "yes": True, "Success": True, "false": False, "0": False, "No": False,
              "failure": False}
    rows = [CUBE_ROW.format(tid=f"c{i}", x=0.0, ok=label) for i, label in enumerate(labels)]
    sheet = parse_sheet(write(tmp_path / "s.csv", CUBE_HEADER, *rows))
    assert [rt.trial["onTop"] for rt in sheet.trials] == list(labels.values())


def test_rows_after_a_row_of_the_wrong_length_are_still_checked(tmp_path):
    got = problems(write(tmp_path / "s.csv", CUBE_HEADER, "c1,cube_stacking", CUBE_ROW.format(tid="c2", x="abc", ok=1)))
    assert [(ln, col) for ln, col, _ in got] == [(2, ""), (3, "xOff")]


def test_a_sheet_that_is_not_utf8_is_a_problem_of_line_1(tmp_path):
    path = tmp_path / "s.csv"
    path.write_bytes(CUBE_HEADER.encode() + b"\n" + b"c1,cube_stacking,tiag\xf6,ann\n")
    got = problems(path)
    assert len(got) == 1 and got[0][:2] == (1, "") and got[0][2].startswith("not UTF-8 text: 'utf-8' codec can't decode")


def test_an_output_of_another_sheet_is_named_with_its_hash_prefix(tmp_path):
    from pipeline.ingest import check_output

    sheet = parse_sheet(write(tmp_path / "tiago.csv", CUBE_HEADER, CUBE_ROW.format(tid="c1", x=0.0, ok=1)))
    sha = "0123456789abcdef" * 4
    with pytest.raises(SheetError) as e:
        check_output(sheet, "tiago.csv", {"sheet": "old/tiago.csv", "sheet_sha256": sha}, {"c1"})
    assert e.value.problems[0][:2] == (0, "")  # a problem of the file, not of a line
    assert "it was written from another sheet, old/tiago.csv (SHA-256 0123456789ab…)" in e.value.problems[0][2]
    with pytest.raises(SheetError) as e:
        check_output(sheet, "tiago.csv", {"sheet": "tiago.csv", "sheet_sha256": sha}, {"other"})
    assert "it holds 1 trials of an earlier sheet at this path (SHA-256 0123456789ab…)" in e.value.problems[0][2]
    # The same sheet again, or an edit keeping one of its trials: fine.
    check_output(sheet, "tiago.csv", {"sheet": "tiago.csv", "sheet_sha256": sheet.sha256}, set())
    check_output(sheet, "tiago.csv", {"sheet": "tiago.csv", "sheet_sha256": sha}, {"c1"})


def test_every_trial_of_a_sheet_is_checked_against_the_ingested_ones(tmp_path):
    # c1 is new; c2, after it, was ingested with the other outcome: refused all the same.
    rows = [CUBE_ROW.format(tid="c1", x=0.0, ok=1), CUBE_ROW.format(tid="c2", x=0.0, ok=1)]
    sheet = parse_sheet(write(tmp_path / "tiago.csv", CUBE_HEADER, *rows))
    with pytest.raises(SheetError) as e:
        check_against_ingested(sheet, {"c2": (False, "tiago.mcap")})
    assert [(ln, col) for ln, col, _ in e.value.problems] == [(3, "onTop")]
    with pytest.raises(SheetError, match="'c2' was already ingested from another sheet, in ur3.mcap"):
        check_against_ingested(sheet, {"c2": (True, "ur3.mcap")}, overwrite=True)


def test_an_empty_robot_or_operator_is_named(tmp_path):
    row = CUBE_ROW.format(tid="c1", x=0.0, ok=1)
    for column, blanked in (("robot", row.replace(",tiago,", ",,")), ("operator", row.replace(",ann,", ",,"))):
        assert problems(write(tmp_path / f"{column}.csv", CUBE_HEADER, blanked)) == [(2, column, "empty")]


def test_a_column_given_twice_is_named(tmp_path):
    got = problems(write(tmp_path / "s.csv", CUBE_HEADER + ",xOff", CUBE_ROW.format(tid="c1", x=0.0, ok=1) + ",0.0"))
    assert (1, "xOff", "column appears twice") in got
