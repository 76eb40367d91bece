"""adapt's choice of the prior strength `ess` at hand-worked numbers (pipeline/adapt.py).

The Dirichlet update is (ess * p + k) / (ess + n); the one-standard-error rule takes the first
candidate (strongest prior first) whose mean loss is within one standard error of the paired
differences from the best one.
"""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.adapt import _one_se, dirichlet


def test_dirichlet_by_hand():
    p = np.array([0.5, 0.9, 0.2])
    k = np.array([3.0, 0.0, 0.0])
    n = np.array([4.0, 10.0, 0.0])
    # (10 * 0.5 + 3) / 14 = 8/14; (10 * 0.9 + 0) / 20 = 0.45; no trials: the prior.
    assert dirichlet(p, k, n, 10.0) == pytest.approx([8 / 14, 0.45, 0.2])
    # A weaker prior follows the trials more: (1 * 0.5 + 3) / 5 = 0.7; 0.9 / 11.
    assert dirichlet(p, k, n, 1.0) == pytest.approx([0.7, 0.9 / 11, 0.2])
    # Off (None): the prior alone, whatever the trials.
    assert dirichlet(p, k, n, None) == pytest.approx(p)


CANDIDATES = [100.0, 30.0, 10.0, 1.0, None]
BEST = np.array([0.2, 0.2, 0.2, 0.2])


def test_one_se_takes_the_strongest_prior_within_one_standard_error():
    # 30: differences from the best (10) +-0.01, +-0.02: mean 0, within; 100 is 0.2 worse.
    losses = [BEST + 0.2, BEST + np.array([0.01, -0.01, 0.02, -0.02]), BEST, BEST + 0.05, BEST + 0.1]
    # The best by mean is 30 (0.2) tied with 10 (0.2): argmin takes the first, 30.
    pick, means = _one_se(CANDIDATES, losses)
    assert pick == 30.0
    assert means == {"100": 0.4, "30": 0.2, "10": 0.2, "1": 0.25, "off": 0.3}


def test_one_se_refuses_a_stronger_prior_worse_by_more_than_one_standard_error():
    # 30 is worse than 10 by 0.01 on average with differences [0.01, -0.01, 0.03, 0.01]:
    # sd 0.01633, se 0.008165 < 0.01, so 30 is not within: 10 is taken.
    losses = [BEST + 0.2, BEST + np.array([0.01, -0.01, 0.03, 0.01]), BEST, BEST + 0.05, BEST + 0.1]
    assert _one_se(CANDIDATES, losses)[0] == 10.0
    # Worse by exactly a constant: se 0, not within (the rule needs mean <= se).
    losses[1] = BEST + 0.001
    assert _one_se(CANDIDATES, losses)[0] == 10.0
    # Equal losses: the stronger prior is within.
    losses[1] = BEST.copy()
    assert _one_se(CANDIDATES, losses)[0] == 30.0


def test_one_se_a_single_unit_has_no_spread():
    losses = [np.array([0.3]), np.array([0.2]), np.array([0.2])]
    assert _one_se([10.0, 1.0, None], losses)[0] == 1.0
