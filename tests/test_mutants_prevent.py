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
