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
    # Bounded on both sides: an interval too wide (one trial resampled per point instead of
    # n) covers in every repetition.
    assert 0.85 <= covered / reps <= 0.98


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


# --- the CLI on a small real fitted model --------------------------------------------------------

import yaml  # noqa: E402

import planted  # noqa: E402
from pipeline.cli import main  # noqa: E402
from pipeline.causal.model import CausalModel, fit_model  # noqa: E402
from tests.factories import frame as cube_frame  # noqa: E402 - a trial table with every base column

COLOURS = ["Red", "Blue", "Green", "Orange"]


def p_planted(x, y, d):
    """Planted truth: success near the centre, falling with the drop height; else 5 %."""
    return np.where((np.abs(x) < 0.012) & (np.abs(y) < 0.012), 0.95 - 6 * d, 0.05)


def sim_rows(n: int, seed: int) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    x, y = rng.uniform(-0.03, 0.03, n), rng.uniform(-0.03, 0.03, n)
    d = rng.uniform(0.004, 0.1, n)
    return cube_frame({
        "trial_id": [f"sim-{i}" for i in range(n)], "task": "cube_stacking", "source": "sim",
        "xOff": x, "yOff": y, "dropOff": d, "colorUp": rng.choice(COLOURS, n), "colorDown": rng.choice(COLOURS, n),
        "onTop": rng.random(n) < p_planted(x, y, d),
    })


def real_rows(seed: int) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    rows = []
    for robot in ("tiago", "ur3"):
        for x in (0.0, 0.01, 0.02):
            for y in (0.0, 0.01, 0.02):
                for d in (0.005, 0.05):
                    for _ in range(3):
                        rows.append((robot, x, y, d, bool(rng.random() < p_planted(x, y, d))))
    rows.append(("ur3", 0.05, 0.0, 0.005, False))  # outside the trained xOff range, one trial
    df = pd.DataFrame(rows, columns=["robot", "xOff", "yOff", "dropOff", "onTop"])
    df["trial_id"] = [f"real-{i}" for i in range(len(df))]
    return cube_frame(df.assign(task="cube_stacking", source="real", operator="op", colorUp="Red", colorDown="Blue").to_dict("records"))


def write_trials(path, df: pd.DataFrame) -> None:
    planted.write_trials(path, df, CUBE)


@pytest.fixture(scope="module")
def cube_case(tmp_path_factory):
    root = tmp_path_factory.mktemp("s2r")
    sim = sim_rows(6000, 1)
    model = fit_model(sim, CUBE)
    assert sorted(model.parents("onTop")) == ["dropOff", "xOff", "yOff"]  # planted structure
    model.save(root / "model")
    write_trials(root / "trials.parquet", pd.concat([sim, real_rows(5)], ignore_index=True))
    write_trials(root / "sim_only.parquet", sim)
    params = {"sim2real": {"resamples": 300, "seed": 3, "sim_trials_per_point": 2}}
    (root / "params.yaml").write_text(yaml.safe_dump(params))
    (root / "table.yaml").write_text(yaml.safe_dump({"sim2real": {**params["sim2real"], "sim_reference": "table"}}))
    return root


def run_cli(root, *extra, params="params.yaml", out="metrics"):
    return main(["sim2real", "--params", str(root / params), str(root / "model"), str(root / "trials.parquet"),
                 "--out", str(root / out), *extra])


def test_cli_end_to_end(cube_case, capsys):
    root = cube_case
    assert run_cli(root, "--plots", str(root / "plots")) == 0
    metrics = json.loads((root / "metrics" / "sim2real.json").read_text())
    assert metrics["definition"]["sim2real_accuracy"] == "1 - mean over points |P_model - P_real|"
    task = metrics["tasks"]["cube_stacking"]
    table = pd.read_csv(root / "metrics" / "sim2real_cube_stacking.csv", keep_default_na=False)
    assert len(table) == 18 + 19
    model = CausalModel.load(root / "model")
    # P_model is the model's P(goal) at the point's intervals; the figure is recomputed by hand.
    for r in table.itertuples():
        states, _ = model.to_states({"xOff": r.xOff, "yOff": r.yOff, "dropOff": r.dropOff})
        assert r.p_model == pytest.approx(model.p_goal(states), rel=1e-5)
        assert r.p_real == pytest.approx(r.successes / r.trials)
    for robot in ("tiago", "ur3"):
        mine = table[table["robot"] == robot]
        fig = task["accuracy"][robot]
        assert fig["value"] == pytest.approx(1 - np.mean(np.abs(mine["p_model"] - mine["p_real"])), abs=1e-5)
        assert fig["ci_low"] <= fig["value"] + 1e-9 and fig["ci_low"] < fig["ci_high"]
    a = table[table["robot"] == "tiago"].set_index("point")["p_real"]
    b = table[table["robot"] == "ur3"].set_index("point")["p_real"]
    shared = a.index.intersection(b.index)
    assert len(shared) == 18
    assert task["correspondence"]["tiago-ur3"]["value"] == pytest.approx(1 - np.mean(np.abs(a[shared] - b[shared])), abs=1e-5)
    # The outside point is computed and flagged; its single trial is warned about.
    off = table[table["outside"] != ""]
    assert list(off["outside"]) == ["xOff"] and "single trial" in off["note"].iloc[0]
    assert task["accuracy"]["ur3"]["outside_points"] == 1
    assert any("single trial" in w for w in task["warnings"])
    # The re-simulated reference: pybullet trials at every point.
    assert task["reference"] == "resimulate"
    assert (table["sim_trials"] + table["sim_discarded"] == 2).all()
    # model_vs_sim: 1 - mean over the points |P_model - P_sim|, P_sim = the fresh trials' rate.
    ref = table.drop_duplicates("point")
    ref = ref[ref["sim_trials"] > 0]
    assert len(ref) == 19
    p_sim = ref["sim_successes"] / ref["sim_trials"]
    assert task["model_vs_sim"]["value"] == pytest.approx(1 - np.mean(np.abs(ref["p_model"] - p_sim)), abs=1e-5)
    pngs = sorted(p.name for p in (root / "plots").iterdir())
    assert pngs == ["adapt_curve_cube_stacking.png", "cpt_cube_stacking.png", "dag_cube_stacking.png", "sim2real_cube_stacking_tiago.png",
                    "sim2real_cube_stacking_ur3.png"]
    for p in pngs:
        assert (root / "plots" / p).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "sim2real accuracy" in capsys.readouterr().out


def test_cli_deterministic(cube_case):
    assert run_cli(cube_case, out="again") == 0
    assert run_cli(cube_case, out="again2") == 0
    for name in ("sim2real.json", "sim2real_cube_stacking.csv"):
        assert (cube_case / "again" / name).read_bytes() == (cube_case / "again2" / name).read_bytes()


def test_cli_the_same_whatever_the_workers(cube_case, capsys):
    # Two jobs (the pair twice): in one process, and on two worker processes (spawned).
    pair = [str(cube_case / "model"), str(cube_case / "trials.parquet")]
    outs = []
    for w in (1, 2):
        out = cube_case / f"workers{w}"
        assert main(["sim2real", "--params", str(cube_case / "params.yaml"), *pair, *pair, "--out", str(out),
                     "--workers", str(w)]) == 0
        outs.append({name: (out / name).read_bytes() for name in ("sim2real.json", "sim2real_cube_stacking.csv")})
        printed = capsys.readouterr().out
        assert printed.count("cube_stacking tiago: sim2real accuracy") == 2
    assert outs[0] == outs[1]


def test_cli_table_reference_equals_model_in_sample(cube_case):
    # With every parent given, the MLE model's P is the frequency of the table's simulated
    # trials in those intervals: the in-sample reference agrees exactly.
    assert run_cli(cube_case, params="table.yaml", out="table") == 0
    task = json.loads((cube_case / "table" / "sim2real.json").read_text())["tasks"]["cube_stacking"]
    assert task["reference"] == "table"
    assert task["model_vs_sim"]["value"] == pytest.approx(1.0)


def test_cli_no_real_trials_skips(cube_case, capsys):
    root = cube_case
    code = main(["sim2real", str(root / "model"), str(root / "sim_only.parquet"), "--out", str(root / "none")])
    assert code == 0
    assert "no real trials" in capsys.readouterr().out
    metrics = json.loads((root / "none" / "sim2real.json").read_text())
    assert "skipped" in metrics["tasks"]["cube_stacking"]
    assert not (root / "none" / "sim2real_cube_stacking.csv").exists()


def test_cli_bad_input(cube_case, tmp_path, capsys):
    root = cube_case
    other = real_rows(1).assign(task="sphere_dropping")
    write_trials(tmp_path / "other.parquet", other)
    code = main(["sim2real", str(root / "model"), str(tmp_path / "other.parquet"), "--out", str(tmp_path / "m")])
    assert code == 2
    assert "sphere_dropping" in capsys.readouterr().err
    assert not (tmp_path / "m").exists()
    assert main(["sim2real", str(root / "model"), "--out", str(tmp_path / "m")]) == 2
    assert main(["sim2real", str(root / "model"), str(tmp_path / "missing.parquet"), "--out", str(tmp_path / "m")]) == 2
    assert "not found" in capsys.readouterr().err


def test_bootstrap_covers_expected_figure_at_five_trials():
    # The paper's design: 5 trials a point, a model close to the truth. The figure's expected
    # value for this design (exact, by summing the binomial) must be covered most of the time;
    # a percentile interval covered it in ~10 % of repetitions here.
    from scipy.stats import binom

    p_true = np.linspace(0.05, 0.95, 36)
    p_model = np.clip(p_true + np.where(np.arange(36) % 2, 0.05, -0.05), 0, 1)
    k = np.arange(6)
    expected = 1 - np.mean([np.sum(binom.pmf(k, 5, p) * np.abs(m - k / 5)) for p, m in zip(p_true, p_model)])
    rng = np.random.default_rng(2)
    n = np.full(36, 5)
    reps = 200
    covered = 0
    for r in range(reps):
        fig = sim2real.bootstrap_agreement(np.random.default_rng(r), p_model, (rng.binomial(n, p_true), n), 300)
        covered += fig.low <= expected <= fig.high
        # (low <= value <= high holds by construction; a spread of zero would not be strict.)
        assert fig.low < fig.value < fig.high
    assert 0.85 <= covered / reps <= 0.98


# --- the sphere task: measured variables, impossible points, real re-simulation ----------------


@pytest.fixture(scope="module")
def sphere_model():
    from pipeline.causal.params import LearnParams
    from pipeline.tasks.sphere_dropping import scene as scene

    spec = load_task("sphere_dropping")
    rng = np.random.default_rng(0)
    n = 8000
    kind = rng.choice(["Glass", "Plate", "Bowl"], n)
    s = rng.uniform(0.4, 1.0, n)
    size = s * np.vectorize(scene.BASE_SIZE.get)(kind)
    df = pd.DataFrame({
        "source": "sim", "xOff": rng.uniform(-0.06, 0.06, n), "yOff": rng.uniform(-0.06, 0.06, n),
        "contType": kind, "contSize": size, "contHeight": s * np.vectorize(scene.BASE_HEIGHT.get)(kind),
        "contCurvature": np.vectorize({"Glass": "None", "Plate": "Low", "Bowl": "High"}.get)(kind),
        "contColor": rng.choice(COLOURS, n),
    })
    df["inCont"] = rng.random(n) < np.where(np.hypot(df["xOff"], df["yOff"]) < size / 2 - 0.03, 0.9, 0.05)
    orient = [["contType", "contHeight"], ["contType", "contSize"], ["contType", "contCurvature"], ["contSize", "contHeight"]]
    return fit_model(df, spec, LearnParams(orient=orient)), scene


def sphere_real(scene) -> pd.DataFrame:
    rows = []
    for x in (0.0, 0.03):
        for ok in (True, False):
            rows.append({"xOff": x, "yOff": 0.0, "contType": "Bowl", "contSize": 0.7 * scene.BASE_SIZE["Bowl"],
                         "contHeight": 0.7 * scene.BASE_HEIGHT["Bowl"], "inCont": ok})
    # A plate 14 cm high: a combination the simulation never produced.
    rows.append({"xOff": 0.0, "yOff": 0.0, "contType": "Plate", "contSize": 0.2, "contHeight": 0.14, "inCont": False})
    return pd.DataFrame(rows).assign(source="real", robot="tiago", task="sphere_dropping", contColor="Red")


def test_measured_knobs_invert_the_scene(sphere_model):
    _, scene = sphere_model
    spec = load_task("sphere_dropping")
    fixed = {"contType": "Bowl", "contSize": 0.7 * scene.BASE_SIZE["Bowl"], "contHeight": 0.1}
    assert sim2real.measured_knobs(spec, scene, fixed) == {"scalingFactor": pytest.approx(0.7)}
    assert sim2real.measured_knobs(spec, scene, {**fixed, "scalingFactor": 0.5}) == {}


def test_sphere_points_resimulated_and_impossible_point(sphere_model):
    from pipeline.sim.physics import resolve_profile
    from pipeline.sim.simulator import Simulator

    model, scene = sphere_model
    spec = model.spec
    with Simulator(spec, resolve_profile("default", spec.name)) as sim:
        def run_trial(values, rng):
            r = sim.run_trial(values, rng, record=False)
            return r.values, r.outcome

        res = sim2real.evaluate_task(model, sphere_real(scene), ["contType", "contSize", "contHeight", "xOff", "yOff"],
                                     seed=1, resamples=200, reference="resimulate", run_trial=run_trial,
                                     sim_trials_per_point=2, scene_module=scene)
    pts = res.points.set_index("point")
    bowl = pts[pts["contType"] == "Bowl"]
    assert list(bowl["trials"]) == [2, 2] and list(bowl["p_real"]) == [0.5, 0.5]
    assert (bowl["query"] == "evidence").all()
    # The bowl's scalingFactor comes from its contSize, so every fresh trial is at the point.
    assert (bowl["sim_discarded"] == 0).all() and (bowl["sim_trials"] == 2).all()
    plate = pts[pts["contType"] == "Plate"].iloc[0]
    assert plate["query"] == "do" and "probability 0" in plate["note"]
    # Read as do(every point variable): the outcome's CPT entry at the point's parent intervals.
    parents, cpt = model.outcome_cpt()
    entry = cpt[tuple(model.states(v).index(plate[f"{v}_interval"]) for v in parents)]
    assert plate["p_model"] == pytest.approx(float(entry), abs=1e-12)
    do = {v: plate[f"{v}_interval"] for v in ["contType", "contSize", "contHeight", "xOff", "yOff"]}
    assert plate["p_model"] == pytest.approx(model.p_goal({}, do=do), abs=1e-12)
    # In the CPT figure that combination is a cell without data.
    grid = sim2real.cpt_grid(model, "xOff", "yOff", {"contSize": plate["contSize_interval"], "contType": "Plate",
                                                     "contHeight": plate["contHeight_interval"]})
    assert np.isnan(grid).all()
