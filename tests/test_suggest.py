"""suggest: the grid, the score, the pre-filled sheet through ingest, and the closed loop with
the reality-gap profile standing in for the robot (real pybullet)."""

from __future__ import annotations

import csv

import numpy as np
import pandas as pd
import pytest

from pipeline import adapt, suggest
from pipeline.causal.model import CausalModel, fit_model
from pipeline.cli import main
from pipeline.errors import SheetError
from pipeline.ingest import parse_sheet
from pipeline.tasks import load_task, sample_values, trial_rng
from tests.factories import frame, sim_rows

CUBE = load_task("cube_stacking")


@pytest.fixture(scope="module")
def planted(tmp_path_factory):
    root = tmp_path_factory.mktemp("suggest")
    fit_model(sim_rows(6000, 4), CUBE).save(root / "model")
    return root


def test_grid_is_multiples_of_the_step_inside_the_range(planted):
    m = CausalModel.load(planted / "model")
    # xOff ~ U[-3, 3] cm: 1 cm steps give -3..3 cm; dropOff ~ U[0.4, 10] cm: 0.5..10 cm.
    assert suggest.grid_values(m, "xOff", 0.01) == pytest.approx([-0.03, -0.02, -0.01, 0.0, 0.01, 0.02, 0.03])
    d = suggest.grid_values(m, "dropOff", 0.005)
    assert d[0] == pytest.approx(0.005) and d[-1] == pytest.approx(0.1) and len(d) == 20
    # Each candidate's value lies in its interval, nearest the interval's midpoint.
    cands = suggest.candidates(m, {"xOff": 0.005, "yOff": 0.005, "dropOff": 0.005})
    assert len(cands) == 5 * 5 * 7
    for c in cands[:20]:
        for v, x in c.values.items():
            states, off = m.to_states({v: x})
            assert states[v] == c.states[v] and not off
    x3 = next(c for c in cands if c.states["xOff"] == "x3")
    assert x3.values["xOff"] == pytest.approx(0.0)


def test_plan_weights_are_the_parents_marginal(planted):
    m = CausalModel.load(planted / "model")
    w = suggest.plan_weights(m)
    parents, table = m.outcome_cpt()
    assert w.sum() == pytest.approx(1.0)
    # Independent roots: P(c) = product of the parents' own CPTs (C order, last fastest).
    idx = np.unravel_index(37, table.shape)
    want = np.prod([m.cpt(p).table[i] for p, i in zip(parents, idx)])
    assert w[37] == pytest.approx(want)


def test_score_is_the_expected_variance_reduction_greedy(planted):
    m = CausalModel.load(planted / "model")
    steps = {"xOff": 0.005, "yOff": 0.005, "dropOff": 0.005}
    pts = suggest.suggest_points(m, 5, steps, 5, 10.0, 3.0)
    assert len(pts) == 5 and pts["config"].is_unique
    # The first pick's score, recomputed by brute force: the plan-weighted delta-method
    # variance before minus after adding 5 trials there, plus the Dirichlet part (a = 10).
    parents, table = m.outcome_cpt()
    p = table.reshape(-1)
    g = p * (1 - p)
    w = suggest.plan_weights(m)
    X = adapt.prior_of(m).design()
    H = 3.0 * np.eye(X.shape[1])

    def plan_variance(H):
        return float(np.sum(w * g ** 2 * np.einsum("ij,jk,ik->i", X, np.linalg.inv(H), X)))

    r = pts.iloc[0]
    c = int(r["config"])
    after = H + 5 * g[c] * np.outer(X[c], X[c])
    want = plan_variance(H) - plan_variance(after) + w[c] * g[c] * (1 / 11 - 1 / 16)
    assert r["score"] == pytest.approx(want, rel=1e-6)
    # No other candidate scores higher at the first step.
    for cand in suggest.candidates(m, steps)[::7]:
        k = cand.config
        other = plan_variance(H) - plan_variance(H + 5 * g[k] * np.outer(X[k], X[k])) + w[k] * g[k] * (1 / 11 - 1 / 16)
        assert other <= want + 1e-12
    # Greedy: once a point is chosen, the scores that follow are lower.
    assert list(pts["score"]) == sorted(pts["score"], reverse=True)
    # Real trials already at a configuration lower its score: adapt there, then suggest again.
    best = {v: r[f"{v}_interval"] for v in ("xOff", "yOff", "dropOff")}
    rows = frame({"trial_id": [f"t{i}" for i in range(30)], "task": "cube_stacking", "source": "real",
                  "robot": "tiago", "xOff": r["xOff"], "yOff": r["yOff"], "dropOff": r["dropOff"],
                  "onTop": [i % 2 == 0 for i in range(30)]})
    res = adapt.adapt(m, rows, "tiago", adapt.AdaptSettings(), "rows")
    again = suggest.suggest_points(res.model, 5, steps, 5, 10.0, 3.0)
    assert best not in [{v: a[f"{v}_interval"] for v in ("xOff", "yOff", "dropOff")} for _, a in again.iterrows()]


def test_sheet_is_refused_while_outcomes_are_empty_and_accepted_when_filled(planted, tmp_path, capsys):
    sheet = tmp_path / "next.csv"
    assert main(["suggest", str(planted / "model"), "--robot", "tiago", "--budget", "3", "--grid",
                 "xOff=0.01,yOff=0.01,dropOff=0.005", "--start", "2027-01-04T09:00:00Z", "--out", str(sheet)]) == 0
    rows = list(csv.DictReader(sheet.open()))
    assert len(rows) == 15 and {r["robot"] for r in rows} == {"tiago"} and {r["onTop"] for r in rows} == {""}
    assert rows[1]["timestamp"] == "2027-01-04T09:01:30Z"
    # The planned values are on the grid (multiples of 1 cm, of 5 mm).
    for r in rows:
        assert float(r["xOff"]) / 0.01 == pytest.approx(round(float(r["xOff"]) / 0.01), abs=1e-6)
        assert float(r["dropOff"]) / 0.005 == pytest.approx(round(float(r["dropOff"]) / 0.005), abs=1e-6)
    with pytest.raises(SheetError) as e:
        parse_sheet(sheet)
    assert [(ln, col) for ln, col, _ in e.value.problems] == [(i, "onTop") for i in range(2, 17)]
    capsys.readouterr()
    assert main(["ingest", str(sheet), "--out", str(tmp_path / "real")]) == 2
    assert "line 2, column 'onTop'" in capsys.readouterr().err
    # Filled in, the same sheet is accepted.
    table = pd.read_csv(sheet, dtype=str, keep_default_na=False)
    table["onTop"] = ["success" if j % 2 else "failure" for j in range(len(table))]
    table.to_csv(sheet, index=False)
    parsed = parse_sheet(sheet)
    assert len(parsed.trials) == 15
    assert main(["ingest", str(sheet), "--out", str(tmp_path / "real")]) == 0


def test_bad_grid_and_other_robot_refused(planted, tmp_path, capsys):
    out = tmp_path / "s.csv"
    assert main(["suggest", str(planted / "model"), "--robot", "tiago", "--budget", "2", "--grid", "colorUp=1",
                 "--out", str(out)]) == 2
    assert "colorUp" in capsys.readouterr().err and not out.exists()
    assert main(["suggest", str(planted / "model"), "--robot", "tiago", "--budget", "2", "--grid", "xOff=-1",
                 "--out", str(out)]) == 2
    assert main(["suggest", str(planted / "model"), "--robot", "tiago", "--budget", "0", "--out", str(out)]) == 2


# --- the closed loop, real pybullet ---------------------------------------------------------------

STEPS = {"xOff": 0.005, "yOff": 0.005, "dropOff": 0.005}


def _run(sim, point: dict, n: int, seed: int) -> list[bool]:
    out = []
    for i in range(n):
        rng = trial_rng(seed, i)
        values = {**sample_values(CUBE, rng), **point}
        out.append(bool(sim.run_trial(values, rng, record=False).outcome))
    return out


def test_suggested_points_teach_the_model_more_than_random_points(tmp_path):
    from pipeline.sim import Simulator, resolve_profile

    default = Simulator(CUBE, resolve_profile("default", "cube_stacking"))
    robot = Simulator(CUBE, resolve_profile("reality-gap", "cube_stacking"))
    try:
        # The simulation model: 3000 default-profile trials.
        rows = []
        for k in range(3000):
            rng = trial_rng(11, k)
            r = default.run_trial(sample_values(CUBE, rng), rng, record=False)
            rows.append({**r.values, "onTop": bool(r.outcome), "trial_id": f"sim-{k}"})
        model = fit_model(frame(pd.DataFrame(rows).assign(task="cube_stacking", source="sim").to_dict("records")), CUBE)
        model.save(tmp_path / "model")
        cands = suggest.candidates(model, STEPS)
        # A fixed held-out set: 16 grid points drawn the way plans are (uniform over the
        # configurations here), 20 robot trials each.
        held = [cands[i] for i in np.random.default_rng(5).choice(len(cands), 16, replace=False)]
        truth = [np.mean(_run(robot, c.values, 20, 1000 + j)) for j, c in enumerate(held)]

        def trials_at(points: list[dict]) -> list[dict]:
            real = []
            for j, pt in enumerate(points):
                for i, ok in enumerate(_run(robot, pt, 5, 2000 + j)):
                    real.append({"trial_id": f"r{j}-{i}", "point": j, **pt, "onTop": ok})
            return real

        def error(real: list[dict], budget: int) -> float:
            rows = [r for r in real if r["point"] < budget]
            df = frame(pd.DataFrame(rows).drop(columns="point").assign(task="cube_stacking", source="real",
                                                                       robot="gap").to_dict("records"))
            m = adapt.adapt(model, df, "gap", adapt.AdaptSettings(), "loop").model
            return float(np.mean([abs(m.p_goal(c.states) - t) for c, t in zip(held, truth)]))

        budget = 8
        sheet = tmp_path / "next.csv"
        assert main(["suggest", str(tmp_path / "model"), "--robot", "gap", "--budget", str(budget), "--grid",
                     "xOff=0.005,yOff=0.005,dropOff=0.005", "--start", "2027-01-04T09:00:00Z", "--out", str(sheet)]) == 0
        planned = pd.read_csv(sheet).drop_duplicates(["xOff", "yOff", "dropOff"])
        chosen = [dict(r) for r in planned[["xOff", "yOff", "dropOff"]].to_dict("records")]
        assert len(chosen) == budget
        # Greedy: the first b suggested points are what a budget of b would suggest.
        budgets = (2, 4, 8)
        suggested = trials_at(chosen)
        err_suggest = {b: error(suggested, b) for b in budgets}
        rng = np.random.default_rng(7)
        draws = [trials_at([cands[i].values for i in rng.choice(len(cands), budget, replace=False)]) for _ in range(3)]
        err_random = {b: [error(d, b) for d in draws] for b in budgets}
        err_sim = float(np.mean([abs(model.p_goal(c.states) - t) for c, t in zip(held, truth)]))
        print(f"held-out error: simulation only {err_sim:.4f}")
        for b in budgets:
            print(f"budget {b}: suggested {err_suggest[b]:.4f}, random {np.round(err_random[b], 4)} "
                  f"(mean {np.mean(err_random[b]):.4f})")
        assert err_suggest[budget] < np.mean(err_random[budget])
    finally:
        default.close()
        robot.close()
