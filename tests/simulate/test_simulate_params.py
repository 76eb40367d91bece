"""`simulate` params read per task (chunk size), through the real CLI and real chunk files."""

from __future__ import annotations

from pathlib import Path

import yaml

from pipeline import schema
from pipeline.cli import main


def _run(tmp_path: Path, simulate: dict, task: str, capsys) -> tuple[int, str, list[str]]:
    params = tmp_path / "params.yaml"
    params.write_text(yaml.safe_dump({"simulate": {"workers": 1, **simulate}}))
    out = tmp_path / f"rec-{task}"
    code = main(["simulate", "--params", str(params), task, "--out", str(out)])
    err = capsys.readouterr().err
    return code, err, sorted(p.name for p in out.glob(schema.CHUNK_GLOB))


def test_chunk_size_per_task(tmp_path, capsys):
    sim = {"trials": {"cube_stacking": 7, "sphere_dropping": 5},
           "chunk_size": {"cube_stacking": 3, "sphere_dropping": 5}}
    code, err, cube = _run(tmp_path, sim, "cube_stacking", capsys)
    assert code == 0, err
    assert len(cube) == 3  # 3 + 3 + 1
    code, err, sphere = _run(tmp_path, sim, "sphere_dropping", capsys)
    assert code == 0, err
    assert len(sphere) == 1


def test_a_task_left_out_of_chunk_size_gets_the_default(tmp_path, capsys):
    sim = {"trials": {"cube_stacking": 4}, "chunk_size": {"sphere_dropping": 2}}
    code, err, cube = _run(tmp_path, sim, "cube_stacking", capsys)
    assert code == 0, err
    assert len(cube) == 1  # DEFAULT_CHUNK_SIZE = 1000


def test_an_unknown_task_in_chunk_size_is_refused(tmp_path, capsys):
    sim = {"trials": {"cube_stacking": 4}, "chunk_size": {"cube_stackin": 2}}
    code, err, cube = _run(tmp_path, sim, "cube_stacking", capsys)
    assert code == 2 and cube == []
    assert "simulate.chunk_size: unknown task 'cube_stackin'" in err
