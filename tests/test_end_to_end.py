"""The whole mission through DVC on tiny params, in a temporary copy of the repository:
every stage's command runs, every output exists and reads back, a second `dvc repro` does
nothing, and a learn parameter re-runs learn and what follows it, nothing before."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest
import yaml

from pipeline import schema
from pipeline.causal.model import CausalModel
from pipeline.recording.reader import read_recording

REPO = Path(__file__).resolve().parents[1]
TASKS = ["cube_stacking", "sphere_dropping"]
TRIALS = {"cube_stacking": 1200, "sphere_dropping": 2000}


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    env.update(
        DVC_NO_ANALYTICS="1", CI="true", MPLBACKEND="Agg",
        GIT_AUTHOR_NAME="whyfail", GIT_AUTHOR_EMAIL="test@whyfail.invalid",
        GIT_COMMITTER_NAME="whyfail", GIT_COMMITTER_EMAIL="test@whyfail.invalid",
    )
    return env


def _run(cmd: list[str], cwd: Path) -> str:
    r = subprocess.run(cmd, cwd=cwd, env=_env(), capture_output=True, text=True)
    assert r.returncode == 0, f"{' '.join(cmd)} failed ({r.returncode}):\n{r.stdout[-4000:]}\n{r.stderr[-4000:]}"
    return r.stdout + r.stderr


def _tiny_params(path: Path) -> None:
    p = yaml.safe_load(path.read_text())
    p["simulate"]["trials"] = dict(TRIALS)
    p["simulate"]["chunk_size"] = 400
    p["simulate"]["workers"] = 2
    for t in p["learn"]["tasks"].values():
        t["cv"]["folds"] = 3
    p["explain"]["closed_loop"]["sample_size"] = 20
    # 1,200 cubes put ~7 rows in each of the 175 outcome-parent configurations
    p["explain"]["min_support"] = 3
    p["sim2real"]["sim_trials_per_point"] = 4
    p["sim2real"]["resamples"] = 100
    p["sim2real"]["curve_repeats"] = 2
    p["review"]["failures"] = 3
    path.write_text(yaml.safe_dump(p, sort_keys=False))


@pytest.fixture(scope="module")
def pipeline_run(tmp_path_factory):
    if shutil.which("git") is None:
        pytest.skip("git is needed by DVC")
    work = tmp_path_factory.mktemp("repo")
    files = subprocess.run(["git", "ls-files", "-z"], cwd=REPO, capture_output=True, check=True).stdout
    for rel in filter(None, files.decode().split("\0")):
        src = REPO / rel
        if src.is_file():
            (work / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, work / rel)
    _tiny_params(work / "params.yaml")
    _run(["git", "init", "-q"], work)
    _run(["git", "add", "-A"], work)
    _run(["git", "commit", "-qm", "tiny params"], work)
    log = _run(["dvc", "repro"], work)
    return work, log


def test_every_stage_ran(pipeline_run):
    work, log = pipeline_run
    for stage in ["simulate@cube_stacking", "simulate@sphere_dropping", "ingest", "tabulate@cube_stacking",
                  "learn@sphere_dropping", "explain", "sim2real", "review@sphere_dropping"]:
        assert f"Running stage '{stage}'" in log


def test_adapted_models_load_and_sim2real_scores_them_held_out(pipeline_run):
    work, log = pipeline_run
    for task, robot in [("cube_stacking", "tiago"), ("cube_stacking", "ur3"), ("sphere_dropping", "tiago")]:
        assert f"Running stage 'adapt@{task}-{robot}'" in log
        m = CausalModel.load(work / "models" / f"{task}@{robot}")
        assert m.adaptation["robot"] == robot and m.adaptation["adapted_from"] == f"models/{task}"
    s2r = json.loads((work / "metrics/sim2real.json").read_text())
    for task in TASKS:
        for robot, e in s2r["tasks"][task]["adapted"].items():
            assert {"leave_one_point_out", "split_by_iteration", "learning_curve"} <= set(e)
        assert (work / f"metrics/adapt_curve_{task}.csv").stat().st_size > 0
        assert (work / f"plots/adapt_curve_{task}.png").read_bytes()[:4] == b"\x89PNG"


def test_recordings_hold_every_trial(pipeline_run):
    work, _ = pipeline_run
    for task, n in TRIALS.items():
        chunks = sorted((work / "recordings/sim" / task).glob(schema.CHUNK_GLOB))
        assert len(chunks) == -(-n // 400)
        ids = [t["trial_id"] for c in chunks for t in read_recording(c, trajectories=False).trials]
        assert len(ids) == len(set(ids)) == n


def test_tables_mix_sim_and_real(pipeline_run):
    work, _ = pipeline_run
    real = {"cube_stacking": 360, "sphere_dropping": 135}
    for task in TASKS:
        trials = pd.read_parquet(work / "data" / task / schema.TRIALS_FILE)
        counts = trials["source"].value_counts().to_dict()
        assert counts == {"sim": TRIALS[task], "real": real[task]}
        assert trials["trial_id"].is_unique
        traj = pd.read_parquet(work / "data" / task / schema.TRAJECTORIES_FILE)
        assert set(traj["trial_id"]) <= set(trials["trial_id"]) and len(traj) > 0


def test_models_load_and_answer(pipeline_run):
    work, _ = pipeline_run
    for task in TASKS:
        m = CausalModel.load(work / "models" / task)
        assert m.outcome == m.spec.outcome.name
        assert m.parents(m.outcome), f"{task}: the outcome has no parents"
        p = m.p_goal({})
        assert 0.0 < p < 1.0
        cv = json.loads((work / "metrics" / f"learn_{task}.json").read_text())
        assert 0.0 <= cv["cv_pred_mean"] <= 0.5


def test_explanations_metrics_plots_review(pipeline_run):
    work, _ = pipeline_run
    prevention = json.loads((work / "metrics/prevention.json").read_text())
    for task in TASKS:
        lines = (work / "explanations" / f"{task}.jsonl").read_text().splitlines()
        records = [json.loads(line) for line in lines]
        assert len(records) == prevention[task]["failures"] > 0
        assert sum(r["found"] for r in records) == prevention[task]["explained"] > 0
        table = pd.read_parquet(work / "explanations" / f"{task}.parquet")
        assert len(table) == len(records)
        assert all(r["p_now"] <= 1 and r["task"] == task for r in records)
        assert any(r["found"] and r["sentence"].endswith(".") for r in records)
        rrd = work / "review" / f"{task}.rrd"
        assert rrd.stat().st_size > 1000
        from rerun.chunk import RrdReader

        paths = {c.entity_path for c in RrdReader(str(rrd)).store().stream()}
        assert any(str(p).startswith(f"/{schema.RERUN_TRIALS}/") for p in paths)
    s2r = json.loads((work / "metrics/sim2real.json").read_text())
    assert 0.0 <= s2r["tasks"]["cube_stacking"]["accuracy"]["tiago"]["value"] <= 1.0
    pngs = sorted((work / "plots").glob("*.png"))
    assert len(pngs) == 9  # 7 of sim2real, 2 learning curves of the adapted models
    assert all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in pngs)


def test_second_repro_does_nothing_and_learn_param_reruns_downstream_only(pipeline_run):
    work, _ = pipeline_run
    out = _run(["dvc", "repro"], work)
    assert "Running stage" not in out
    params = yaml.safe_load((work / "params.yaml").read_text())
    params["learn"]["tasks"]["cube_stacking"]["alpha"] = 0.01
    (work / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    out = _run(["dvc", "repro"], work)
    # the model folder records the params it was learned with, so what reads it runs again
    for rerun in ["learn@cube_stacking", "explain", "sim2real", "review@cube_stacking"]:
        assert f"Running stage '{rerun}'" in out
    for untouched in ["simulate@cube_stacking", "tabulate@cube_stacking", "ingest", "learn@sphere_dropping"]:
        assert f"Running stage '{untouched}'" not in out
