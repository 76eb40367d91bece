"""whyfail report: the key results per task from the metrics files, and the README's Results
block, which must be exactly the report of the committed metrics."""

from __future__ import annotations

import json
import re
from pathlib import Path

from pipeline.cli import main
from pipeline.report import ROWS, Row, collect, fmt_share, format_text, tasks_in

REPO = Path(__file__).resolve().parents[1]


def _metrics(folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    files = {
        "learn_cube_stacking.json": {"n_rows": 1234, "n_arcs": 3, "cv_pred_mean": 0.1234, "cv_pred_sd": 0.00456,
                                     "cv_logl_mean": None, "cv_logl_bdeu_mean": 8.0, "something_new": 1},
        "learn_sphere_dropping.json": {"n_rows": 20000, "cv_pred_mean": 0.2, "cv_pred_sd": None},
        # One file a task, holding that task's entry (what sim2real@<task> writes).
        "sim2real_cube_stacking.json": {"definition": {}, "tasks": {
            "cube_stacking": {"accuracy": {"tiago": {"value": 0.836, "ci_low": 0.801, "ci_high": 0.872, "noise_ceiling": 0.886},
                                           "ur3": {"value": 0.5}},
                              "model_vs_sim": {"value": 0.812, "ci_low": 0.795, "ci_high": 0.829}}}},
        "sim2real_sphere_dropping.json": {"definition": {}, "tasks": {"sphere_dropping": {"skipped": "no real trials"}}},
        # Another task's entry in a task's file is not that task's figure.
        "prevention_sphere_dropping.json": {"cube_stacking": {"default": {"error_reduction": 0.1}}},
        "explain_cube_stacking.json": {"failures": 7484, "explained": 7361},
        "prevention_cube_stacking.json": {"cube_stacking": {
            "advisor": {"epsilon": 0.95}, "seed": 1000,
            "default": {"error_reduction": 0.99462, "error_reduction_interval": [0.98886, 0.99866]},
            "reality-gap": {"error_reduction": 0.5}}},
    }
    for name, data in files.items():
        (folder / name).write_text(json.dumps(data))
    return folder


EXPECTED = """\
                                            cube_stacking        sphere_dropping
sim trials learned                          1,234                20,000
arcs                                        3                    —
CV pred loss                                0.123 (sd 0.0046)    0.200
CV log loss, BDeu (nats/row)                8.000                —
sim2real accuracy, tiago                    0.84 [0.80, 0.87]    —
sim2real accuracy, ur3                      0.50                 —
noise ceiling, tiago                        0.89                 —
model vs fresh sim trials                   0.81 [0.80, 0.83]    —
failed trials                               7,484                —
failures explained                          7,361                —
error reduction, advised (default physics)  99.5 % [98.9, 99.9]  —
error reduction, advised (reality-gap)      50.0 %               —
"""


def test_report_reads_what_is_present_by_task(tmp_path, capsys):
    folder = _metrics(tmp_path / "metrics")
    assert main(["report", "--metrics", str(folder)]) == 0
    assert capsys.readouterr().out == EXPECTED


def test_markdown_table(tmp_path, capsys):
    folder = _metrics(tmp_path / "metrics")
    assert main(["report", "--metrics", str(folder), "--markdown", "--task", "cube_stacking"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[:2] == ["| | cube_stacking |", "|---|---|"]
    assert "| CV pred loss | 0.123 (sd 0.0046) |" in out and "| error reduction, advised (reality-gap) | 50.0 % |" in out
    assert len(out) == 2 + 12


def test_a_new_metric_is_one_row(tmp_path):
    files = {"prevention_cube_stacking.json": {"cube_stacking": {"advised": {"error_reduction": 0.625}}}}
    rows = (*ROWS, Row("error reduction", "prevention_{task}.json", "{task}/advised/error_reduction", fmt_share))
    assert collect(files, ["cube_stacking"], rows) == [("error reduction", {"cube_stacking": "62 %"})]
    assert collect(files, ["cube_stacking"]) == []


def test_tasks_come_from_the_registry_and_per_task_files():
    files = {"learn_cube_tower.json": {"n_rows": 5}, "learn_.json": {}, "sim2real.json": {},
             "prevention_ring_drop.json": {}}
    assert tasks_in(files, ["cube_stacking"]) == ["cube_stacking", "cube_tower", "ring_drop"]


def test_many_tasks_stay_within_100_columns():
    files = {f"learn_task_number_{i}.json": {"n_rows": 10 ** i, "cv_pred_mean": 0.1, "cv_pred_sd": 0.01} for i in range(8)}
    tasks = tasks_in(files, [])
    text = format_text(collect(files, tasks), tasks)
    assert max(len(line) for line in text.splitlines()) <= 100
    headers = [block.splitlines()[0].split() for block in text.split("\n\n")]
    assert sorted(t for h in headers for t in h) == sorted(tasks) and len(headers) > 1


def test_bad_or_missing_metrics_are_clear_errors(tmp_path, capsys):
    folder = _metrics(tmp_path / "metrics")
    (folder / "sim2real_cube_stacking.json").write_text('{"tasks": {')
    assert main(["report", "--metrics", str(folder)]) == 2
    assert re.search(r"sim2real_cube_stacking\.json: not JSON: .* at line 1, column 12", capsys.readouterr().err)
    assert main(["report", "--metrics", str(tmp_path / "none")]) == 2
    assert "none: no such metrics folder" in capsys.readouterr().err
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["report", "--metrics", str(empty)]) == 0
    assert capsys.readouterr().out == "no metrics to report\n"


def test_committed_metrics_report_is_compact(capsys):
    assert main(["report", "--metrics", str(REPO / "metrics")]) == 0
    out = capsys.readouterr().out
    assert max(len(line) for line in out.splitlines()) <= 100
    assert "cube_stacking" in out.splitlines()[0] and "CV pred loss" in out


def test_readme_results_block_is_the_report_of_the_committed_metrics(capsys):
    """The README and the metrics cannot disagree: regenerate the block with
    `whyfail report --markdown` after a `dvc repro`."""
    readme = (REPO / "README.md").read_text()
    m = re.search(r"<!-- report:start[^>]*-->\n(.*?)<!-- report:end -->", readme, re.S)
    assert m, "README.md has no <!-- report:start --> ... <!-- report:end --> block"
    # The family's figures, and the paper's single profile beside them (metrics/paper/).
    assert main(["report", "--metrics", str(REPO / "metrics"), "--markdown", "--beside", str(REPO / "metrics" / "paper"),
                 "(paper)"]) == 0
    assert m.group(1) == capsys.readouterr().out


def test_beside_puts_each_tasks_other_figure_next_to_it():
    from pipeline.report import beside, format_markdown

    mine = [("arcs", {"a": "3", "b": "7"}), ("loss", {"a": "0.1"})]
    theirs = [("arcs", {"a": "4"}), ("only theirs", {"b": "x"})]
    lines, cols = beside(mine, theirs, ["a", "b"], "(p)")
    assert cols == ["a", "a (p)", "b", "b (p)"]
    assert lines == [("arcs", {"a": "3", "b": "7", "a (p)": "4"}), ("loss", {"a": "0.1"}), ("only theirs", {"b (p)": "x"})]
    table = format_markdown(lines, cols)
    assert table.splitlines()[0] == "| | a | a (p) | b | b (p) |"
    assert table.splitlines()[2] == "| arcs | 3 | 4 | 7 | — |"


def test_beside_needs_a_folder(tmp_path, capsys):
    (tmp_path / "m").mkdir()
    assert main(["report", "--metrics", str(tmp_path / "m"), "--beside", str(tmp_path / "none"), "(p)"]) == 2
    assert "none: no such metrics folder (--beside)" in capsys.readouterr().err
