"""sim2real metrics: hand-worked numbers, seeded bootstrap, points, and the CLI on a real model."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from pipeline import sim2real
from pipeline.tasks import load_task

CUBE = load_task("cube_stacking")


# --- the numbers, by hand --------------------------------------------------------------------


def test_accuracy_hand_worked():
    # P_model .9/.5/.1 against 4/5, 2/5, 0/5: |.1| + |.1| + |.1| over 3 -> 1 - 0.1 = 0.9.
    assert sim2real.sim2real_accuracy([0.9, 0.5, 0.1], [4 / 5, 2 / 5, 0 / 5]) == pytest.approx(0.9)
    # Perfect agreement, and the worst case.
    assert sim2real.sim2real_accuracy([1.0, 0.0], [1.0, 0.0]) == 1.0
    assert sim2real.sim2real_accuracy([1.0, 0.0], [0.0, 1.0]) == 0.0


def test_correspondence_hand_worked():
    # Robot A 5/5, 3/5, 1/5; robot B 4/5, 3/5, 3/5: |.2| + 0 + |.4| over 3 = 0.2 -> 0.8.
    assert sim2real.correspondence([1.0, 0.6, 0.2], [0.8, 0.6, 0.6]) == pytest.approx(0.8)


def test_agreement_rejects_unpaired():
    with pytest.raises(ValueError):
        sim2real.agreement([0.1, 0.2], [0.1])
    assert np.isnan(sim2real.agreement([], []))


def test_wilson_interval_hand_worked():
    # 0 of 1 at 95 %: z = 1.96, centre = (z²/2)/(1 + z²) = 0.4899, half = the same: [0, 0.7935].
    lo, hi = sim2real.wilson_interval([0], [1])
    assert lo[0] == pytest.approx(0.0, abs=1e-12)
    assert hi[0] == pytest.approx(0.7935, abs=1e-3)
    # 5 of 10: symmetric about 0.5, half-width 0.2814.
    lo, hi = sim2real.wilson_interval([5], [10])
    assert (lo[0], hi[0]) == pytest.approx((0.2366, 0.7634), abs=1e-3)


# --- bootstrap ---------------------------------------------------------------------------------


def test_bootstrap_seeded_and_key_dependent():
    p_model = np.array([0.9, 0.5, 0.1])
    counts = ([4, 2, 0], [5, 5, 5])
    a = sim2real.bootstrap_agreement(sim2real.stream_rng(7, "cube", "tiago"), p_model, counts, 500)
    b = sim2real.bootstrap_agreement(sim2real.stream_rng(7, "cube", "tiago"), p_model, counts, 500)
    c = sim2real.bootstrap_agreement(sim2real.stream_rng(7, "cube", "ur3"), p_model, counts, 500)
    assert a == b
    assert a.value == pytest.approx(0.9)
    assert a.low <= a.value <= a.high and a.low < a.high
    # Another key is another stream (the quantiles of so few trials may still coincide).
    assert c.value == a.value
    assert sim2real.stream_rng(7, "cube", "tiago").random() != sim2real.stream_rng(7, "cube", "ur3").random()
    assert a.points == 3 and a.trials == 15


def test_bootstrap_single_trial_points_do_not_move():
    # Resampling one trial returns that trial: the interval is a single value.
    fig = sim2real.bootstrap_agreement(np.random.default_rng(0), [0.7, 0.2], ([1, 0], [1, 1]), 200)
    assert fig.low == fig.high == pytest.approx(1 - (0.3 + 0.2) / 2)


def test_bootstrap_coverage_sanity():
    # 12 points, true rates away from the model's (so |.| is not folded near zero), 20
    # trials each: the 95 % interval should cover the true accuracy in most repetitions.
    rng = np.random.default_rng(1)
    p_true = np.linspace(0.1, 0.9, 12)
    p_model = np.clip(p_true + np.where(np.arange(12) % 2, 0.3, -0.3), 0, 1)
    truth = sim2real.sim2real_accuracy(p_model, p_true)
    n = np.full(12, 20)
    covered = 0
    reps = 200
    for r in range(reps):
        k = rng.binomial(n, p_true)
        fig = sim2real.bootstrap_agreement(np.random.default_rng(100 + r), p_model, (k, n), 400)
        covered += fig.low <= truth <= fig.high
    assert 0.85 <= covered / reps <= 1.0


def test_bootstrap_correspondence_resamples_both():
    ka, na = [5, 3, 1], [5, 5, 5]
    kb, nb = [4, 3, 3], [5, 5, 5]
    fig = sim2real.bootstrap_agreement(np.random.default_rng(3), (ka, na), (kb, nb), 1000)
    assert fig.value == pytest.approx(0.8)
    assert fig.trials == 30
    assert fig.low < 0.8 < fig.high


# --- points ------------------------------------------------------------------------------------


def real_trials(rows):
    """A trials frame with cube variables from (robot, xOff, yOff, dropOff, onTop) tuples."""
    df = pd.DataFrame(rows, columns=["robot", "xOff", "yOff", "dropOff", "onTop"])
    df["source"] = "real"
    df["task"] = "cube_stacking"
    df["colorUp"] = "Red"
    df["colorDown"] = "Blue"
    return df


def test_evaluation_points_groups_and_shares_ids():
    rows = []
    # tiago: point A (0, 0, 0.005) 4/5; point B (0.01, 0, 0.02) 1/2. ur3: point A 2/3, point C 1/1.
    rows += [("tiago", 0.0, 0.0, 0.005, s) for s in [1, 1, 1, 1, 0]]
    rows += [("tiago", 0.01, 0.0, 0.02, s) for s in [1, 0]]
    rows += [("ur3", 0.0, 0.0, 0.005, s) for s in [1, 0, 1]]
    rows += [("ur3", 0.02, 0.02, 0.05, True)]
    df = real_trials(rows)
    df["onTop"] = df["onTop"].astype(bool)
    # A simulated row at point A must not count.
    sim = df.iloc[[0]].assign(source="sim", onTop=False)
    pts = sim2real.evaluation_points(pd.concat([df, sim]), CUBE, ["xOff", "yOff", "dropOff"])
    got = {(r.robot, r.point): (r.trials, r.successes) for r in pts.itertuples()}
    assert got == {("tiago", "p01"): (5, 4), ("tiago", "p02"): (2, 1), ("ur3", "p01"): (3, 2), ("ur3", "p03"): (1, 1)}
    shared = sim2real.shared_points(pts, "tiago", "ur3")
    assert list(shared["point"]) == ["p01"]
    assert shared["p_real_a"].iloc[0] == pytest.approx(0.8)


def test_evaluation_points_missing_value_is_unspecified():
    df = real_trials([("tiago", 0.0, 0.0, np.nan, True), ("tiago", 0.0, 0.0, np.nan, False), ("tiago", 0.0, 0.0, 0.005, True)])
    pts = sim2real.evaluation_points(df, CUBE, ["xOff", "yOff", "dropOff"])
    assert sorted(pts["trials"]) == [1, 2]
    settings = sim2real.point_settings(df, CUBE, ["xOff", "yOff", "dropOff"])
    # The point without dropOff does not set it (a re-simulation draws it); both set the colours.
    assert "dropOff" not in settings["p02"] and settings["p01"]["dropOff"] == 0.005
    assert settings["p01"]["colorUp"] == "Red"


def test_noise_ceiling_hand_worked():
    # P = 0.5, 2 trials: K = 0, 1, 2 with 1/4, 1/2, 1/4 -> E|0.5 - K/2| = 0.25 -> 0.75.
    assert sim2real.noise_ceiling([0.5], [2]) == pytest.approx(0.75)
    # P = 0.5, 5 trials: E|0.5 - K/5| = 0.1875 -> 0.8125; certain outcomes lose nothing.
    assert sim2real.noise_ceiling([0.5, 1.0, 0.0], [5, 5, 1]) == pytest.approx(1 - 0.1875 / 3)
