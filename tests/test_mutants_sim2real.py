"""sim2real's bootstrap at hand-worked numbers: the resampling unit is the point's n trials.

With the model's P at 0 at every point, the resampled figure is 1 - mean_i K_i / n_i with
K_i ~ Binomial(n_i, k_i / n_i), so its standard deviation is known in closed form:
sd = sqrt(sum_i p_i (1 - p_i) / n_i) / m. Two points, (k, n) = (5, 25) and (50, 100):
  var = (0.2 * 0.8 / 25 + 0.5 * 0.5 / 100) / 4 = (0.0064 + 0.0025) / 4 = 0.002225,
  sd = 0.047170, half width = 1.959964 * 0.047170 = 0.092452,
  value = 1 - (0.2 + 0.5) / 2 = 0.65, interval [0.557548, 0.742452].
Resampling one trial per point (sd sqrt(0.16 + 0.25) / 2 = 0.32) gives [0.023, 1.0].
"""

from __future__ import annotations

import numpy as np
import pytest

from pipeline import sim2real


def test_the_interval_half_width_is_the_binomial_sd_of_n_trials_per_point():
    fig = sim2real.bootstrap_agreement(np.random.default_rng(0), [0.0, 0.0], ([5, 50], [25, 100]), 20000)
    assert fig.value == pytest.approx(0.65)
    # 20000 resamples: the sd is estimated within ~0.5 %, the half width within 0.0005.
    assert fig.low == pytest.approx(0.557548, abs=0.002)
    assert fig.high == pytest.approx(0.742452, abs=0.002)
    assert fig.points == 2 and fig.trials == 125


def test_more_trials_per_point_narrow_the_interval_by_their_square_root():
    # Same rates, 4x the trials: half the half width (0.092452 / 2 = 0.046226).
    fig = sim2real.bootstrap_agreement(np.random.default_rng(1), [0.0, 0.0], ([20, 200], [100, 400]), 20000)
    assert fig.value == pytest.approx(0.65)
    assert fig.high - fig.value == pytest.approx(0.046226, abs=0.0015)
    assert fig.value - fig.low == pytest.approx(0.046226, abs=0.0015)


def test_correspondence_adds_both_sides_variances():
    # Robot A (k, n) = (10, 40) against robot B (30, 40) at one point: |K_A/40 - K_B/40| stays
    # positive (0.5 apart, sd 0.1), so the figure's sd is sqrt(0.25*0.75/40 + 0.75*0.25/40)
    # = 0.096825; half width 1.959964 * 0.096825 = 0.189774 around 1 - 0.5 = 0.5.
    fig = sim2real.bootstrap_agreement(np.random.default_rng(2), ([10], [40]), ([30], [40]), 20000)
    assert fig.value == pytest.approx(0.5)
    assert fig.low == pytest.approx(0.5 - 0.189774, abs=0.006)
    assert fig.high == pytest.approx(0.5 + 0.189774, abs=0.006)
    assert fig.trials == 80


def test_the_interval_is_clipped_to_one():
    # P_model 1 against 19/20: value 0.95, half width 1.96 * sqrt(0.95 * 0.05 / 20) = 0.0955.
    fig = sim2real.bootstrap_agreement(np.random.default_rng(3), [1.0], ([19], [20]), 20000)
    assert fig.value == pytest.approx(0.95)
    assert fig.high == 1.0
    assert fig.low == pytest.approx(0.95 - 0.0955, abs=0.004)


def test_bad_counts_are_refused():
    for k, n in (([3], [0]), ([-1], [5]), ([6], [5])):
        with pytest.raises(ValueError, match="0 <= successes <= trials"):
            sim2real.bootstrap_agreement(np.random.default_rng(0), [0.5], (k, n), 10)
    # The bounds themselves are allowed: k = 0 and k = n.
    fig = sim2real.bootstrap_agreement(np.random.default_rng(0), [0.5, 0.5], ([0, 5], [5, 5]), 10)
    assert fig.low == fig.high == pytest.approx(0.5)


def test_noise_ceiling_at_hand_worked_points():
    # P = 0.5 at 5 trials: E|0.5 - K/5| = 2 * (1/32 * 0.5 + 5/32 * 0.3 + 10/32 * 0.1) = 0.1875.
    # P = 1 at any n: no loss. Mean loss (0.1875 + 0) / 2.
    assert sim2real.noise_ceiling([0.5, 1.0], [5, 7]) == pytest.approx(1 - 0.1875 / 2)


def test_the_lower_end_is_clipped_to_zero():
    # P_model 1 against 1/20: value 0.05, half width 1.96 * sqrt(0.05 * 0.95 / 20) = 0.0955 > 0.05.
    fig = sim2real.bootstrap_agreement(np.random.default_rng(4), [1.0], ([1], [20]), 20000)
    assert fig.value == pytest.approx(0.05)
    assert fig.low == 0.0 and fig.high == pytest.approx(0.05 + 0.0955, abs=0.004)


def test_a_point_without_trials_is_refused_alone():
    # n = 0 with k = 0: only the trials check catches it.
    with pytest.raises(ValueError, match="0 <= successes <= trials"):
        sim2real.bootstrap_agreement(np.random.default_rng(0), [0.5], ([0], [0]), 10)


def test_no_points_no_figure():
    import math

    fig = sim2real.bootstrap_agreement(np.random.default_rng(0), [], ([], []), 10)
    assert math.isnan(fig.value) and math.isnan(fig.low) and math.isnan(fig.high)
    assert (fig.points, fig.trials) == (0, 0)


def test_the_wilson_interval_of_all_successes_ends_at_one():
    # k = n = 16: centre + half is 1 + 2e-16 in floating point; the bound is 1 exactly.
    lo, hi = sim2real.wilson_interval([16, 0], [16, 16])
    assert hi[0] == 1.0 and lo[1] == 0.0
    # By hand (z = 1.959964, n = 16): centre (1 + z^2/32) / (1 + z^2/16) = 0.90319, half
    # z sqrt(z^2 / 1024) / (1 + z^2/16) = 0.09681: 0.80638.
    assert lo[0] == pytest.approx(0.8064, abs=2e-4)


def test_the_wilson_interval_of_no_success_starts_at_zero():
    # k = 0, n = 21: centre - half is -1e-17 in floating point; the bound is 0 exactly.
    lo, hi = sim2real.wilson_interval([0], [21])
    assert lo[0] == 0.0 and hi[0] > 0.0


def test_the_spread_of_a_folded_difference():
    # P_model 0.5 at a point of (k, n) = (2, 4): the resampled |0.5 - K/4| with K ~ Bin(4, 0.5)
    # is 0.5 (prob 2/16), 0.25 (8/16) or 0 (6/16): mean 3/16, E[x^2] = 1/16, variance
    # 1/16 - 9/256 = 7/256, sd 0.165359; half width 1.959964 * 0.165359 = 0.324097 below the
    # value 1.0. (Without the fold, sd(K/4) = 0.25 would give 0.49.)
    fig = sim2real.bootstrap_agreement(np.random.default_rng(5), [0.5], ([2], [4]), 20000)
    assert fig.value == 1.0 and fig.high == 1.0
    assert fig.low == pytest.approx(1.0 - 0.324097, abs=0.006)
