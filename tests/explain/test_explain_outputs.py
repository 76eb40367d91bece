"""`whyfail explain` writes only where it is told, and one task's metrics never overwrite
another's (it used to write metrics/prevention.json into the current folder and run a
closed loop on whatever failures it had)."""

from __future__ import annotations

import json

from tests.planted import cube_frame, sphere_frame


def files(root):
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())


def test_explain_writes_only_its_outputs_and_per_task_metrics(tmp_path, monkeypatch, capsys):
    from pipeline.causal.model import fit_model
    from pipeline.causal.params import LearnParams
    from pipeline.cli import main
    from pipeline.tasks import load_task

    src = tmp_path / "src"
    for task, frame in [("cube_stacking", cube_frame(6000, seed=1)), ("sphere_dropping", sphere_frame(6000, seed=1))]:
        fit_model(frame, load_task(task), LearnParams(cv={"folds": 0})).save(src / "models" / task)
        frame.to_parquet(src / f"{task}.parquet")
    run = tmp_path / "run"
    (run / "metrics").mkdir(parents=True)
    monkeypatch.chdir(run)
    cube = ["explain", str(src / "models/cube_stacking"), "--trials", str(src / "cube_stacking.parquet")]
    assert main([*cube, "--out", str(run / "out/cube.parquet")]) == 0, capsys.readouterr().err
    # Only the two files named (and the run's git-ignored provenance side log beside them):
    # nothing in ./metrics, no closed loop.
    assert files(run) == ["out/cube.jsonl", "out/cube.parquet", "out/cube.provenance.json"]
    assert main([*cube, "--out", str(run / "out/cube.parquet"), "--metrics", str(run / "m")]) == 0
    sphere = ["explain", str(src / "models/sphere_dropping"), "--trials", str(src / "sphere_dropping.parquet")]
    assert main([*sphere, "--out", str(run / "out/sphere.parquet"), "--metrics", str(run / "m")]) == 0
    assert files(run) == ["m/explain_cube_stacking.json", "m/explain_sphere_dropping.json", "out/cube.jsonl",
                          "out/cube.parquet", "out/cube.provenance.json", "out/sphere.jsonl", "out/sphere.parquet",
                          "out/sphere.provenance.json"]
    for task, name in [("cube_stacking", "cube"), ("sphere_dropping", "sphere")]:
        counts = json.loads((run / f"m/explain_{task}.json").read_text())
        records = (run / f"out/{name}.jsonl").read_text().splitlines()
        assert counts["failures"] == len(records) > 0
