"""Common random numbers in the prevention experiment, through `run_advised` itself.

The advised run of episode k must draw its release perturbation from the same stream as the
planned run (trial_rng(seed, k), positioned after the plan's draws). A change that does not
touch the physics (the upper cube's colour) must then reproduce the planned trajectory bit
for bit; a change that does (an x offset) must give what a fresh run of the advised values
on that same stream gives. Another stream (seed + 1, k + 1, a fresh generator) breaks both.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pipeline.prevent import plan_of, run_advised, run_planned
from pipeline.tasks import load_task

CUBE = load_task("cube_stacking")
COLOURS = ["Red", "Blue", "Green", "Orange"]


class RecordingSim:
    """A real Simulator whose trials are all recorded (poses kept) and listed."""

    def __init__(self, sim):
        self.sim, self.spec, self.runs = sim, sim.spec, []

    def run_trial(self, values, rng, record=False):
        res = self.sim.run_trial(values, rng, record=True)
        self.runs.append((dict(values), res))
        return res


class Forcing:
    """The real Advisor, whose answer is replaced by `change(advice, plan)`: the experiment's
    machinery (realize, re-run) is what is tested, not the model's choice."""

    def __init__(self, advisor, change):
        self.a, self.change = advisor, change

    def __getattr__(self, name):
        return getattr(self.a, name)

    def advise(self, plan, history=None):
        return self.change(self.a.advise(plan, history), plan)


@pytest.fixture(scope="module")
def advisor():
    from pipeline.advise import Advisor
    from pipeline.causal.model import fit_model
    from pipeline.causal.params import LearnParams
    from tests.planted import cube_frame

    m = fit_model(cube_frame(4000), CUBE, LearnParams(cv={"folds": 0}))
    return Advisor(m, epsilon=0.8, min_support=5)


@pytest.fixture(scope="module")
def sim():
    from pipeline.sim import Simulator, resolve_profile

    with Simulator(CUBE, resolve_profile("default", CUBE.name)) as s:
        yield s


@pytest.fixture(scope="module")
def scene():
    from pipeline.sim.simulator import load_scene_module

    return load_scene_module(CUBE.scene)


def recolour(advice, plan):
    other = COLOURS[(COLOURS.index(plan["colorUp"]) + 1) % 4]
    return dataclasses.replace(advice, changed=["colorUp"], advised={**plan, "colorUp": other},
                               advised_intervals={**advice.intervals, "colorUp": other})


def test_a_change_that_leaves_the_physics_alone_replays_the_planned_trajectory(advisor, sim, scene):
    seed = 1000
    for k in range(6):
        rec = RecordingSim(sim)
        planned, ok = run_planned(rec, k, seed)
        ep = run_advised(rec, Forcing(advisor, recolour), k, seed, planned, ok, scene)
        assert ep.changed == ("colorUp",) and ep.realizable
        (plan, first), (values, again) = rec.runs
        assert values == {**plan, "colorUp": COLOURS[(COLOURS.index(plan["colorUp"]) + 1) % 4]}
        # Same stream: the same release, the same physics, step for step.
        assert again.steps == first.steps
        assert np.array_equal(again.trajectory.positions, first.trajectory.positions)
        assert ep.success_advised == ep.success_planned == ok


def test_a_real_change_runs_on_the_planned_episodes_stream(advisor, sim, scene):
    from pipeline.advise import nearest_inside

    xs = advisor.model_.states("xOff")
    edges = advisor.model_.intervals["xOff"]

    def shift_x(advice, plan):
        # One interval to the left (or to the right from the leftmost), as the Advisor places it.
        i = xs.index(advice.intervals["xOff"])
        j = i - 1 if i > 0 else 1
        x = nearest_inside(plan["xOff"], *edges.bounds(j), advisor.margin)
        return dataclasses.replace(advice, changed=["xOff"], advised={**plan, "xOff": x},
                                   advised_intervals={**advice.intervals, "xOff": xs[j]})

    seed = 1000
    for k in range(6):
        rec = RecordingSim(sim)
        planned, ok = run_planned(rec, k, seed)
        ep = run_advised(rec, Forcing(advisor, shift_x), k, seed, planned, ok, scene)
        (plan, first), (values, again) = rec.runs
        assert ep.changed == ("xOff",) and values["xOff"] != plan["xOff"]
        assert {v: x for v, x in values.items() if v != "xOff"} == {v: x for v, x in plan.items() if v != "xOff"}
        # Episode k's own stream, positioned after the plan's draws, as the planned run had it.
        _, rng = plan_of(CUBE, seed, k)
        fresh = sim.run_trial(values, rng, record=True)
        assert fresh.steps == again.steps
        assert np.array_equal(fresh.trajectory.positions, again.trajectory.positions)
        assert ep.change == {"xOff": pytest.approx(abs(values["xOff"] - plan["xOff"]))} and ep.change["xOff"] > 0
        assert ep.success_advised == (bool(again.outcome) in set(CUBE.outcome.goal))


# -- the figures at hand-worked numbers ---------------------------------------------------------


def test_the_reduction_interval_is_the_95_percent_one():
    from pipeline.prevent import bootstrap_reduction

    # Every episode failed as planned; 100 of 400 failed as advised: the reduction is
    # 1 - K/400 with K ~ Binomial(400, 0.25) resampled: point 0.75, sd sqrt(0.25 * 0.75 / 400)
    # = 0.021651, 95 % interval about 0.75 -+ 1.96 * 0.021651 = [0.7076, 0.7924] (an 80 % one
    # would be [0.7223, 0.7777]).
    fp = np.ones(400, dtype=bool)
    fa = np.zeros(400, dtype=bool)
    fa[:100] = True
    lo, hi = bootstrap_reduction(fp, fa, 20000, 5, 0.95)
    assert lo == pytest.approx(0.7076, abs=0.005) and hi == pytest.approx(0.7924, abs=0.005)
    lo, hi = bootstrap_reduction(fp, fa, 20000, 5, 0.80)
    assert lo == pytest.approx(0.7223, abs=0.005) and hi == pytest.approx(0.7777, abs=0.005)


def test_resamples_without_a_planned_failure_are_dropped():
    from pipeline.prevent import bootstrap_reduction

    # One planned failure in 10 episodes, prevented: a resample holds it (reduction 1) or
    # not (0.9^10 = 35 % of them: no reduction defined, dropped). Every kept one reads 1.
    fp = np.zeros(10, dtype=bool)
    fp[0] = True
    assert bootstrap_reduction(fp, np.zeros(10, dtype=bool), 500, 0, 0.95) == (1.0, 1.0)
    # No planned failure anywhere: no interval; no resamples or no episodes: none either.
    assert bootstrap_reduction(np.zeros(10, dtype=bool), np.zeros(10, dtype=bool), 50, 0, 0.95) == (None, None)
    assert bootstrap_reduction(fp, fp, 0, 0, 0.95) == (None, None)
    assert bootstrap_reduction(fp[:0], fp[:0], 50, 0, 0.95) == (None, None)


def _ep(k, plan_ok, adv_ok, changed=(), support=50, realizable=True):
    from pipeline.prevent import Episode

    return Episode(k, plan_ok, adv_ok, 0.5, bool(changed), bool(changed), realizable, tuple(changed), 0.9, support, {})


def test_thin_support_is_strictly_below_the_threshold():
    from pipeline.prevent import prevention_metrics

    eps = [_ep(0, False, False, ["xOff"], support=19), _ep(1, False, False, ["xOff"], support=20),
           _ep(2, False, False, ["xOff"], support=None), _ep(3, True, True)]
    f = prevention_metrics(eps, thin_support=20, resamples=0, seed=0)
    assert f["remaining_failures"]["corrected_still_failed"] == 3
    assert f["remaining_failures"]["corrected_still_failed_thin_support"] == 1
    assert f["error_reduction"] == 0.0 and f["prevented"] == 0 and f["caused"] == 0
    # No planned failure: no reduction (not a division by zero).
    f = prevention_metrics([_ep(0, True, True), _ep(1, True, False, ["xOff"])], 20, 0, 0)
    assert f["error_reduction"] is None and f["caused"] == 1 and f["failure_rate_advised"] == 0.5
    assert prevention_metrics([], 20, 0, 0)["changed_share"] is None


def test_a_later_action_is_executed_on_the_earlier_actions_advice(sim, scene):
    # Two actions (x first): the first advice moves x one interval, the second recolours the
    # upper cube. The last run executes both: the advised x (not the drawn one) and the colour.
    from pipeline.advise import Advisor, nearest_inside
    from pipeline.causal.model import fit_model
    from pipeline.causal.params import LearnParams
    from tests.factories import two_action_spec
    from tests.planted import cube_frame

    spec = two_action_spec()
    adv = Advisor(fit_model(cube_frame(4000), spec, LearnParams(cv={"folds": 0})), epsilon=0.8, min_support=5)
    xs, edges = adv.model_.states("xOff"), adv.model_.intervals["xOff"]
    moved = {}

    def change(advice, plan):
        if "xOff" in plan:
            i = xs.index(advice.intervals["xOff"])
            j = i - 1 if i > 0 else 1
            moved["xOff"] = nearest_inside(plan["xOff"], *edges.bounds(j), adv.margin)
            return dataclasses.replace(advice, changed=["xOff"], advised={**plan, "xOff": moved["xOff"]},
                                       advised_intervals={**advice.intervals, "xOff": xs[j]})
        return recolour(advice, plan)

    import pipeline.prevent as prevent

    seed = 1000
    for k in range(3):
        rec = RecordingSim(sim)
        rec.spec = spec
        planned, ok = run_planned(rec, k, seed)
        ep = prevent.run_advised(rec, Forcing(adv, change), k, seed, planned, ok, scene)
        assert ep.changed == ("xOff", "colorUp")
        (plan, _), (first_fix, _), (last, again) = rec.runs
        assert first_fix == {**plan, "xOff": moved["xOff"]}
        assert last == {**first_fix, "colorUp": COLOURS[(COLOURS.index(plan["colorUp"]) + 1) % 4]}
        assert ep.success_advised == (bool(again.outcome) in set(spec.outcome.goal))


def test_the_interval_weighs_every_episode_alike():
    from pipeline.prevent import bootstrap_reduction

    # 10 planned failures, the last one not prevented: the reduction is 1 - K/10 with
    # K ~ Bin(10, 0.1). P(K >= 2) = 1 - 0.736 = 0.264 > 0.25 and P(K >= 1) = 0.651 < 0.75,
    # so the 50 % interval (quartiles) is [0.8, 1.0] (episodes drawn with a wrong weight,
    # the last one twice as often, would give [0.7, 0.9]).
    fp = np.ones(10, dtype=bool)
    fa = np.zeros(10, dtype=bool)
    fa[9] = True
    assert bootstrap_reduction(fp, fa, 20000, 0, 0.5) == (pytest.approx(0.8), pytest.approx(1.0))


def test_a_resample_with_one_planned_failure_counts():
    from pipeline.prevent import bootstrap_reduction

    # Episode 0 failed as planned and as advised; episode 1 succeeded as planned, failed as
    # advised. Resamples {0, 0}: reduction 0; {0, 1} (twice as likely): 1 - 2/1 = -1;
    # {1, 1}: no planned failure, dropped. 95 % interval [-1, 0].
    assert bootstrap_reduction(np.array([True, False]), np.array([True, True]), 2000, 0, 0.95) == (-1.0, 0.0)


def test_prevention_metrics_defaults_and_rates():
    from pipeline.prevent import bootstrap_reduction, prevention_metrics

    eps = [_ep(k, k % 3 != 0, k % 5 != 0) for k in range(30)]  # none changed
    f = prevention_metrics(eps, 20, 500, 3)
    fp = np.array([not e.success_planned for e in eps])
    fa = np.array([not e.success_advised for e in eps])
    # The interval is the 95 % one by default.
    assert f["error_reduction_interval"] == list(bootstrap_reduction(fp, fa, 500, 3, 0.95))
    assert f["failure_rate_planned"] == 10 / 30 and f["failure_rate_advised"] == 6 / 30
    assert f["mean_variables_changed"] == 0.0 and f["changed_share"] == 0.0
    assert f["mean_p_advised_of_changed"] is None and f["success_rate_changed"] is None


def test_the_resampling_chunks_add_up_to_the_resamples():
    from pipeline.prevent import bootstrap_reduction

    fp = np.ones(400, dtype=bool)
    fa = np.zeros(400, dtype=bool)
    fa[:100] = True
    # 400 episodes: chunks of 5000 resamples; 12345 is two whole chunks and a short one.
    lo, hi = bootstrap_reduction(fp, fa, 12345, 5, 0.95)
    assert lo == pytest.approx(0.7076, abs=0.006) and hi == pytest.approx(0.7924, abs=0.006)
    # One resample: an interval of one value.
    lo, hi = bootstrap_reduction(fp, fa, 1, 5, 0.95)
    assert lo == hi and 0.6 < lo < 0.9
    # More episodes than a chunk holds (2,000,000 indices): one resample a chunk.
    big = np.ones(2_000_001, dtype=bool)
    assert bootstrap_reduction(big, ~big, 2, 0, 0.95) == (1.0, 1.0)


def test_run_episodes_reports_each_episode_once(advisor):
    from pipeline.prevent import run_episodes
    from pipeline.sim import resolve_profile

    done = []
    eps = run_episodes(CUBE, advisor, resolve_profile("default", CUBE.name), [4, 1, 2], 1000, progress=done.append)
    assert done == [1, 1, 1] and [e.k for e in eps] == [4, 1, 2]


def test_an_advice_the_scene_cannot_realize_is_executed_as_planned():
    # A glass that is both as wide as the widest containers and as low as the lowest: no
    # scale of a glass is both (its size and height grow together), and the type is fixed
    # by the advice itself. The episode keeps its planned run.
    from pipeline.advise import Advisor
    from pipeline.causal.model import fit_model
    from pipeline.causal.params import LearnParams
    from pipeline.sim import Simulator, resolve_profile
    from pipeline.sim.simulator import load_scene_module
    from tests.planted import sphere_frame

    spec = load_task("sphere_dropping")
    m = fit_model(sphere_frame(4000), spec, LearnParams(cv={"folds": 0}))
    adv = Advisor(m, epsilon=0.8, min_support=5)
    size, height = m.states("contSize")[-1], m.states("contHeight")[0]

    def impossible(advice, plan):
        return dataclasses.replace(advice, changed=["contType", "contSize", "contHeight"],
                                   advised_intervals={**advice.intervals, "contType": "Glass", "contSize": size,
                                                      "contHeight": height})

    with Simulator(spec, resolve_profile("default", spec.name)) as s:
        rec = RecordingSim(s)
        planned, ok = run_planned(rec, 0, 1000)
        ep = run_advised(rec, Forcing(adv, impossible), 0, 1000, planned, ok, load_scene_module(spec.scene))
    assert not ep.realizable and ep.changed == ("contType", "contSize", "contHeight")
    assert len(rec.runs) == 1 and ep.success_advised == ep.success_planned == ok
