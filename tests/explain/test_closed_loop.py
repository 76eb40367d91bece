"""Closed loop: realizing a solution in the scene, and re-simulating failures in pybullet."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from pipeline.causal.discretize import Intervals
from pipeline.explain.closed_loop import prevention_metrics, realize, run_closed_loop, trial_number
from pipeline.tasks import load_task, sample_values, trial_rng

def scene():
    from pipeline.tasks.sphere_dropping import scene as sphere_dropping

    return sphere_dropping


# Intervals in units of the glass's base size W and height H (contSize = s W, contHeight = s H
# for a glass of scalingFactor s), so the expected scaling factors below are hand-worked.
W, H = scene().BASE_SIZE["Glass"], scene().BASE_HEIGHT["Glass"]
SPHERE_IV = {
    "xOff": Intervals("xOff", (-0.06, -0.02, 0.02, 0.06), ("x1", "x2", "x3")),
    "contSize": Intervals("contSize", (0.1 * W, 0.5 * W, 0.7 * W, 2.5 * W), ("s1", "s2", "s3")),
    "contHeight": Intervals("contHeight", (0.05 * H, 0.3 * H, 0.4 * H, 0.6 * H, 2 * H), ("h1", "h2", "h3", "h4")),
}
GLASS = {"xOff": 0.05, "yOff": 0.0, "contType": "Glass", "scalingFactor": 0.45, "contColor": "Red",
         "contSize": 0.45 * W, "contHeight": 0.45 * H, "contCurvature": "None"}


def test_trial_number():
    assert trial_number("cube_stacking-default-s0-0000042") == 42
    with pytest.raises(ValueError, match="trial number"):
        trial_number("t-x")


def test_offsets_move_to_the_midpoint_or_inside_the_interval():
    spec = load_task("sphere_dropping")
    sol = {"xOff": "x3"}
    mid = realize(spec, SPHERE_IV, GLASS, sol, ["xOff"], "midpoint", np.random.default_rng(0), scene())
    assert mid["xOff"] == pytest.approx(0.04) and mid["scalingFactor"] == 0.45 and mid["contType"] == "Glass"
    assert "contSize" not in mid  # measured: the scene derives it
    draws = [realize(spec, SPHERE_IV, GLASS, sol, ["xOff"], "draw", np.random.default_rng(i), scene())["xOff"] for i in range(20)]
    assert all(0.02 <= d <= 0.06 for d in draws) and len(set(draws)) == 20


def test_size_and_height_together_are_an_interval_of_the_scaling_factor():
    # s2 = (0.5 W, 0.7 W] -> s in (0.5, 0.7]; h3 = (0.4 H, 0.6 H] -> s in (0.4, 0.6];
    # both: (0.5, 0.6], midpoint 0.55.
    spec = load_task("sphere_dropping")
    sol = {"contSize": "s2", "contHeight": "h3"}
    out = realize(spec, SPHERE_IV, GLASS, sol, ["contSize", "contHeight"], "midpoint", np.random.default_rng(0), scene())
    assert out["contType"] == "Glass" and out["scalingFactor"] == pytest.approx(0.55)
    out = realize(spec, SPHERE_IV, GLASS, sol, ["contSize", "contHeight"], "draw", np.random.default_rng(0), scene())
    assert out["contType"] == "Glass" and 0.5 <= out["scalingFactor"] <= 0.6


def test_a_glass_that_cannot_be_wide_and_low_becomes_another_type():
    # s3 = (0.7 W, 2.5 W] needs s > 0.7 and h1 = (0.05 H, 0.3 H] needs s <= 0.3: no glass.
    # The next type in spec order whose scaling interval is not empty takes its place.
    sd = scene()
    spec = load_task("sphere_dropping")
    sol = {"contSize": "s3", "contHeight": "h1"}
    out = realize(spec, SPHERE_IV, GLASS, sol, ["contSize", "contHeight"], "midpoint", np.random.default_rng(0), sd)
    t = out["contType"]
    assert t in ("Plate", "Bowl")
    lo = max(0.7 * W / sd.BASE_SIZE[t], 0.05 * H / sd.BASE_HEIGHT[t])
    hi = min(2.5 * W / sd.BASE_SIZE[t], 0.3 * H / sd.BASE_HEIGHT[t])
    assert lo < hi and out["scalingFactor"] == pytest.approx((lo + hi) / 2)


def test_prevention_metrics_hand_worked():
    from pipeline.explain.closed_loop import LoopTrial

    done = [
        LoopTrial("a", False, {"midpoint": True, "draw": True}),
        LoopTrial("b", False, {"midpoint": True, "draw": False}),
        LoopTrial("c", True, {"midpoint": False, "draw": None}),
        LoopTrial("d", False, {"midpoint": True, "draw": True}),
    ]
    m = prevention_metrics(10, done)
    assert m == {
        "explained_sim_failures": 10, "sampled": 4, "replay_reproduces_failure": 0.75,
        "prevented_midpoint": 0.75, "unrealizable_midpoint": 0,
        "prevented_draw": 0.5, "unrealizable_draw": 1,
    }


def simulate_trials(task: str, n: int, seed: int = 3) -> pd.DataFrame:
    """Trials as the simulate stage makes them (values and perturbation from trial_rng(seed, k))."""
    from pipeline.sim import Simulator, resolve_profile

    spec = load_task(task)
    rows = []
    with Simulator(spec, resolve_profile("default", task)) as sim:
        for k in range(n):
            rng = trial_rng(seed, k)
            values = sample_values(spec, rng)
            res = sim.run_trial(values, rng, record=False)
            rows.append(
                {"trial_id": f"{task}-default-s{seed}-{k:07d}", "task": task, "source": "sim", "robot": None,
                 "seed": seed, "profile": "default", "has_trajectory": False, **res.values,
                 spec.outcome.name: res.outcome}
            )
    return pd.DataFrame(rows)


def test_closed_loop_on_real_physics_cube():
    from pipeline.causal.model import fit_model
    from pipeline.causal.params import LearnParams
    from pipeline.cli.explain import Params, search_settings
    from pipeline.explain.batch import explain_failures, failed_trials
    from pipeline.explain.search import Explainer

    spec = load_task("cube_stacking")
    df = simulate_trials("cube_stacking", 1500)
    m = fit_model(df, spec, LearnParams(bins={"xOff": 5, "yOff": 5, "dropOff": 3}, cv={"folds": 0}))
    ex = Explainer(m, search_settings(Params(min_support=5), spec))
    records = list(explain_failures(ex, failed_trials(df, "onTop", (True,)), "none"))
    assert sum(r["found"] for r in records) > 20
    rows = df.to_dict("records")
    metrics, done = run_closed_loop(spec, m.intervals, rows, records, sample_size=12, seed=7)
    # The unchanged trial replays to the same failure: the same trial stream, advanced alike.
    assert metrics["sampled"] == 12 and metrics["replay_reproduces_failure"] == 1.0
    # The rate, worked independently: each sampled failure simulated again by hand with its
    # changed variables at the midpoints of the solution's intervals (cube variables are all
    # set directly), on the same trial stream; the share of successes is prevented_midpoint.
    from pipeline.sim import Simulator, resolve_profile

    by_id = {r["trial_id"]: r for r in records}
    outcomes = []
    with Simulator(spec, resolve_profile("default", spec.name)) as sim:
        for t in done:
            row, rec = df.set_index("trial_id").loc[t.trial_id], by_id[t.trial_id]
            values = {v.name: row[v.name] for v in spec.sampled_variables}
            for var in rec["changed"]:
                iv = m.intervals[var]
                lo, hi = iv.bounds(list(iv.labels).index(rec["solution_intervals"][var]))
                values[var] = (lo + hi) / 2
            rng = trial_rng(3, trial_number(t.trial_id))
            sample_values(spec, rng)
            outcomes.append(bool(sim.run_trial(values, rng, record=False).outcome))
    assert [t.success["midpoint"] for t in done] == outcomes
    assert metrics["prevented_midpoint"] == sum(outcomes) / 12 and metrics["unrealizable_midpoint"] == 0
    # And the fixes work far more often than the failures they replace (all 12 failed).
    assert sum(outcomes) >= 6
    again, _ = run_closed_loop(spec, m.intervals, rows, records, sample_size=12, seed=7)
    assert again == metrics
