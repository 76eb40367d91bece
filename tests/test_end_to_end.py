"""The whole mission through DVC on tiny params, in a temporary copy of the repository:
every stage's command runs, every output exists and reads back, a second `dvc repro` does
nothing, and a learn parameter re-runs learn and what follows it, nothing before.

Two fresh clones run at once, at two paths with two HEADs; the second stands in for another
CPU. numpy dispatches its ufuncs (exp, log, power, ...) by the CPU's vector extensions and
OpenBLAS picks its BLAS kernels by CPU model, and both round differently from one kernel to
another: a clone on an AVX2 machine once rewrote 18 outputs of a dvc.lock made on an AVX-512
one. The second clone runs with this CPU's newest numpy kernels switched off
(NPY_DISABLE_CPU_FEATURES) and another OpenBLAS kernel forced (OPENBLAS_CORETYPE, one this
CPU can run), and both must write the same dvc.lock."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pandas as pd
import pytest
import yaml

from pipeline import schema
from pipeline.causal.model import CausalModel
from pipeline.recording.reader import read_recording
from tests.factories import copy_tracked, kernel_probe as _probe, other_kernels as _other_kernels, subprocess_env as _env
from tests.factories import tiny_params

# Two fresh clones each run the whole mission: minutes. `-m "not slow"` leaves them out of a
# developer's quick run; the README's full command (the CI gate) runs them.
pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
TASKS = ["cube_stacking", "sphere_dropping", "cube_tower"]
TRIALS = {"cube_stacking": 1200, "sphere_dropping": 2000, "cube_tower": 1200}


def _run(cmd: list[str], cwd: Path) -> str:
    r = subprocess.run(cmd, cwd=cwd, env=_env(), capture_output=True, text=True)
    assert r.returncode == 0, f"{' '.join(cmd)} failed ({r.returncode}):\n{r.stdout[-4000:]}\n{r.stderr[-4000:]}"
    return r.stdout + r.stderr


def _fresh_clone(work: Path, message: str) -> None:
    """A fresh copy of the tracked files at `work`, with the tiny params, committed."""
    copy_tracked(REPO, work)
    tiny_params(work / "params.yaml", TRIALS)
    _run(["git", "init", "-q"], work)
    _run(["git", "add", "-A"], work)
    _run(["git", "commit", "-qm", message], work)


def _repro_both(works: list[Path], envs: list[dict[str, str]]) -> list[str]:
    """`dvc repro` in each fresh clone with its environment, the clones at the same time (each
    its own process tree, repository and DVC cache; nothing is shared): their logs."""
    outs = [(w.parent / f"{w.name}.repro.log").open("w+") for w in works]  # files: no pipe fills up
    try:
        procs = [subprocess.Popen(["dvc", "repro"], cwd=w, env=e, stdout=f, stderr=subprocess.STDOUT, text=True)
                 for w, e, f in zip(works, envs, outs)]
        try:
            codes = [p.wait() for p in procs]
        finally:
            for p in procs:
                if p.poll() is None:
                    p.kill()
                    p.wait()
        logs = []
        for f in outs:
            f.seek(0)
            logs.append(f.read())
    finally:
        for f in outs:
            f.close()
    for w, code, log in zip(works, codes, logs):
        assert code == 0, f"dvc repro in {w} failed ({code}):\n{log[-8000:]}"
    return logs


@pytest.fixture(scope="module")
def clones(tmp_path_factory):
    """Two fresh copies of the repository at two paths, committed with two messages (so two
    HEADs), each running its own `dvc repro` of the same tiny params."""
    if shutil.which("git") is None:
        pytest.skip("git is needed by DVC")
    first = tmp_path_factory.mktemp("repo")
    second = tmp_path_factory.mktemp("clone2") / "whyfail"
    _fresh_clone(first, "tiny params")
    _fresh_clone(second, "the same tiny params, another commit")
    heads = [_run(["git", "rev-parse", "HEAD"], w).strip() for w in (first, second)]
    assert heads[0] != heads[1]
    other = _other_kernels()
    log, _ = _repro_both([first, second], [_env(), {**_env(), **other}])
    return first, second, log, other


@pytest.fixture(scope="module")
def pipeline_run(clones):
    first, _, log, _ = clones
    return first, log


def test_every_stage_ran(pipeline_run):
    work, log = pipeline_run
    for stage in ["simulate@cube_stacking", "simulate@sphere_dropping", "ingest@cube_stacking-ur3",
                  "ingest@cube_tower-tiago", "tabulate@cube_stacking", "learn@sphere_dropping"]:
        assert f"Running stage '{stage}'" in log
    for task in TASKS:  # one stage a task (a foreach over params.yaml tasks)
        for verb in ("explain", "prevent", "sim2real", "review"):
            assert f"Running stage '{verb}@{task}'" in log


def test_adapted_models_load_and_sim2real_scores_them_held_out(pipeline_run):
    work, log = pipeline_run
    for task, robot in [("cube_stacking", "tiago"), ("cube_stacking", "ur3"), ("sphere_dropping", "tiago")]:
        assert f"Running stage 'adapt@{task}-{robot}'" in log
        m = CausalModel.load(work / "models" / f"{task}@{robot}")
        assert m.adaptation["robot"] == robot and m.adaptation["adapted_from"] == f"models/{task}"
    for task in TASKS:
        s2r = json.loads((work / f"metrics/sim2real_{task}.json").read_text())
        assert list(s2r["tasks"]) == [task]
        for robot, e in s2r["tasks"][task]["adapted"].items():
            if task == "cube_tower":  # a sequence task's points score its actions: not adapted
                assert "not scored" in e["skipped"]
                continue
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
    real = {"cube_stacking": 360, "sphere_dropping": 135, "cube_tower": 45}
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
        if m.spec.actions:  # not-attempted actions are the state na, which to_states does not map
            continue
        assert m.parents(m.outcome), f"{task}: the outcome has no parents"
        # MLE: P(goal | every outcome parent) is the share of successes among the simulated
        # trials in those intervals, for every supported configuration.
        trials = pd.read_parquet(work / "data" / task / schema.TRIALS_FILE)
        sim = trials[trials["source"] == "sim"]
        parents = m.parents(m.outcome)
        states = pd.DataFrame([m.to_states({v: r[v] for v in parents})[0] for r in sim[parents].to_dict("records")])
        rate = sim[m.outcome].groupby([states[v].to_numpy() for v in parents]).mean()
        for config, share in rate.items():
            config = (config,) if len(parents) == 1 else config
            assert m.p_goal(dict(zip(parents, config))) == pytest.approx(share, abs=1e-9), (task, config)
        # The figures themselves (P(success), CV loss) are pinned in the README's tiny-run
        # table: test_tiny_run_figures_are_the_readme_s.


def test_explanations_metrics_plots_review(pipeline_run):
    work, _ = pipeline_run
    for task in TASKS:
        prevention = json.loads((work / f"metrics/prevention_{task}.json").read_text())
        assert list(prevention) == [task]
        counts = json.loads((work / "metrics" / f"explain_{task}.json").read_text())
        lines = (work / "explanations" / f"{task}.jsonl").read_text().splitlines()
        records = [json.loads(line) for line in lines]
        assert len(records) == counts["failures"] > 0
        assert sum(r["found"] for r in records) == counts["explained"] > 0, task
        # Explanation validity per physics profile: a share of the re-simulated failures.
        for profile in ("default", "reality-gap"):
            v = counts["validity"]["profiles"][profile]
            assert 0 < v["sampled"] and 0 <= v["succeed"] <= v["sampled"] - v["unrealizable"]
        for profile in ("default", "reality-gap"):
            fig = prevention[task][profile]
            assert fig["episodes"] == 40 and fig["failures_planned"] > 0
            # The tower's advisor rarely finds a correction (README, Results: the goal is missed).
            if task == "cube_tower":
                assert fig["failures_advised"] <= fig["failures_planned"]
            else:
                assert fig["failures_advised"] < fig["failures_planned"]
        table = pd.read_parquet(work / "explanations" / f"{task}.parquet")
        assert len(table) == len(records)
        assert all(r["p_now"] <= 1 and r["task"] == task for r in records)
        assert any(r["found"] and r["sentence"].endswith(".") for r in records)
        # The review holds exactly the failures it was asked for: the first 3 (review.failures)
        # in file order among those that kept their search tree.
        assert _reviewed_trials(work, task) == [r["trial_id"] for r in records if r["tree"]][:3]
    # sim2real accuracy = 1 - mean over points |P_model - P_real|, from the per-point table.
    s2r = json.loads((work / "metrics/sim2real_cube_stacking.json").read_text())
    points = pd.read_csv(work / "metrics" / "sim2real_cube_stacking.csv", keep_default_na=False)
    tiago = points[points["robot"] == "tiago"]
    assert s2r["tasks"]["cube_stacking"]["accuracy"]["tiago"]["value"] == pytest.approx(
        1 - (tiago["p_model"] - tiago["p_real"]).abs().mean(), abs=1e-5)
    pngs = sorted((work / "plots").glob("*.png"))
    assert len(pngs) == 13  # 10 of sim2real (3 tasks), 3 learning curves of the adapted models
    assert all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in pngs)


@pytest.fixture(scope="module")
def second_clone(clones):
    """The other fresh copy (another path, another HEAD, other numpy and BLAS kernels) and
    its own `dvc repro`."""
    first, second, _, other = clones
    return first, second, other


def test_the_second_clone_really_computes_with_other_kernels(second_clone):
    *_, other = second_clone
    if not other:
        pytest.skip("this CPU offers numpy and OpenBLAS no other kernels to run")
    # else the comparison of the two clones' outputs says nothing about another CPU
    assert _probe(_env())["probe"] != _probe({**_env(), **other})["probe"], other


# Runs before the next test, which changes a param in the first clone.
def test_two_fresh_clones_write_the_same_dvc_lock(second_clone):
    first, second, other = second_clone
    a, b = ((w / "dvc.lock").read_text() for w in (first, second))
    assert a == b, f"dvc.lock differs between two clones (the second with {other}): " + "; ".join(
        f"{x.strip()} != {y.strip()}" for x, y in zip(a.splitlines(), b.splitlines()) if x != y
    )[:2000]
    # no new file shows in git: provenance went to git-ignored side logs; what changed is
    # the lock and the committed metrics and plots (other params than the committed run's)
    status = [line for line in _run(["git", "status", "--porcelain"], second).split("\n") if line.strip()]
    assert " M dvc.lock" in status
    assert all(line.startswith(" M ") and (line[3:] == "dvc.lock" or line[3:].startswith(("metrics/", "plots/")))
               for line in status), status
    for w in (first, second):
        side = json.loads((w / "recordings/sim/cube_stacking.provenance.json").read_text())
        assert side["stage"] == "simulate" and side["git_commit"] and side["created_utc"] and side["seconds"] >= 0
        assert "search_ms" in json.loads((w / "explanations/cube_stacking.provenance.json").read_text())


def test_review_rrd_content_is_the_same_in_both_clones(second_clone):
    from pipeline.review.digest import rrd_content

    first, second, _ = second_clone
    for task in TASKS:
        a, b = (w / "review" / f"{task}.rrd" for w in (first, second))
        ca = rrd_content(a)
        assert ca == rrd_content(b) and ca["rows"] > 0 and ca["blueprint_rows"] > 0
        digest = json.loads((first / "review" / f"{task}.rrd.digest.json").read_text())
        assert digest["sha256"] == ca["sha256"]
        # rerun's own comparison of the decoded data agrees
        r = subprocess.run(["rerun", "rrd", "compare", "--unordered", str(a), str(b)], env=_env(), capture_output=True, text=True)
        assert r.returncode == 0, r.stdout + r.stderr
    other = rrd_content(first / "review/sphere_dropping.rrd")
    assert other["sha256"] != rrd_content(first / "review/cube_stacking.rrd")["sha256"]


def _reviewed_trials(work: Path, task: str) -> list[str]:
    """Trial ids under the review recording's trials/ entity, sorted."""
    from rerun.chunk import RrdReader

    paths = {str(c.entity_path) for c in RrdReader(str(work / "review" / f"{task}.rrd")).store().stream()}
    prefix = f"/{schema.RERUN_TRIALS}/"
    return sorted({p[len(prefix):].split("/")[0] for p in paths if p.startswith(prefix)})


README_START = "<!-- tiny-run figures: checked by tests/test_end_to_end.py -->"
README_END = "<!-- end of tiny-run figures -->"


def _tiny_figures(work: Path) -> dict[str, dict[str, str]]:
    """The tiny run's figures, formatted as the README's tiny-run table prints them."""
    s2r = {t: json.loads((work / f"metrics/sim2real_{t}.json").read_text())["tasks"][t] for t in TASKS}
    figs: dict[str, dict[str, str]] = {}

    def put(name: str, task: str, value: str) -> None:
        figs.setdefault(name, {})[task] = value

    for task in TASKS:
        m = CausalModel.load(work / "models" / task)
        cv = json.loads((work / "metrics" / f"learn_{task}.json").read_text())
        put("outcome parents", task, ", ".join(m.parents(m.outcome)))
        put("P(success), the model's marginal", task, f"{m.p_goal({}):.3f}")
        put("3-fold CV pred loss", task, f"{cv['cv_pred_mean']:.3f}")
        records = [json.loads(line) for line in (work / "explanations" / f"{task}.jsonl").read_text().splitlines()]
        put("failures explained", task, f"{sum(r['found'] for r in records)} of {len(records)}")
        for robot in ("tiago", "ur3"):
            acc = s2r[task]["accuracy"].get(robot)
            put(f"sim2real accuracy, {robot}", task, f"{acc['value']:.3f}" if acc else "—")
        put("model vs fresh simulated trials", task, f"{s2r[task]['model_vs_sim']['value']:.3f}")
        put("trials in the review", task, str(len(_reviewed_trials(work, task))))
    return figs


def _figures_table(figs: dict[str, dict[str, str]]) -> str:
    lines = [README_START, "| figure | " + " | ".join(TASKS) + " |", "|---|" + "---|" * len(TASKS)]
    lines += [f"| {name} | " + " | ".join(row[t] for t in TASKS) + " |" for name, row in figs.items()]
    return "\n".join([*lines, README_END])


def test_tiny_run_figures_are_the_readme_s(pipeline_run):
    # Same params and seeds, same figures: the README's tiny-run table is what this run gives,
    # so the documented figures and the code cannot drift apart.
    work, _ = pipeline_run
    readme = (REPO / "README.md").read_text()
    block = readme[readme.index(README_START) : readme.index(README_END) + len(README_END)]
    expected = _figures_table(_tiny_figures(work))
    assert block == expected, f"the README's tiny-run table differs from this run; the run gives:\n{expected}"


def test_second_repro_does_nothing_and_learn_param_reruns_downstream_only(pipeline_run):
    work, _ = pipeline_run
    out = _run(["dvc", "repro"], work)
    assert "Running stage" not in out
    params = yaml.safe_load((work / "params.yaml").read_text())
    params["learn"]["tasks"]["cube_stacking"]["alpha"] = 0.01
    (work / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    out = _run(["dvc", "repro"], work)
    # the model folder records the params it was learned with, so what reads it runs again
    for rerun in ["learn@cube_stacking", "explain@cube_stacking", "prevent@cube_stacking", "sim2real@cube_stacking",
                  "review@cube_stacking"]:
        assert f"Running stage '{rerun}'" in out
    # another task's stages read other models: they stay
    for untouched in ["simulate@cube_stacking", "tabulate@cube_stacking", "ingest@cube_stacking-tiago",
                      "learn@sphere_dropping", "explain@sphere_dropping", "prevent@cube_tower", "sim2real@sphere_dropping"]:
        assert f"Running stage '{untouched}'" not in out
