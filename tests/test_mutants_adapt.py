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


def _prior(q=3):
    from pipeline.adapt import Prior

    p = np.full(q, 0.5)
    return Prior(parents=("x",), shape=(q,), p_sim=p, logit_sim=np.zeros(q), support=np.full(q, 100),
                 features=np.zeros((q, 0)), feature_names=())


def _counts(ys_per_config):
    from pipeline.adapt import RealCounts

    config = np.array([c for c, ys in enumerate(ys_per_config) for _ in ys])
    success = np.array([y for ys in ys_per_config for y in ys], dtype=bool)
    return RealCounts(tuple(f"t{i}" for i in range(len(config))), config, success)


def test_the_ess_is_chosen_by_leave_one_trial_out_brier_by_hand():
    from pipeline.adapt import AdaptSettings, select_settings

    # Three configurations, P_sim 0.5, trials (1, 1, 0) at each. Leaving trial j out of its
    # configuration: ess 1 gives (0.5 + k - y_j) / (1 + n - 1): 1.5/3 = 0.5 for a success
    # (Brier 0.25), 2.5/3 for the failure (Brier 0.694444); mean (0.25 + 0.25 + 0.694444) / 3
    # = 0.398148. Off (P_sim alone): 0.25 for every trial. The stronger prior wins.
    s = AdaptSettings(ess_grid=(1.0, None), l2_grid=(None,), cv_loss="abs")
    got = select_settings(_prior(), _counts([[1, 1, 0]] * 3), s)
    assert got["ess"] is None and got["l2"] is None
    assert got["cv"]["ess_leave_one_trial_out_brier"] == {"off": 0.25, "1": pytest.approx(0.398148, abs=1e-6)}
    # The l2 loss, leave one configuration out, abs: |0.5 - 2/3| at each.
    assert got["cv"]["l2_leave_one_configuration_out_abs"] == {"off": pytest.approx(1 / 6, abs=1e-6)}
    # Deviance: -(2 log 0.5 + log 0.5) / 3 = log 2 per trial.
    dev = select_settings(_prior(), _counts([[1, 1, 0]] * 3), AdaptSettings(ess_grid=(1.0, None), l2_grid=(None,)))
    assert dev["cv"]["l2_leave_one_configuration_out_deviance"] == {"off": pytest.approx(np.log(2), abs=1e-6)}


def test_a_robot_far_from_the_simulation_gets_a_weak_prior():
    from pipeline.adapt import AdaptSettings, select_settings

    # Every real trial fails where the simulation says 0.5 (11 a configuration): leaving one
    # out, ess 1 gives (0.5 + 0) / (1 + 10) = 0.045455 (Brier 0.002066), off keeps 0.5 (0.25).
    s = AdaptSettings(ess_grid=(10.0, 1.0, None), l2_grid=(None,))
    got = select_settings(_prior(), _counts([[0] * 11] * 3), s)
    assert got["ess"] == 1.0
    assert got["cv"]["ess_leave_one_trial_out_brier"]["1"] == pytest.approx((0.5 / 11) ** 2, abs=1e-6)
    # ess 10: (5 + 0) / (10 + 10) = 0.25, Brier 0.0625.
    assert got["cv"]["ess_leave_one_trial_out_brier"]["10"] == pytest.approx(0.0625)
    # Fewer configurations with trials than min_cv_points: the defaults, said so.
    few = select_settings(_prior(), _counts([[0] * 11, [], []]), s)
    assert (few["ess"], few["l2"]) == (s.default_ess, s.default_l2) and few["chosen_by"].startswith("default: 1 ")


def test_fixed_settings_are_used_as_given():
    from pipeline.adapt import AdaptSettings, fit_adaptation

    # ess 1, no recalibration: (1 * 0.5 + 2) / (1 + 3) = 0.625 where the trials are (1, 1, 0);
    # the configuration without trials keeps P_sim.
    a = fit_adaptation(_prior(), _counts([[1, 1, 0], [1, 1, 0], []]), AdaptSettings(), fixed=(1.0, None))
    assert a.choice["ess"] == 1.0 and a.choice["l2"] is None and a.choice["chosen_by"] == "given"
    assert a.p_adapted.tolist() == pytest.approx([0.625, 0.625, 0.5])
