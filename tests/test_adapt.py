"""adapt: planted-truth recovery, hand-worked numbers, the adapted model's format, bad input,
and the honest scoring in sim2real (no scored trial adapted the model that scored it)."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
import yaml

from pipeline import adapt, adapted, sim2real
from pipeline.causal.model import CausalModel, fit_model
from pipeline.cli import main
import planted
from tests.factories import CM, COLOURS, frame, logit_sim, sim_rows
from tests.factories import expit as _expit
from pipeline.tasks import load_task

CUBE = load_task("cube_stacking")


def p_real(x, y, d):
    """Planted robot: like the simulation at low drops, worse with every cm of height."""
    return _expit(logit_sim(x, y, d) + 1.0 - 0.6 * d / CM)


POINTS = [(x * CM, y * CM, d * CM) for x in (0, 1, 2) for y in (0, 1, 2) for d in (1.0, 3.5, 6.0, 8.5)]


def real_rows(robot: str, seed: int, per_point: int = 5, colour_effect: bool = False) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    rows = []
    k = 0
    for x, y, d in POINTS:
        for _ in range(per_point):
            up = str(rng.choice(COLOURS))
            p = p_real(x, y, d)
            if colour_effect:
                p = 0.97 if up == "Red" else 0.03
            rows.append({"trial_id": f"{robot}-{k:03d}", "robot": robot, "xOff": x, "yOff": y, "dropOff": d,
                         "colorUp": up, "colorDown": "Blue", "onTop": bool(rng.random() < p),
                         "timestamp": f"2026-12-01T09:{k // 60:02d}:{k % 60:02d}Z"})
            k += 1
    df = pd.DataFrame(rows)
    return frame(df.assign(task="cube_stacking", source="real", operator="op").to_dict("records"))


def write_trials(path, df: pd.DataFrame) -> None:
    planted.write_trials(path, df, CUBE)


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    root = tmp_path_factory.mktemp("adapt")
    sim = sim_rows(8000, 1)
    model = fit_model(sim, CUBE)
    assert sorted(model.parents("onTop")) == ["dropOff", "xOff", "yOff"]
    model.save(root / "model")
    tiago = real_rows("tiago", 2)
    write_trials(root / "tiago.parquet", tiago)
    write_trials(root / "both.parquet", pd.concat([sim, tiago, real_rows("ur3", 3)], ignore_index=True))
    return root


# --- hand-worked numbers -----------------------------------------------------------------------


def test_dirichlet_hand_worked():
    # ess 10 around 0.5 plus 5 of 5: (5 + 5) / 15; no trials: the prior; ess None: the prior.
    p = adapt.dirichlet(np.array([0.5, 0.2]), np.array([5.0, 0.0]), np.array([5.0, 0.0]), 10.0)
    assert p == pytest.approx([10 / 15, 0.2])
    assert adapt.dirichlet(np.array([0.3]), np.array([4.0]), np.array([4.0]), None) == pytest.approx([0.3])
    # ess 2 on 0.25 with 1 of 4: (0.5 + 1) / 6.
    assert adapt.dirichlet(np.array([0.25]), np.array([1.0]), np.array([4.0]), 2.0) == pytest.approx([0.25])


def test_recalibration_recovers_planted_coefficients():
    # Many trials per configuration at logit p = 0.4 + 0.7 L - 1.1 f: ML recovers them; a huge
    # penalty keeps the identity (0, 1, 0).
    rng = np.random.default_rng(0)
    L = rng.uniform(-3, 3, 60)
    f = rng.uniform(-1, 1, 60)
    X = np.column_stack([np.ones(60), L, f])
    n = np.full(60, 1e5)
    k = n * _expit(X @ np.array([0.4, 0.7, -1.1]))
    theta = adapt.fit_recalibration(X, k, n, l2=1e-6)
    assert theta == pytest.approx([0.4, 0.7, -1.1], abs=1e-3)
    assert adapt.fit_recalibration(X, k, n, l2=1e12) == pytest.approx([0.0, 1.0, 0.0], abs=1e-4)
    # Configurations without trials do not count.
    k2, n2 = k.copy(), n.copy()
    k2[:10], n2[:10] = 0.0, 0.0
    assert adapt.fit_recalibration(X, k2, n2, l2=1e-6) == pytest.approx([0.4, 0.7, -1.1], abs=1e-3)


def test_one_standard_error_rule_prefers_the_stronger_prior():
    strong, mid, weak = np.array([0.22, 0.22]), np.array([0.21, 0.21]), np.array([0.15, 0.25])
    # best mean 0.20 (weak), se of its losses 0.05: 0.22 <= 0.25, the strongest wins.
    pick, means = adapt._one_se([30.0, 3.0, 0.3], [strong, mid, weak])
    assert pick == 30.0 and means["30"] == pytest.approx(0.22)
    # The best is clearly better (no spread, se 0): it wins.
    pick, _ = adapt._one_se([None, 1.0], [np.array([0.3, 0.3]), np.array([0.2, 0.2])])
    assert pick == 1.0
    # Exactly one se worse still counts as within.
    pick, _ = adapt._one_se([None, 1.0], [np.array([0.25, 0.25]), np.array([0.15, 0.25])])
    assert pick is None
    # The standard error is of the paired differences: better on every held-out unit wins,
    # although the losses themselves spread widely.
    pick, _ = adapt._one_se([None, 1.0], [np.array([0.5, 0.3]), np.array([0.45, 0.25])])
    assert pick == 1.0


def test_features_scale_the_trained_range_to_plus_minus_one(case):
    model = CausalModel.load(case / "model")
    pr = adapt.prior_of(model)
    assert pr.feature_names == tuple(model.parents("onTop"))
    assert pr.features.min() > -1.0 and pr.features.max() < 1.0
    # The first and last interval midpoints are symmetric for xOff (sampling range +-3 cm).
    j = pr.feature_names.index("xOff")
    assert pr.features[:, j].min() == pytest.approx(-pr.features[:, j].max(), abs=0.05)
    # logit P_sim from the simulation's counts with half a success added.
    c = int(np.argmax(pr.support))
    k = pr.p_sim[c] * pr.support[c]
    assert pr.logit_sim[c] == pytest.approx(np.log((k + 0.5) / (pr.support[c] - k + 0.5)))


# --- planted truth ------------------------------------------------------------------------------


def box_truth(model, states: dict) -> float:
    """The planted robot's P averaged uniformly over a configuration's intervals."""
    rng = np.random.default_rng(0)
    draws = {v: rng.uniform(*model.intervals[v].bounds(model.states(v).index(s)), 4000) for v, s in states.items()}
    return float(np.mean(p_real(draws["xOff"], draws["yOff"], draws["dropOff"])))


def test_adaptation_recovers_the_planted_robot(case):
    model = CausalModel.load(case / "model")
    real = pd.read_parquet(case / "tiago.parquet")
    res = adapt.adapt(model, real, "tiago", adapt.AdaptSettings(), "tiago.parquet", "model")
    m = res.model
    # The robot is worse with height: the recalibration's dropOff term is negative.
    assert res.report["recalibration"]["dropOff"] < -0.1
    # Over the configurations of the real points the adapted P is much closer to the planted
    # robot (its P averaged over the configuration's box) than the simulation's.
    err_sim, err_adapted = [], []
    for x, y, d in POINTS:
        states, _ = model.to_states({"xOff": x, "yOff": y, "dropOff": d})
        truth = box_truth(model, states)
        err_sim.append(abs(model.p_goal(states) - truth))
        err_adapted.append(abs(m.p_goal(states) - truth))
    assert np.mean(err_adapted) < 0.75 * np.mean(err_sim)
    # It carries to configurations without real trials (negative offsets were never run).
    gain = []
    for x, y, d in [(-0.02, -0.01, d * CM) for d in (2.0, 5.0, 8.0)]:
        states, _ = model.to_states({"xOff": x, "yOff": y, "dropOff": d})
        truth = box_truth(model, states)
        gain.append(abs(model.p_goal(states) - truth) - abs(m.p_goal(states) - truth))
    assert np.mean(gain) > 0.01


def test_adapted_model_has_the_learned_format_and_loads(case, tmp_path, capsys):
    out = tmp_path / "cube_stacking@tiago"
    assert main(["adapt", str(case / "model"), str(case / "tiago.parquet"), "--robot", "tiago", "--out", str(out)]) == 0
    sim_files = {p.name for p in (case / "model").iterdir()}
    assert sim_files <= {p.name for p in out.iterdir()}
    meta = json.loads((out / "model.json").read_text())
    real = pd.read_parquet(case / "tiago.parquet")
    assert meta["adapted_from"] == str(case / "model") and meta["robot"] == "tiago"
    assert meta["trial_ids"] == real["trial_id"].tolist()
    assert meta["adaptation"]["chosen_by"].startswith("cross-validation")
    m = CausalModel.load(out)
    sim = CausalModel.load(case / "model")
    assert m.adaptation["robot"] == "tiago" and m.edges == sim.edges
    # Only the outcome's CPT changed; its support counts the real trials too.
    for v in m.nodes:
        if v != "onTop":
            assert np.array_equal(m.cpt(v).table, sim.cpt(v).table)
    assert int(m.cpt("onTop").support.sum()) == int(sim.cpt("onTop").support.sum()) + len(real)
    # P at a point is the adaptation's, as written in model.json.
    row = meta["adaptation"]["configurations"][0]
    assert m.p_goal(row["config"]) == pytest.approx(row["p_adapted"], abs=1e-6)
    assert abs(m.p_goal(row["config"]) - sim.p_goal(row["config"])) > 0 or row["p_adapted"] == row["p_sim"]
    # explain and predict take it unchanged.
    capsys.readouterr()
    assert main(["explain", str(out), "xOff=0.02", "yOff=0", "dropOff=0.02"]) == 0
    assert "P(success) now" in capsys.readouterr().out
    assert main(["predict", str(out), "xOff=0.0", "yOff=0", "dropOff=0.01"]) == 0


# --- bad input ------------------------------------------------------------------------------------


def test_other_robot_refused_naming_rows(case, tmp_path, capsys):
    out = tmp_path / "x"
    assert main(["adapt", str(case / "model"), str(case / "both.parquet"), "--robot", "tiago", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    # Rows count over the whole table (8000 sim rows, 180 of tiago, then ur3's).
    assert "180 real trial(s) of robot(s) ['ur3']" in err and "row 8181 (ur3-000)" in err
    assert not out.exists()


def test_other_task_refused_naming_rows(case):
    model = CausalModel.load(case / "model")
    real = pd.read_parquet(case / "tiago.parquet")
    real.loc[3, "task"] = "sphere_dropping"
    with pytest.raises(adapt.TableError, match=r"1 real trial\(s\) of task \['sphere_dropping'\].*row 4 \(tiago-003\)"):
        adapt.adapt(model, real, "tiago", adapt.AdaptSettings(), "sheet")


def test_too_few_trials_refused_with_the_count(case):
    model = CausalModel.load(case / "model")
    real = pd.read_parquet(case / "tiago.parquet").head(9)
    with pytest.raises(adapt.TableError, match=r"9 real trial\(s\) of 'tiago'.*at least 10"):
        adapt.adapt(model, real, "tiago", adapt.AdaptSettings(min_trials=10), "sheet")
    # Exactly the minimum is enough.
    adapt.adapt(model, real.head(9), "tiago", adapt.AdaptSettings(min_trials=9), "sheet")


def test_adapting_an_adapted_model_refused(case, tmp_path, capsys):
    out = tmp_path / "a"
    assert main(["adapt", str(case / "model"), str(case / "tiago.parquet"), "--robot", "tiago", "--out", str(out)]) == 0
    capsys.readouterr()
    assert main(["adapt", str(out), str(case / "tiago.parquet"), "--robot", "tiago", "--out", str(tmp_path / "b")]) == 2
    assert "already adapted" in capsys.readouterr().err
    with pytest.raises(adapt.ModelError, match="already adapted"):
        adapt.adapt(CausalModel.load(out), pd.read_parquet(case / "tiago.parquet"), "tiago", adapt.AdaptSettings(), "x")


def test_rows_outside_the_trained_range_are_listed(case):
    model = CausalModel.load(case / "model")
    real = pd.read_parquet(case / "tiago.parquet")
    real.loc[7, "xOff"] = 0.034  # beyond the +-3 cm sampling range
    res = adapt.adapt(model, real, "tiago", adapt.AdaptSettings(), "sheet")
    listed = res.model.adaptation["adaptation"]["outside_trained_range"]
    assert listed == [{"trial_id": "tiago-007", "variables": ["xOff"]}]
    assert any("tiago-007 (xOff)" in w for w in res.warnings)
    # Used in the end interval, not dropped.
    assert "tiago-007" in res.model.adaptation["trial_ids"]


def test_structure_warning_for_an_arc_the_real_data_contradicts(case):
    model = CausalModel.load(case / "model")
    real = real_rows("tiago", 5, colour_effect=True)
    res = adapt.adapt(model, real, "tiago", adapt.AdaptSettings(), "sheet")
    tests = {t["arc"]: t for t in res.model.adaptation["adaptation"]["structure_tests"]}
    assert tests["colorUp -> onTop"]["p_value"] < 1e-6 and not tests["colorUp -> onTop"]["in_model"]
    assert any("contradict the absence of colorUp -> onTop" in w for w in res.warnings)
    # The structure is not changed.
    assert res.model.edges == model.edges
    # With the planted robot (colours without effect) the test is far from that.
    plain = adapt.adapt(model, pd.read_parquet(case / "tiago.parquet"), "tiago", adapt.AdaptSettings(), "sheet")
    tests = {t["arc"]: t for t in plain.model.adaptation["adaptation"]["structure_tests"]}
    assert tests["colorUp -> onTop"]["p_value"] > 1e-3
    # The arcs the planted robot has are shown by its trials (no warning about them).
    assert tests["dropOff -> onTop"]["in_model"] and tests["dropOff -> onTop"]["p_value"] < 0.05
    assert not any("dropOff -> onTop" in w for w in plain.warnings)


# --- honest scoring in sim2real -------------------------------------------------------------------


@pytest.fixture(scope="module")
def scores(case):
    return _scores(case)


def _scores(case, curve_repeats=2):
    model = CausalModel.load(case / "model")
    trials = pd.read_parquet(case / "both.parquet")
    pv = ["xOff", "yOff", "dropOff"]
    res = sim2real.evaluate_task(model, trials, pv, 0, 200, 0.95, "none")
    return model, trials, res, adapted.evaluate_adapted(model, trials, res.points, pv, adapt.AdaptSettings(), 0, 200,
                                                         0.95, 3, curve_repeats)


def test_no_scored_trial_adapted_the_model_that_scored_it(scores):
    model, trials, res, sc = scores
    real = trials[trials["source"] == "real"]
    by_robot = {r: set(g["trial_id"]) for r, g in real.groupby("robot")}
    schemes = {f.scheme for f in sc.folds}
    assert schemes == {"leave_one_point_out", "split_by_iteration", "learning_curve"}
    for f in sc.folds:
        used, scored = set(f.adapt_trial_ids), set(f.scored_trial_ids)
        assert used and scored
        assert not used & scored, f"{f.scheme} {f.held_out}: scored trials used to adapt"
    lopo = [f for f in sc.folds if f.scheme == "leave_one_point_out"]
    assert len(lopo) == 2 * len(POINTS)
    for f in lopo:
        robot = next(r for r, ids in by_robot.items() if set(f.scored_trial_ids) <= ids)
        # Every other trial of the robot adapted it, and the held-out point's trials did not.
        assert set(f.adapt_trial_ids) | set(f.scored_trial_ids) == by_robot[robot]
        assert len(f.scored_trial_ids) == 5
    split = [f for f in sc.folds if f.scheme == "split_by_iteration"]
    assert len(split) == 2
    for f in split:
        # The first 3 trials of each point (by timestamp) adapt: trial numbers 0-2 of each 5.
        assert sorted(int(t.split("-")[1]) % 5 for t in f.adapt_trial_ids) == sorted([0, 1, 2] * len(POINTS))


def test_adapted_scores_beat_simulation_on_the_planted_robot(scores):
    model, trials, res, sc = scores
    for robot in ("tiago", "ur3"):
        lo = sc.summary[robot]["leave_one_point_out"]
        assert lo["sim_only"] == pytest.approx(res.summary["accuracy"][robot]["value"], abs=1e-6)
        assert lo["value"] > lo["sim_only"] + 0.02
        assert lo["ci_low"] <= lo["value"] <= lo["ci_high"]
        assert lo["points"] == len(POINTS) and lo["trials"] == 5 * len(POINTS)
        sp = sc.summary[robot]["split_by_iteration"]
        assert sp["trials"] == 2 * len(POINTS)
        assert sp["value"] > sp["sim_only"]["value"]
    # The LOPO P of a point is the one a model adapted without that point predicts.
    pt = res.points[res.points["robot"] == "tiago"].iloc[0]
    rows = adapted.real_rows_with_points(trials, model.spec, ["xOff", "yOff", "dropOff"])
    rows = rows[(rows["robot"] == "tiago") & (rows["point"] != pt["point"])]
    fit = adapt.fit_adaptation(adapt.prior_of(model), adapt.real_counts(model, rows), adapt.AdaptSettings())
    want = adapt.predict_with(model, fit, {v: pt[f"{v}_interval"] for v in ("xOff", "yOff", "dropOff")})
    got = sc.lopo[(sc.lopo["robot"] == "tiago") & (sc.lopo["point"] == pt["point"])]["p_adapted"].iloc[0]
    assert got == pytest.approx(want)


def test_learning_curve_sizes_and_rows(scores):
    assert adapted.curve_sizes(36) == [1, 2, 4, 8, 16, 32, 35]
    assert adapted.curve_sizes(3) == [1, 2]
    assert adapted.curve_sizes(9) == [1, 2, 4, 8]
    _, _, _, sc = scores
    c = sc.curve
    assert sorted(set(c["points_adapted"])) == [1, 2, 4, 8, 16, 32, 35]
    assert (c.groupby(["robot", "points_adapted"]).size() == 2).all()
    assert ((c["held_out_points"] + c["points_adapted"]) == len(POINTS)).all()
    # With many points adapted the held-out accuracy beats the simulation's on the same points.
    big = c[c["points_adapted"] >= 16]
    assert big["accuracy_adapted"].mean() > big["accuracy_sim"].mean()


def test_sim2real_cli_writes_adapted_figures_curve_and_plot(case, tmp_path):
    params = {"sim2real": {"resamples": 200, "seed": 1, "sim_reference": "none", "curve_repeats": 1},
              "adapt": {"min_trials": 5}}
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params))
    assert main(["sim2real", "--params", str(tmp_path / "params.yaml"), str(case / "model"), str(case / "both.parquet"),
                 "--out", str(tmp_path / "m"), "--plots", str(tmp_path / "p")]) == 0
    metrics = json.loads((tmp_path / "m" / "sim2real.json").read_text())
    ad = metrics["tasks"]["cube_stacking"]["adapted"]
    assert set(ad) == {"tiago", "ur3"}
    assert {"leave_one_point_out", "split_by_iteration", "learning_curve"} <= set(ad["tiago"])
    curve = pd.read_csv(tmp_path / "m" / "adapt_curve_cube_stacking.csv")
    assert list(curve.columns) == adapted.CURVE_COLUMNS and len(curve) == 2 * 7
    table = pd.read_csv(tmp_path / "m" / "sim2real_cube_stacking.csv")
    # The CSV's adapted P averaged into the figure gives the metrics' value.
    t = table[table["robot"] == "tiago"]
    assert 1 - (t["p_adapted_lopo"] - t["p_real"]).abs().mean() == pytest.approx(ad["tiago"]["leave_one_point_out"]["value"], abs=1e-5)
    png = (tmp_path / "p" / "adapt_curve_cube_stacking.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000


def test_sim2real_flags_an_adapted_model_scored_in_sample(case, tmp_path):
    out = tmp_path / "a"
    assert main(["adapt", str(case / "model"), str(case / "tiago.parquet"), "--robot", "tiago", "--out", str(out)]) == 0
    (tmp_path / "params.yaml").write_text(yaml.safe_dump({"sim2real": {"resamples": 200, "sim_reference": "none"}}))
    assert main(["sim2real", "--params", str(tmp_path / "params.yaml"), str(out), str(case / "both.parquet"),
                 "--out", str(tmp_path / "m")]) == 0
    task = json.loads((tmp_path / "m" / "sim2real.json").read_text())["tasks"]["cube_stacking"]
    assert task["accuracy"]["tiago"]["in_sample_trials"] == 180
    assert "adapted" not in task
    assert any("in-sample" in w for w in task["warnings"])
