"""Adding a task is one folder and its params.yaml entries: in a temporary copy of the
repository, a toy task (the cube task's folder under another name, one sampling range
narrowed) runs through real `dvc repro` without an edit of dvc.yaml, has no stage of real
trials, and a change in its folder re-runs its own stages only."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

from tests.factories import copy_tracked, subprocess_env, tiny_params

# One real `dvc repro` of a task's chain, twice: tens of seconds.
pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
TOY = "toy_stack"
# The toy's stages (and the one stage of another task this test runs, the cheapest that
# reads the task code).
TOY_TARGETS = [f"review@{TOY}", f"prevent@{TOY}", "simulate@cube_stacking"]


def _run(cmd: list[str], cwd: Path) -> str:
    # The copy's own code (and its new task folder), not this checkout's installed one.
    env = {**subprocess_env(), "PYTHONPATH": str(cwd), "RERUN_ANALYTICS": "0"}
    r = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True)
    assert r.returncode == 0, f"{' '.join(cmd)} failed ({r.returncode}):\n{r.stdout[-4000:]}\n{r.stderr[-4000:]}"
    return r.stdout + r.stderr


def _ran(log: str) -> set[str]:
    return set(re.findall(r"Running stage '([^']+)'", log))


def _add_toy_task(work: Path) -> None:
    """What a newcomer does: copy a task folder under a new name, change its name and one
    range; add the task to params.yaml (its entry, its trial count and learn settings)."""
    src, dst = work / "pipeline/tasks/cube_stacking", work / "pipeline/tasks" / TOY
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("__pycache__"))
    for f in dst.glob("*.py"):
        f.write_text(f.read_text().replace("cube_stacking", TOY))
    spec = (dst / "task.yaml").read_text()
    narrowed = spec.replace("name: cube_stacking", f"name: {TOY}").replace(
        "sample: {uniform: [0.004, 0.10]}", "sample: {uniform: [0.004, 0.06]}")
    assert narrowed.count(TOY) == 1 and "[0.004, 0.06]" in narrowed
    (dst / "task.yaml").write_text(narrowed)
    params = yaml.safe_load((work / "params.yaml").read_text())
    # Simulation alone: tabulate reads its simulation folder (no real trials).
    params["tasks"][TOY] = {"real": f"recordings/sim/{TOY}"}
    params["simulate"]["trials"][TOY] = 400
    params["learn"]["tasks"][TOY] = {**params["learn"]["tasks"]["cube_stacking"], "cv": {"folds": 3, "seed": 1}}
    params["prevent"]["episodes"][TOY] = 10
    (work / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))


@pytest.fixture(scope="module")
def copy(tmp_path_factory):
    if shutil.which("git") is None:
        pytest.skip("git is needed by DVC")
    work = tmp_path_factory.mktemp("newtask")
    copy_tracked(REPO, work)
    tiny_params(work / "params.yaml", {"cube_stacking": 40, "sphere_dropping": 40, "cube_tower": 40})
    p = yaml.safe_load((work / "params.yaml").read_text())
    p["explain"]["validity"] = {"per_action": 2, "plans": 4, "seed": 0, "profiles": ["default"]}
    p["prevent"]["profiles"] = ["default"]
    p["review"]["failures"] = 1
    (work / "params.yaml").write_text(yaml.safe_dump(p, sort_keys=False))
    _run(["git", "init", "-q"], work)
    _run(["git", "add", "-A"], work)
    _run(["git", "commit", "-qm", "tiny params"], work)
    _add_toy_task(work)
    status = _run(["git", "status", "--porcelain", "--untracked-files=normal"], work).splitlines()
    log = _run(["dvc", "repro", *TOY_TARGETS], work)
    return work, status, log


def test_only_the_toy_folder_and_params_yaml_were_touched(copy):
    _, status, _ = copy
    assert sorted(status) == [" M params.yaml", f"?? pipeline/tasks/{TOY}/"]


def test_the_toy_tasks_stages_ran_on_simulation_alone(copy):
    import pandas as pd

    from pipeline import schema

    work, _, log = copy
    assert _ran(log) == {f"{v}@{TOY}" for v in ("simulate", "tabulate", "learn", "explain", "prevent", "review")} | {
        "simulate@cube_stacking"}
    assert f"{TOY}: no real trials among recordings/sim/{TOY}: the table holds simulation alone" in log
    trials = pd.read_parquet(work / "data" / TOY / schema.TRIALS_FILE)
    assert set(trials["source"]) == {"sim"} and len(trials) == 400
    # The narrowed range is the toy's: no drop above 6 cm.
    assert trials["dropOff"].max() <= 0.06 < 0.09
    # The model loads in the copy (whose registry holds the toy's folder).
    probe = ("import json; from pipeline.causal.model import CausalModel; "
             f"m = CausalModel.load('models/{TOY}'); print(json.dumps([m.spec.name, m.parents(m.outcome)]))")
    name, parents = json.loads(_run(["python", "-c", probe], work).strip().splitlines()[-1])
    assert name == TOY and parents
    records = [json.loads(line) for line in (work / "explanations" / f"{TOY}.jsonl").read_text().splitlines()]
    counts = json.loads((work / "metrics" / f"explain_{TOY}.json").read_text())
    assert len(records) == counts["failures"] > 0 and all(r["task"] == TOY for r in records)
    prevention = json.loads((work / "metrics" / f"prevention_{TOY}.json").read_text())
    assert list(prevention) == [TOY] and prevention[TOY]["default"]["episodes"] == 10
    assert (work / "review" / f"{TOY}.rrd.digest.json").is_file()
    # No stage of real trials for it; the other tasks keep theirs.
    stages = set(_run(["dvc", "stage", "list", "--name-only"], work).split())
    assert {f"explain@{TOY}", f"prevent@{TOY}", f"review@{TOY}", "sim2real@cube_stacking"} <= stages
    assert not [s for s in stages if TOY in s and s.split("@")[0] in ("ingest", "adapt", "sim2real")]
    assert not (work / "metrics" / f"sim2real_{TOY}.json").exists()
    assert _run(["git", "diff", "--stat", "dvc.yaml"], work) == ""


def test_no_other_tasks_stage_depends_on_the_toy_folder(copy):
    from dvc.repo import Repo

    work, _, _ = copy
    folder = (work / "pipeline" / "tasks" / TOY).resolve()
    with Repo(str(work)) as repo:
        stages = {s.addressing: [Path(d.fs_path).resolve() for d in s.deps] for s in repo.index.stages}
    assert len(stages) >= 25 and any(folder in deps for name, deps in stages.items() if name.endswith(f"@{TOY}"))
    # A dependency on the folder, on pipeline/tasks or any folder above it would re-run the stage.
    wrong = {name: [str(d) for d in deps if d == folder or d in folder.parents and d != work.resolve() and d.is_relative_to(work.resolve())]
             for name, deps in stages.items() if not name.endswith(f"@{TOY}")}
    assert {name: d for name, d in wrong.items() if d} == {}


def test_a_change_in_the_toy_folder_re_runs_its_stages_only(copy):
    work, _, _ = copy
    assert "Running stage" not in _run(["dvc", "repro", *TOY_TARGETS], work)
    scene = work / "pipeline" / "tasks" / TOY / "scene.py"
    scene.write_text(scene.read_text() + "# a comment: the code changed, the trials did not\n")
    status = json.loads(_run(["dvc", "status", "--with-deps", "--json", *TOY_TARGETS], work) or "{}")
    assert set(status) == {f"{v}@{TOY}" for v in ("simulate", "explain", "prevent", "review")}, status
    assert all(s == [{"changed deps": {f"pipeline/tasks/{TOY}": "modified"}}] for s in status.values()), status
    ran = _ran(_run(["dvc", "repro", *TOY_TARGETS], work))
    # The toy's stages that read its folder re-run (and what reads their outputs: the
    # recordings carry the code's fingerprint); the other task's simulation stays.
    assert {f"simulate@{TOY}", f"explain@{TOY}", f"prevent@{TOY}", f"review@{TOY}"} <= ran
    assert {s for s in ran if not s.endswith(f"@{TOY}")} == set()
