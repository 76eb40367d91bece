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


def test_a_prior_of_strength_zero_without_trials_keeps_the_recalibrated_p():
    # ess 0 and n 0: (0 * p + 0) / 0 is undefined; the configuration keeps p_recal.
    p = np.array([0.3, 0.6])
    assert dirichlet(p, np.array([0.0, 2.0]), np.array([0.0, 4.0]), 0.0).tolist() == [0.3, 0.5]
    # ess 0 and one trial (ess + n = 1): the trial alone.
    assert dirichlet(p, np.array([1.0, 0.0]), np.array([1.0, 1.0]), 0.0).tolist() == [1.0, 0.0]


def test_the_deviance_of_a_certain_simulation_is_clipped_to_one_in_a_million():
    from pipeline.adapt import AdaptSettings, Prior, select_settings

    # P_sim 1 and 0 where the trials are (1, 1, 0): the deviance reads P as 1 - 1e-6 and 1e-6.
    prior = Prior(parents=("x",), shape=(3,), p_sim=np.array([1.0, 0.0, 0.5]), logit_sim=np.zeros(3),
                  support=np.full(3, 100), features=np.zeros((3, 0)), feature_names=())
    got = select_settings(prior, _counts([[1, 1, 0]] * 3), AdaptSettings(ess_grid=(None,), l2_grid=(None,)))
    hi, lo = 1 - 1e-6, 1e-6
    dev = [-(2 * np.log(hi) + np.log(1 - hi)) / 3, -(2 * np.log(lo) + np.log(1 - lo)) / 3, np.log(2)]
    assert got["cv"]["l2_leave_one_configuration_out_deviance"] == {"off": pytest.approx(np.mean(dev), abs=1e-6)}


def test_an_unsimulated_configuration_tried_on_the_robot_is_adapted():
    from pipeline.adapt import AdaptSettings, Prior, fit_adaptation

    # Configurations 0 and 1 were never simulated (support 0); 0 has real trials (1, 1, 0).
    prior = Prior(parents=("x",), shape=(3,), p_sim=np.full(3, 0.5), logit_sim=np.zeros(3),
                  support=np.array([0, 0, 100]), features=np.zeros((3, 0)), feature_names=())
    a = fit_adaptation(prior, _counts([[1, 1, 0], [], [1]]), AdaptSettings(), fixed=(1.0, None))
    # (1 * 0.5 + 2) / (1 + 3) = 0.625; untried and unsimulated keeps P_sim; (0.5 + 1) / 2 = 0.75.
    assert a.p_adapted.tolist() == pytest.approx([0.625, 0.5, 0.75])


def test_predict_with_a_parent_left_out_averages_the_adapted_p_over_its_states():
    from pipeline.adapt import AdaptSettings, RealCounts, fit_adaptation, predict_with, prior_of
    from pipeline.causal.model import fit_model
    from pipeline.tasks import load_task
    from tests.factories import sim_rows

    model = fit_model(sim_rows(6000, 3), load_task("cube_stacking"))
    prior = prior_of(model)
    assert prior.parents == ("xOff", "yOff", "dropOff")
    # Trials at three configurations, all failures: the adapted P moves away from P_sim there.
    config = np.repeat([0, 5, prior.q - 1], 4)
    counts = RealCounts(tuple(f"t{i}" for i in range(config.size)), config, np.zeros(config.size, dtype=bool))
    a = fit_adaptation(prior, counts, AdaptSettings(), fixed=(1.0, None))
    states = {p: model.states(p)[0] for p in prior.parents}
    assert predict_with(model, a, states) == pytest.approx(a.p_adapted[0])
    # dropOff left out: sum over its states z of P(z) P_adapted(x1, y1, z) (the parents are
    # independent roots, so P(z | x1, y1) = P(z)).
    pz = np.asarray(model.cpt("dropOff").table, dtype=float)
    nz = len(model.states("dropOff"))
    expected = float(np.dot(pz, a.p_adapted[:nz]))
    got = predict_with(model, a, {"xOff": states["xOff"], "yOff": states["yOff"]})
    assert isinstance(got, float) and got == pytest.approx(expected, abs=1e-12)
    assert got != pytest.approx(float(np.dot(pz, prior.p_sim[:nz])), abs=1e-3)


def test_the_recalibration_is_the_minimum_of_its_objective():
    from pipeline.adapt import fit_recalibration

    # The optimality condition of the penalized binomial likelihood: the gradient
    # X^T (n p - k) + l2 (theta - theta_0) is 0 (theta_0: a = 0, b = 1, w = 0), on 60 random problems.
    rng = np.random.default_rng(0)
    for _ in range(20):
        q, d = 30, int(rng.integers(0, 3))
        X = np.column_stack([np.ones(q), rng.normal(size=q), rng.normal(size=(q, d))])
        n = rng.integers(0, 20, q).astype(float)
        k = np.floor(n * rng.random(q))
        for l2 in (0.3, 3.0, 30.0):
            theta = fit_recalibration(X, k, n, l2)
            theta0 = np.zeros(X.shape[1])
            theta0[1] = 1.0
            p = 1.0 / (1.0 + np.exp(-X @ theta))
            grad = X.T @ (n * p - k) + l2 * (theta - theta0)
            assert np.max(np.abs(grad)) < 1e-7, (q, d, l2)


def test_the_strongest_prior_within_one_standard_error_is_taken_whatever_the_grid_order():
    from pipeline.adapt import AdaptSettings, select_settings

    # Five successes and a failure at each of 3 configurations, P_sim 0.5. Leaving one out,
    # ess 30: a success gives (15 + 4) / 35, Brier (16/35)^2; the failure 20/35, (20/35)^2:
    # mean (5 (16/35)^2 + (20/35)^2) / 6 = 0.228571. ess 3 is best by mean (0.191406), but 30
    # is within one standard error of it: the strongest such prior is chosen, 30, whatever
    # order the grid lists them in.
    for grid in ((1.0, 3.0, 10.0, 30.0), (30.0, 10.0, 3.0, 1.0)):
        got = select_settings(_prior(), _counts([[1] * 5 + [0]] * 3), AdaptSettings(ess_grid=grid, l2_grid=(None,)))
        brier = got["cv"]["ess_leave_one_trial_out_brier"]
        assert brier["30"] == pytest.approx((5 * (16 / 35) ** 2 + (20 / 35) ** 2) / 6, abs=1e-6)
        assert min(brier, key=brier.get) == "3" and got["ess"] == 30.0


def test_the_recalibration_reaches_the_minimum_where_a_full_newton_step_overshoots():
    from pipeline.adapt import fit_recalibration

    # All-or-nothing configurations, a spread-out logit and a weak penalty: the likelihood is
    # nearly flat far out, a full Newton step overshoots and the step must be halved.
    rng = np.random.default_rng(1)
    for _ in range(40):
        q = 6
        X = np.column_stack([np.ones(q), rng.normal(scale=4, size=q)])
        n = rng.integers(1, 200, q).astype(float)
        k = np.where(rng.random(q) < 0.5, n, 0.0)
        for l2 in (0.01, 0.3):
            theta = fit_recalibration(X, k, n, l2)
            p = 1.0 / (1.0 + np.exp(-X @ theta))
            grad = X.T @ (n * p - k) + l2 * (theta - np.array([0.0, 1.0]))
            assert np.max(np.abs(grad)) < 1e-7 * max(1.0, float(np.max(np.abs(theta)))), l2


def test_configurations_with_one_trial_each_are_cross_validated():
    from pipeline.adapt import AdaptSettings, select_settings

    # One trial at each of 3 configurations: 3 held-out configurations, enough (min_cv_points 3).
    got = select_settings(_prior(), _counts([[1], [0], [1]]), AdaptSettings(ess_grid=(1.0, None), l2_grid=(None,)))
    assert got["chosen_by"].startswith("cross-validation")
    # Leaving the only trial out, ess 1 gives the prior 0.5: Brier 0.25 for each, as off.
    assert got["cv"]["ess_leave_one_trial_out_brier"] == {"1": 0.25, "off": 0.25}


def test_the_cv_means_are_reported_to_six_decimals():
    from pipeline.adapt import AdaptSettings, select_settings

    got = select_settings(_prior(), _counts([[1, 1, 0]] * 3), AdaptSettings(ess_grid=(1.0, None), l2_grid=(None,), cv_loss="abs"))
    # (0.25 + 0.25 + 0.694444...) / 3 = 0.3981481...: rounded, not approximated.
    assert got["cv"]["ess_leave_one_trial_out_brier"]["1"] == 0.398148


def test_an_unsimulated_untried_configuration_keeps_p_sim_even_when_recalibrated():
    from pipeline.adapt import AdaptSettings, Prior, fit_adaptation

    # Configuration 0 was never simulated nor tried: it keeps P_sim (0.5); the recalibration
    # (l2 = 3, every trial a failure) moves the others below 0.5.
    prior = Prior(parents=("x",), shape=(3,), p_sim=np.full(3, 0.5), logit_sim=np.zeros(3),
                  support=np.array([0, 100, 100]), features=np.zeros((3, 0)), feature_names=())
    a = fit_adaptation(prior, _counts([[], [0] * 6, [0] * 6]), AdaptSettings(), fixed=(1.0, 3.0))
    assert a.p_adapted[0] == 0.5
    assert a.p_recal[0] < 0.45 and a.p_adapted[1] < 0.45 and a.p_adapted[2] < 0.45
