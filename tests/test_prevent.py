"""The prevention experiment (pipeline/prevent.py): hand-worked figures, the replay check on
real pybullet physics, and the command's output file."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.prevent import Episode, bootstrap_reduction, plan_of, prevention_metrics
from pipeline.tasks import load_task


def ep(k, plan_ok, adv_ok, changed=(), correct=None, found=None, realizable=True, support=50, change=None):
    correct = bool(changed) if correct is None else correct
    found = bool(changed) if found is None else found
    return Episode(k, plan_ok, adv_ok, 0.5, correct, found, realizable, tuple(changed), 0.9, support, change or {})


def test_prevention_metrics_hand_worked():
    episodes = [
        ep(0, False, True, ["xOff"], change={"xOff": 0.01}),            # prevented
        ep(1, False, True, ["xOff", "dropOff"], change={"xOff": 0.03, "dropOff": 0.02}),  # prevented
        ep(2, False, False, ["dropOff"], support=10, change={"dropOff": 0.04}),  # corrected, failed, thin
        ep(3, False, False, correct=False),                             # rated above epsilon, failed
        ep(4, True, True),                                              # left alone, fine
        ep(5, True, False, ["yOff"], change={"yOff": 0.005}),           # the advice caused a failure
        ep(6, False, False, ["xOff"], realizable=False),                # not realizable: executed as planned
        ep(7, False, False, correct=True, found=False),                 # no correction found
    ]
    f = prevention_metrics(episodes, thin_support=20, resamples=0, seed=0)
    assert f["episodes"] == 8
    assert f["failures_planned"] == 6 and f["failures_advised"] == 5
    assert f["error_reduction"] == pytest.approx(1 - 5 / 6)
    assert f["prevented"] == 2 and f["caused"] == 1
    # Changed (and realized): episodes 0, 1, 2, 5.
    assert f["changed_share"] == 4 / 8 and f["mean_variables_changed"] == 5 / 4
    assert f["success_rate_changed"] == 2 / 4
    # Left alone: 3, 4, 6, 7; only 4 succeeds.
    assert f["success_rate_left_alone"] == 1 / 4
    assert f["mean_change"] == pytest.approx({"dropOff": 0.03, "xOff": 0.02, "yOff": 0.005})
    assert f["remaining_failures"] == {
        "rated_above_epsilon": 1, "no_correction_found": 1, "not_realizable": 1,
        "corrected_still_failed": 2, "corrected_still_failed_thin_support": 1,
    }
    assert f["error_reduction_interval"] == [None, None]


def test_bootstrap_interval_brackets_and_is_seeded():
    rng = np.random.default_rng(0)
    fp = rng.random(400) < 0.7
    fa = fp & (rng.random(400) < 0.1)
    lo, hi = bootstrap_reduction(fp, fa, 500, 3, 0.95)
    point = 1 - fa.sum() / fp.sum()
    assert lo < point < hi and hi - lo < 0.1
    assert (lo, hi) == bootstrap_reduction(fp, fa, 500, 3, 0.95)
    # No variation at all: the interval is the point.
    same = np.ones(10, dtype=bool)
    assert bootstrap_reduction(same, ~same, 50, 0, 0.95) == (1.0, 1.0)


def test_episode_plans_are_the_simulate_stages_trials():
    from pipeline.tasks import sample_values, trial_rng

    spec = load_task("sphere_dropping")
    plan, rng = plan_of(spec, 7, 12)
    r = trial_rng(7, 12)
    assert plan == sample_values(spec, r)
    assert rng.random() == r.random()  # positioned at the release perturbation


@pytest.mark.parametrize("task", ["cube_stacking", "sphere_dropping"])
def test_replay_an_unchanged_episode_reproduces_the_planned_one_bit_for_bit(task):
    from pipeline.explain.closed_loop import realize
    from pipeline.sim import Simulator, resolve_profile
    from pipeline.sim.simulator import load_scene_module

    spec = load_task(task)
    scene = load_scene_module(spec.scene)
    with Simulator(spec, resolve_profile("default", task)) as sim:
        for k in range(4):
            plan, rng = plan_of(spec, 1000, k)
            first = sim.run_trial(plan, rng, record=True)
            res0 = sim.run_trial(*plan_of(spec, 1000, k + 100), record=False)  # something in between
            assert res0.values != first.values  # another episode: other draws
            # The advised path with nothing changed: the same values, the same stream.
            values = realize(spec, {}, first.values, {}, [], "nearest", None, scene)
            assert values == plan
            again = sim.run_trial(values, plan_of(spec, 1000, k)[1], record=True)
            assert again.outcome == first.outcome and again.steps == first.steps and again.values == first.values
            assert np.array_equal(again.trajectory.positions, first.trajectory.positions)
            assert np.array_equal(again.trajectory.quaternions, first.trajectory.quaternions)


@pytest.fixture(scope="module")
def cube_model_dir(tmp_path_factory):
    """A model learned from real pybullet cube trials (seed 0), as the learn stage would."""
    import pandas as pd

    from pipeline.causal.model import fit_model
    from pipeline.causal.params import LearnParams
    from pipeline.sim import Simulator, resolve_profile
    from pipeline.tasks import sample_values, trial_rng

    spec = load_task("cube_stacking")
    rows = []
    with Simulator(spec, resolve_profile("default", spec.name)) as sim:
        for k in range(800):
            rng = trial_rng(0, k)
            res = sim.run_trial(sample_values(spec, rng), rng, record=False)
            rows.append({**res.values, "onTop": res.outcome, "trial_id": f"t{k}", "source": "sim"})
    m = fit_model(pd.DataFrame(rows), spec, LearnParams(bins={"xOff": 3, "yOff": 3, "dropOff": 3}, cv={"folds": 0}))
    d = tmp_path_factory.mktemp("prevent") / "cube_stacking"
    m.save(d)
    return d


def test_advice_prevents_failures_in_real_physics_deterministically(cube_model_dir):
    from pipeline.cli.predict import Params, make_advisor
    from pipeline.prevent import run_episodes
    from pipeline.sim import resolve_profile

    spec = load_task("cube_stacking")
    # The cell's own rating (neighbours 0): on this small model no cell's neighbourhood is
    # rated above 0.8, and these are the mechanics of corrections that reach epsilon.
    adv = make_advisor(cube_model_dir, Params(epsilon=0.8, min_support=5, margin=0.5, neighbours=0))
    physics = resolve_profile("default", spec.name)
    eps = run_episodes(spec, adv, physics, range(60), 1000)
    f = prevention_metrics(eps, 100, 200, 0)
    assert f["failures_planned"] > 20 and f["failures_advised"] < f["failures_planned"] / 2
    # An episode is left alone only if its plan was rated above epsilon or no correction was
    # found; a correction promises P above epsilon; the advice never touched the colours.
    assert all(not e.correct or not e.found for e in eps if not e.changed)
    assert all(e.correct == (e.p_planned <= 0.8) for e in eps)
    assert all(e.p_advised > 0.8 for e in eps if e.changed and e.realizable)
    assert all(set(e.changed) <= {"xOff", "yOff", "dropOff"} for e in eps)
    assert eps == run_episodes(spec, adv, physics, range(60), 1000)
    # Any subset of episodes gives the same episodes (no state carries over).
    assert run_episodes(spec, adv, physics, [7, 3], 1000) == [eps[7], eps[3]]


def test_cli_prevent_writes_only_its_out_file_and_keeps_other_tasks(cube_model_dir, tmp_path, monkeypatch, capsys):
    from pipeline.cli import main

    monkeypatch.chdir(tmp_path)
    out = tmp_path / "m" / "prevention.json"
    out.parent.mkdir()
    out.write_text(json.dumps({"sphere_dropping": {"kept": 1}, "cube_stacking": {"old": 1}}))
    params = tmp_path / "params.yaml"
    params.write_text(
        "prevent:\n  episodes: {cube_stacking: 30}\n  profiles: [default]\n  resamples: 100\n"
        "advise:\n  epsilon: 0.8\n  min_support: 5\n  margin: 0.5\n"
    )
    code = main(["prevent", str(cube_model_dir), "--out", str(out), "--params", str(params)])
    assert code == 0, capsys.readouterr().err
    got = json.loads(out.read_text())
    assert got["sphere_dropping"] == {"kept": 1}
    cube = got["cube_stacking"]
    assert set(cube) == {"advisor", "seed", "default"} and cube["default"]["episodes"] == 30
    assert cube["advisor"] == {"epsilon": 0.8, "margin": 0.5, "min_support": 5}
    assert sorted(p.name for p in tmp_path.rglob("*") if p.is_file()) == ["params.yaml", "prevention.json"]


class Recording:
    """An Advisor proxy that records every consultation."""

    def __init__(self, advisor):
        self.a, self.calls = advisor, []

    def __getattr__(self, name):  # actions_, results_, model_, margin, ...: the advisor's
        return getattr(self.a, name)

    def advise(self, plan, history=None):
        out = self.a.advise(plan, history)
        self.calls.append((dict(plan), dict(history or {}), out))
        return out


def test_a_multi_action_task_is_advised_action_by_action_with_the_measured_history(cube_model_dir):
    from pipeline.causal.model import CausalModel
    from pipeline.cli.predict import Params, make_advisor
    from pipeline.prevent import run_episodes
    from pipeline.sim import resolve_profile
    from tests.factories import two_action_spec

    spec = two_action_spec()  # xOff is action 0; yOff, dropOff and the colours action 1
    # Epsilon 0.3: P(onTop | xOff) marginalizes the later action (about 0.45 at the centre).
    adv = Recording(make_advisor(CausalModel.load(cube_model_dir, spec=spec), Params(epsilon=0.3, min_support=5, neighbours=0)))
    eps = run_episodes(spec, adv, resolve_profile("default", spec.name), range(16), 1000)
    assert len(adv.calls) == 32
    for (p0, h0, a0), (p1, h1, a1), e in zip(adv.calls[::2], adv.calls[1::2], eps):
        assert set(p0) == {"xOff"} and h0 == {}
        assert set(p1) == {"yOff", "dropOff", "colorUp", "colorDown"}
        # The history of action 1 is what action 0 executed: its advice (or its plan).
        assert h1 == {"xOff": a0.advised["xOff"]} and "xOff" not in a1.changed
        assert set(e.changed) == set(a0.changed) | set(a1.changed)
    assert any(a.changed for _, _, a in adv.calls[::2]) and any(a.changed for _, _, a in adv.calls[1::2])


def test_cli_prevent_is_the_same_whatever_the_workers(cube_model_dir, tmp_path, capsys, monkeypatch):
    from pipeline.cli import main
    from pipeline.cli import prevent as cli_prevent

    params = tmp_path / "params.yaml"
    params.write_text("prevent:\n  episodes: {cube_stacking: 15}\n  resamples: 50\nadvise:\n  min_support: 5\n")
    outs = []
    # One process, whole jobs; two workers (parts of 250: one a job); one process, parts of
    # 4 episodes (the last part short): the parts join to the same episodes in the same order.
    for w, part in ((1, 1000), (2, 250), (1, 4)):
        monkeypatch.setattr(cli_prevent, "PART_EPISODES", part)
        out = tmp_path / f"w{w}-{part}.json"
        assert main(["prevent", str(cube_model_dir), "--out", str(out), "--params", str(params), "--workers", str(w)]) == 0
        outs.append(out.read_bytes())
    assert outs[0] == outs[1] == outs[2]
    got = json.loads(outs[0])["cube_stacking"]
    assert set(got) == {"advisor", "seed", "default", "reality-gap"}
