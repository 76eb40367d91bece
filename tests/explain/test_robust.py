"""Robust promises (pipeline/explain/robust.py) on planted cube tables with two physics
variants, and the held-out figures (pipeline/heldout.py) on hand-worked episodes.

Planted rule (tests/planted.py cube_frame): P(onTop) = 0.97 - 0.22 |xi - 2| - 0.22 |yi - 2|
- 0.05 zi. Variant "b" is the same, except that in the centre cell at the lowest drop
(xi = yi = 2, zi = 0) a quarter of its successes are turned into failures: pooled, that cell
still reads about 0.85; variant b alone about 0.73.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.advise import Advisor
from pipeline.explain.robust import (
    RobustModel, RobustSettings, beta_quantile, load_robust, lower_bounds, robust, variant_counts,
)
from pipeline.heldout import Scored, bin_of, episode_promise, heldout_metrics, reliability
from pipeline.tasks import load_task
from tests.planted import cube_frame

CUBE = load_task("cube_stacking")
CENTRE = {"xOff": 0.0, "yOff": 0.0, "dropOff": 0.01, "colorUp": "Red", "colorDown": "Blue"}
CELL = ("x3", "y3", "z1")


@pytest.fixture(scope="module")
def table():
    df = cube_frame(30000, seed=7)
    rng = np.random.default_rng(3)
    df["physics_variant"] = np.where(rng.uniform(size=len(df)) < 0.5, "a", "b")
    xi = np.floor((df["xOff"] + 0.03) / 0.012).astype(int)
    yi = np.floor((df["yOff"] + 0.03) / 0.012).astype(int)
    zi = np.floor((df["dropOff"] - 0.004) / (0.096 / 7)).astype(int)
    centre = (xi == 2) & (yi == 2) & (zi == 0) & (df["physics_variant"] == "b")
    flip = centre & df["onTop"] & (rng.uniform(size=len(df)) < 0.25)
    df.loc[flip, "onTop"] = False
    return df


@pytest.fixture(scope="module")
def fitted(table):
    from pipeline.causal.model import fit_model
    from pipeline.causal.params import LearnParams

    p = LearnParams(labels={"dropOff": "z"}, cv={"folds": 0})
    m = fit_model(table, CUBE, p)
    return m, variant_counts(table, m, p)


def centre_counts(table, m, variant=None):
    rows = table if variant is None else table[table["physics_variant"] == variant]
    st = [m.to_states({"xOff": x, "yOff": y, "dropOff": z})[0] for x, y, z in
          zip(rows["xOff"], rows["yOff"], rows["dropOff"])]
    hit = np.array([(s["xOff"], s["yOff"], s["dropOff"]) == CELL for s in st])
    return int(rows["onTop"][hit].sum()), int(hit.sum())


def test_beta_quantile_is_the_quantile():
    # The integral of the Beta(s + 1/2, n - s + 1/2) density up to the bound is q.
    for s, n, q in [(20, 20, 0.1), (15, 20, 0.1), (3, 40, 0.25)]:
        b = float(beta_quantile(np.array(s), np.array(n), q))
        x = np.linspace(1e-9, b, 200001)
        dens = x ** (s - 0.5) * (1 - x) ** (n - s - 0.5)
        full = np.linspace(1e-9, 1 - 1e-9, 2000001)
        tot = np.trapezoid(full ** (s - 0.5) * (1 - full) ** (n - s - 0.5), full)
        assert np.trapezoid(dens, x) / tot == pytest.approx(q, abs=2e-3)
    # All successes: the bound is below 1 and rises with n.
    assert beta_quantile(np.array(20), np.array(20), 0.1) < beta_quantile(np.array(60), np.array(60), 0.1) < 1.0


def test_variant_counts_add_up_to_the_model(fitted, table):
    m, vc = fitted
    c = m.cpt("onTop")
    per = vc["onTop"]["variants"]
    assert sorted(per) == ["a", "b"]
    n = sum(np.asarray(v["n"]).reshape(c.support.shape) for v in per.values())
    assert (n == c.support).all()
    s_b, n_b = centre_counts(table, m, "b")
    idx = tuple(m.states(v).index(l) for v, l in zip(("xOff", "yOff", "dropOff"), CELL))
    flat = np.ravel_multi_index(idx, c.support.shape)
    assert (per["b"]["s"][flat], per["b"]["n"][flat]) == (s_b, n_b)


def test_bound_is_the_worse_of_beta_and_the_worst_variant(fitted, table):
    m, vc = fitted
    st = RobustSettings(quantile=0.1, shrink=10.0)
    low = lower_bounds(m, vc, st)["onTop"]
    idx = tuple(m.states(v).index(l) for v, l in zip(("xOff", "yOff", "dropOff"), CELL))
    s, n = centre_counts(table, m)
    s_b, n_b = centre_counts(table, m, "b")
    s_a, n_a = centre_counts(table, m, "a")
    pooled = s / n
    worst = min((s_b + 10 * pooled) / (n_b + 10), (s_a + 10 * pooled) / (n_a + 10))
    assert (s_b + 10 * pooled) / (n_b + 10) < (s_a + 10 * pooled) / (n_a + 10)  # b is the worse
    assert low[idx] == pytest.approx(min(worst, float(beta_quantile(np.array(s), np.array(n), 0.1))), abs=1e-12)
    assert low[idx] == pytest.approx(worst, abs=1e-12)  # the variant, not the sampling, binds here
    # Without the variants' counts: the Beta bound alone, and it is above the variant bound.
    alone = lower_bounds(m, None, st)["onTop"]
    assert alone[idx] == pytest.approx(float(beta_quantile(np.array(s), np.array(n), 0.1)))
    assert alone[idx] > low[idx]
    # Shrinking harder pulls the worst variant towards the pooled share.
    assert lower_bounds(m, vc, RobustSettings(shrink=1000.0))["onTop"][idx] > low[idx]
    # Every bound is at most the pooled share.
    _, p = m.outcome_cpt()
    ok = m.cpt("onTop").support > 0
    assert (low[ok] <= p[ok] + 1e-12).all()


def test_robust_model_rates_by_the_bound(fitted):
    m, vc = fitted
    r = robust(m, vc)
    assert isinstance(r, RobustModel) and isinstance(r, type(m))
    parents, p_low = r.outcome_cpt()
    assert parents == m.outcome_cpt()[0]
    ok = m.cpt("onTop").support > 0
    assert np.allclose(p_low[ok], r.bounds["onTop"][ok])
    c = r.cpt("onTop")
    assert np.allclose(c.table.sum(axis=0), 1.0)
    assert (c.support == m.cpt("onTop").support).all()
    st, _ = m.to_states(CENTRE)
    pr = r.p_interval(st)
    assert pr["p"] == pytest.approx(m.p_goal(do={k: st[k] for k in ("xOff", "yOff", "dropOff")}))
    assert pr["low"] < pr["p"] < pr["high"] and pr["level"] == pytest.approx(0.8)
    assert pr["support"] == m.support("onTop", {k: st[k] for k in ("xOff", "yOff", "dropOff")})
    assert r.p_interval({"xOff": st["xOff"]}) is None


def test_a_plan_sure_on_average_but_not_in_one_physics_is_not_left_alone(fitted):
    m, vc = fitted
    # The cell alone (neighbours 0): the variants' part of the bound makes the difference.
    plain = Advisor(m, epsilon=0.8, margin=0.5, neighbours=0).advise(CENTRE)
    tough = Advisor(robust(m, vc), epsilon=0.8, margin=0.5).advise(CENTRE)
    assert plain.p_success > 0.8 and not plain.correct
    assert tough.p_success < 0.8 and tough.correct


def test_saved_counts_load_as_the_same_robust_model(fitted, tmp_path):
    m, vc = fitted
    import dataclasses

    m.save(tmp_path / "plain")
    dataclasses.replace(m, variant_counts=vc).save(tmp_path / "m")
    assert (tmp_path / "m" / "variants.json").exists() and not (tmp_path / "plain" / "variants.json").exists()
    r = load_robust(tmp_path / "m")
    assert np.allclose(r.outcome_cpt()[1], robust(m, vc).outcome_cpt()[1], equal_nan=True)
    assert np.allclose(load_robust(tmp_path / "plain").outcome_cpt()[1], robust(m, None).outcome_cpt()[1])


def test_settings_are_checked():
    for bad in ({"quantile": 0.0}, {"quantile": 0.5}, {"shrink": -1.0}):
        with pytest.raises(ValueError):
            RobustSettings(**bad)


# --- held-out figures, hand-worked ----------------------------------------------------------
def test_bins_edges():
    assert [bin_of(p) for p in (0.0, 0.49, 0.5, 0.8, 0.9, 0.949, 0.95, 0.989, 0.99, 1.0)] == [0, 0, 1, 2, 3, 3, 4, 4, 5, 5]


def test_heldout_metrics_hand_worked():
    S = Scored
    eps = [
        S(True, True, False, 0.97),    # left alone, fine
        S(False, True, True, 0.96),    # corrected, prevented
        S(False, False, True, 0.96),   # corrected, still failed
        S(True, True, True, 0.99),     # changed without need, fine
        S(True, False, True, 1.0),     # changed without need, harmed
        S(False, False, False, None),  # left alone without an estimate
    ]
    m = heldout_metrics(eps)
    assert m["episodes"] == 6 and m["harm"] == 1 and m["harm_share"] == pytest.approx(1 / 6)
    assert m["changed"] == 4 and m["changed_needless"] == 2
    assert m["corrected_promised"] == pytest.approx((0.96 + 0.96 + 0.99 + 1.0) / 4)
    assert m["corrected_realized"] == pytest.approx(2 / 4)
    assert m["calibration_gap"] == pytest.approx(abs(0.9775 - 0.5))
    rows = {(r["low"], r["high"]): r for r in m["reliability"]}
    assert rows[(0.95, 0.99)]["plans"] == 3 and rows[(0.95, 0.99)]["realized"] == pytest.approx(2 / 3)
    assert rows[(0.99, 1.0)]["plans"] == 2 and rows[(0.99, 1.0)]["realized"] == pytest.approx(0.5)
    assert rows[(0.0, 0.5)]["plans"] == 0 and rows[(0.0, 0.5)]["realized"] is None
    assert sum(r["plans"] for r in reliability(eps)) == 5


class _A:
    def __init__(self, changed, p_success, p_advised, promise=None, plan_promise=None):
        self.changed, self.p_success, self.p_advised = changed, p_success, p_advised
        self.promise, self.plan_promise = promise, plan_promise


def test_episode_promise_reads_the_executed_plan():
    left = _A([], 0.97, 0.97)
    moved = _A(["xOff"], 0.4, 0.93, promise={"p": 0.98})
    assert episode_promise([left], False) == 0.97
    assert episode_promise([moved], True) == 0.98
    # Changed but not realizable: the plan was executed, so the plan's P is the promise.
    assert episode_promise([moved], False) == 0.4
    assert episode_promise([_A([], 0.5, 0.5, plan_promise={"p": 0.6})], False) == 0.6
    assert episode_promise([_A(["x"], 0.4, 0.93)], True) == 0.93
    assert episode_promise([], True) is None


def test_cell_accuracy_hand_worked(fitted, table):
    from pipeline.heldout import cell_accuracy

    m, _ = fitted
    own = cell_accuracy(m, table, min_trials=1)
    # In sample, the MLE share of every cell is the cell's share: accuracy 1.
    assert own["accuracy"] == pytest.approx(1.0) and own["trials"] == len(table)
    st = [m.to_states({"xOff": x, "yOff": y, "dropOff": z})[0] for x, y, z in
          zip(table["xOff"], table["yOff"], table["dropOff"])]
    hit = np.array([(s["xOff"], s["yOff"], s["dropOff"]) == CELL for s in st])
    flipped = table.copy()
    flipped.loc[hit, "onTop"] = ~flipped.loc[hit, "onTop"].astype(bool)
    s, n = centre_counts(table, m)
    p = s / n
    got = cell_accuracy(m, flipped, min_trials=1)
    assert got["cells"] == own["cells"]
    assert got["accuracy"] == pytest.approx(1.0 - abs(p - (1.0 - p)) / own["cells"])
    # Cells with fewer trials than min_trials are not points.
    assert cell_accuracy(m, table.iloc[:50], min_trials=3)["cells"] < cell_accuracy(m, table.iloc[:50], min_trials=1)["cells"]


# --- the Advisor's fallback and default rating ---------------------------------------------
BAD_X = {"xOff": 0.025, "yOff": 0.0, "dropOff": 0.01, "colorUp": "Red", "colorDown": "Blue"}


def best_supported(m, min_support):
    _, p = m.outcome_cpt()
    n = m.cpt(m.outcome).support
    return float(p[n >= min_support].max())


def test_without_a_correction_above_epsilon_the_best_rated_one(fitted):
    m, _ = fitted
    best = best_supported(m, 5)
    assert best < 0.99
    paper = Advisor(m, rating="estimate", fallback_gain=None, epsilon=0.99, min_support=5).advise(BAD_X)
    assert paper.correct and not paper.found and paper.changed == [] and not paper.fallback
    fb = Advisor(m, rating="estimate", epsilon=0.99, min_support=5).advise(BAD_X)
    assert fb.correct and fb.found and fb.fallback and fb.changed
    assert fb.p_advised == pytest.approx(best)
    assert fb.sentence.startswith("No correction within reach is rated above P = 0.99; the best rated (P = ")
    # The gain: the best must beat the plan's P by fallback_gain, no less.
    gain = best - fb.p_success
    just = Advisor(m, rating="estimate", epsilon=0.99, min_support=5, fallback_gain=gain).advise(BAD_X)
    assert just.fallback
    above = Advisor(m, rating="estimate", epsilon=0.99, min_support=5,
                    fallback_gain=math.nextafter(gain, 1.0)).advise(BAD_X)
    assert not above.fallback and above.changed == []
    # A correction above epsilon exists: no fallback.
    normal = Advisor(m, rating="estimate", epsilon=0.6, min_support=5).advise(BAD_X)
    assert normal.found and not normal.fallback and normal.p_advised > 0.6


def test_the_default_rating_is_the_bound(fitted):
    m, vc = fitted
    import dataclasses

    mv = dataclasses.replace(m, variant_counts=vc)
    a = Advisor(mv)
    assert isinstance(a.model_, RobustModel)
    st, _ = m.to_states(CENTRE)
    cell = {k: st[k] for k in ("xOff", "yOff", "dropOff")}
    got = a.advise(CENTRE)
    assert got.p_success == pytest.approx(float(a.model_.p_interval(cell)["low"]))
    assert got.plan_promise["p"] == pytest.approx(m.p_goal(do=cell))
    assert Advisor(m, rating="estimate").model_ is m


def test_advise_settings_are_checked():
    from pipeline.advise import AdviseSettings

    for bad in ({"rating": "mean"}, {"quantile": 0.5}, {"shrink": -1.0}, {"fallback_gain": 1.0},
                {"fallback_gain": -0.1}, {"fallback_depth": 0}, {"neighbours": 2}, {"neighbours": -1},
                {"neighbours": True}):
        with pytest.raises(ValueError):
            AdviseSettings(**bad)
    assert AdviseSettings(fallback_gain=0.0).fallback_gain == 0.0


def test_an_adapted_model_is_never_rated_above_the_simulation(fitted):
    """Real trials that raise a cell's P do not raise its bound; real trials that lower it do."""
    import dataclasses

    from pipeline.causal.parameters import CPT

    m, vc = fitted
    sim = lower_bounds(m, vc, RobustSettings())["onTop"]
    c = m.cpt("onTop")
    idx = tuple(m.states(v).index(l) for v, l in zip(("xOff", "yOff", "dropOff"), CELL))
    goal = m.state_names["onTop"].index("True")

    def with_p(p, extra):
        t = c.table.copy()
        t[(goal, *idx)], t[(1 - goal, *idx)] = p, 1.0 - p
        sup = c.support.copy()
        sup[idx] += extra
        return dataclasses.replace(m, cpts={**m.cpts, "onTop": CPT(c.node, c.parents, t, sup)}, variant_counts=vc,
                                   adaptation={"robot": "r"})

    bold = lower_bounds(with_p(0.999, 200), vc, RobustSettings())["onTop"]
    assert bold[idx] == pytest.approx(sim[idx])
    careful = lower_bounds(with_p(0.5, 200), vc, RobustSettings())["onTop"]
    n = c.support[idx] + 200
    assert careful[idx] == pytest.approx(float(beta_quantile(np.array(round(0.5 * n)), np.array(n), 0.1)))
    assert careful[idx] < sim[idx]
    # Other cells are the simulation's.
    other = tuple(0 if i else 1 for i in idx)
    assert bold[other] == pytest.approx(sim[other], nan_ok=True)


def test_learn_reads_a_family_table_and_writes_its_variant_counts(table, tmp_path):
    """A family run's physics columns are records, not variables: learn accepts them, learns
    the same network as without them, and counts each variant into variants.json."""
    import json

    import pyarrow as pa
    import pyarrow.parquet as pq

    from pipeline import schema
    from pipeline.cli import main

    sch = schema.trials_schema(CUBE)
    base = pa.Table.from_pandas(table[[f.name for f in sch]], schema=sch, preserve_index=False)
    pq.write_table(base, tmp_path / "plain.parquet")
    fam = base.append_column("physics_variant", pa.array(table["physics_variant"].tolist()))
    fam = fam.append_column("physics_friction", pa.array(np.linspace(0.1, 0.9, len(table))))
    pq.write_table(fam, tmp_path / "family.parquet")
    p = tmp_path / "params.yaml"
    p.write_text("learn:\n  tasks:\n    cube_stacking: {labels: {dropOff: z}, cv: {folds: 0}}\n")
    for name in ("plain", "family"):
        assert main(["learn", str(tmp_path / f"{name}.parquet"), "--task", "cube_stacking", "--params", str(p),
                     "--out", str(tmp_path / name)]) == 0
    assert (tmp_path / "plain" / "network.bifxml").read_bytes() == (tmp_path / "family" / "network.bifxml").read_bytes()
    assert not (tmp_path / "plain" / "variants.json").exists()
    got = json.loads((tmp_path / "family" / "variants.json").read_text())
    m, vc = fitted_of(table)
    assert got == json.loads(json.dumps(vc))


def fitted_of(table):
    from pipeline.causal.model import fit_model
    from pipeline.causal.params import LearnParams

    p = LearnParams(labels={"dropOff": "z"}, cv={"folds": 0})
    m = fit_model(table, CUBE, p)
    return m, variant_counts(table, m, p)


def test_a_fallback_compares_bounds(fitted):
    """Rated by the bound, the best rated correction is advised when its bound beats the
    plan's bound by fallback_gain, even if not the plan's point estimate (a measured choice:
    docs/heldout.md)."""
    m, vc = fitted
    r = robust(m, vc)
    st, _ = m.to_states(BAD_X)
    cell = tuple(m.states(v).index(st[v]) for v in ("xOff", "yOff", "dropOff"))
    plan_low, plan_est = float(r.bounds["onTop"][cell]), float(m.outcome_cpt()[1][cell])
    n = m.cpt("onTop").support
    best_low = float(np.nanmax(np.where(n >= 5, r.bounds["onTop"], np.nan)))
    assert plan_low < plan_est < best_low
    between = (best_low - plan_est) + (plan_est - plan_low) / 2  # beats the bound, not the estimate
    yes = Advisor(r, epsilon=0.99, min_support=5, fallback_gain=between).advise(BAD_X)
    assert yes.fallback and yes.p_advised == pytest.approx(best_low) and yes.plan_promise["p"] == pytest.approx(plan_est)
    above = math.nextafter(best_low - plan_low, 1.0)
    no = Advisor(r, epsilon=0.99, min_support=5, fallback_gain=above).advise(BAD_X)
    assert not no.fallback and no.changed == []


# --- held-out figures: the mutants' cases ---------------------------------------------------
def test_reliability_bins_carry_their_mean_promise():
    rows = reliability([Scored(True, True, False, 0.96), Scored(True, False, True, 0.98), Scored(False, True, True, 0.3)])
    by = {(r["low"], r["high"]): r for r in rows}
    assert by[(0.95, 0.99)]["mean_promised"] == pytest.approx(0.97)
    assert by[(0.0, 0.5)]["mean_promised"] == pytest.approx(0.3) and by[(0.0, 0.5)]["realized"] == 1.0
    assert by[(0.5, 0.8)]["mean_promised"] is None


def test_the_last_change_and_the_first_answer_give_the_promise():
    a1 = _A(["xOff_1"], 0.3, 0.9, promise={"p": 0.91})
    a2 = _A(["xOff_2"], 0.5, 0.95, promise={"p": 0.97})
    assert episode_promise([a1, _A([], 0.99, 0.99), a2], True) == 0.97
    assert episode_promise([_A([], 0.6, 0.6), _A([], 0.8, 0.8)], False) == 0.6


def test_cell_accuracy_counts_cells_from_five_trials_and_leaves_out_missing_values(fitted, table):
    from pipeline.heldout import cell_accuracy

    m, _ = fitted
    st = [m.to_states({"xOff": x, "yOff": y, "dropOff": z})[0] for x, y, z in
          zip(table["xOff"], table["yOff"], table["dropOff"])]
    hit = np.array([(s["xOff"], s["yOff"], s["dropOff"]) == CELL for s in st])
    cell = table[hit]
    other = table[~hit].iloc[:4]  # four trials of some other cells: never a point at the default
    # Five trials of the cell: a point (the default min_trials is 5); four: not.
    five = pd_concat(cell.iloc[:5], other)
    four = pd_concat(cell.iloc[:4], other)
    assert cell_accuracy(m, five)["cells"] == 1 and cell_accuracy(m, four)["cells"] == 0
    # A trial missing a parent's value is left out (not binned into some cell).
    missing = pd_concat(cell.iloc[:5], other)
    missing.iloc[0, missing.columns.get_loc("dropOff")] = float("nan")
    got = cell_accuracy(m, missing)
    assert got["trials"] == len(missing) - 1 and got["cells"] == 0
    # Brier score, hand-worked: the mean of (P - y)^2 over the trials.
    _, table_p = m.outcome_cpt()
    idx = tuple(m.states(v).index(l) for v, l in zip(("xOff", "yOff", "dropOff"), CELL))
    p = float(table_p[idx])
    y = cell.iloc[:5]["onTop"].astype(float).to_numpy()
    assert cell_accuracy(m, cell.iloc[:5])["brier"] == pytest.approx(float(np.mean((p - y) ** 2)))
    assert cell_accuracy(m, cell.iloc[:5])["accuracy"] == pytest.approx(1.0 - abs(p - y.mean()))


def test_cell_accuracy_of_a_model_whose_outcome_has_no_parents():
    from pipeline.causal.model import fit_model
    from pipeline.causal.params import LearnParams
    from pipeline.heldout import cell_accuracy

    df = cube_frame(4000, seed=9)
    df["onTop"] = np.random.default_rng(5).uniform(size=len(df)) < 0.3
    m = fit_model(df, CUBE, LearnParams(labels={"dropOff": "z"}, cv={"folds": 0}))
    assert m.parents("onTop") == []
    got = cell_accuracy(m, df.iloc[:100])
    share = float(df["onTop"].mean())
    y = df.iloc[:100]["onTop"].astype(float)
    assert got["cells"] == 1 and got["trials"] == 100
    assert got["accuracy"] == pytest.approx(1.0 - abs(share - y.mean()))
    assert got["brier"] == pytest.approx(float(np.mean((share - y) ** 2)))


def pd_concat(*frames):
    import pandas as pd

    return pd.concat(frames, ignore_index=True)


# --- robust model: edge cells, actions, defaults --------------------------------------------
@pytest.fixture(scope="module")
def edged(table, fitted):
    """The planted table with one cell that always fails (x1 y1 z7) and one that always
    succeeds (the centre at the lowest drop), cells as the model bins them (the intervals
    depend on the values alone, so the refitted model has the same cells)."""
    from pipeline.causal.model import fit_model
    from pipeline.causal.params import LearnParams

    df = table.copy()
    m0, _ = fitted
    cells = [tuple(m0.to_states({"xOff": x, "yOff": y, "dropOff": z})[0][v] for v in ("xOff", "yOff", "dropOff"))
             for x, y, z in zip(df["xOff"], df["yOff"], df["dropOff"])]
    df.loc[np.array([c == ("x1", "y1", "z7") for c in cells]), "onTop"] = False
    df.loc[np.array([c == CELL for c in cells]), "onTop"] = True
    p = LearnParams(labels={"dropOff": "z"}, cv={"folds": 0})
    m = fit_model(df, CUBE, p)
    return m, variant_counts(df, m, p)


def test_cells_that_always_fail_or_always_succeed(edged):
    m, vc = edged
    r = robust(m, vc)
    parents, p = m.outcome_cpt()
    never = tuple(m.states(v).index(l) for v, l in zip(parents, ("x1", "y1", "z7")))
    always = tuple(m.states(v).index(l) for v, l in zip(parents, CELL))
    assert p[never] == 0.0 and p[always] == 1.0
    # Never: the bound is 0 (not its Beta quantile above the estimate), the table unchanged.
    assert r.bounds["onTop"][never] == 0.0
    assert np.array_equal(r.cpt("onTop").table[(slice(None), *never)], m.cpt("onTop").table[(slice(None), *never)])
    # Always: the failure state takes 1 - bound.
    low = r.bounds["onTop"][always]
    n = m.cpt("onTop").support[always]
    assert 0.9 < low < 1.0 and low <= float(beta_quantile(np.array(n), np.array(n), 0.1)) + 1e-12
    col = r.cpt("onTop").table[(slice(None), *always)]
    goal = m.state_names["onTop"].index("True")
    assert col[goal] == pytest.approx(low) and col[1 - goal] == pytest.approx(1.0 - low)
    assert np.allclose(r.cpt("onTop").table.sum(axis=0), 1.0)
    # A cell with no trials keeps the model's placeholder and has no bound.
    n_all = m.cpt("onTop").support
    if (n_all == 0).any():
        empty = tuple(int(i[0]) for i in np.nonzero(n_all == 0))
        assert np.isnan(r.bounds["onTop"][empty])


def test_an_adapted_cell_only_real_trials_reached_keeps_its_own_bound(edged):
    import dataclasses

    from pipeline.causal.parameters import CPT

    m, vc = edged
    c = m.cpt("onTop")
    idx = tuple(m.states(v).index(l) for v, l in zip(("xOff", "yOff", "dropOff"), ("x1", "y1", "z7")))
    flat = int(np.ravel_multi_index(idx, c.support.shape))
    # The simulation never saw that cell: its variants' counts there are 0.
    blind = {"onTop": {"parents": vc["onTop"]["parents"], "variants": {
        v: {"s": [0 if i == flat else x for i, x in enumerate(d["s"])],
            "n": [0 if i == flat else x for i, x in enumerate(d["n"])]} for v, d in vc["onTop"]["variants"].items()}}}
    goal = m.state_names["onTop"].index("True")
    t = c.table.copy()
    t[(goal, *idx)], t[(1 - goal, *idx)] = 0.5, 0.5
    sup = c.support.copy()
    sup[idx] = 40
    adapted = dataclasses.replace(m, cpts={**m.cpts, "onTop": CPT(c.node, c.parents, t, sup)}, adaptation={"robot": "r"})
    got = lower_bounds(adapted, blind, RobustSettings())["onTop"][idx]
    assert got == pytest.approx(float(beta_quantile(np.array(20), np.array(40), 0.1)))


def test_the_towers_action_outcomes_are_rated_by_their_bounds(tmp_path):
    from pipeline.causal.model import fit_model
    from pipeline.causal.params import LearnParams
    from pipeline.explain.robust import outcome_nodes
    from tests.tower_planted import tower_frame

    tower = load_task("cube_tower")
    m = fit_model(tower_frame(6000, seed=1), tower, LearnParams(cv={"folds": 0}))
    nodes = outcome_nodes(m)
    actions = [a.outcome for a in tower.actions if a.outcome in m.nodes]
    assert actions and set(actions) < set(nodes) and tower.outcome.name in nodes
    r = robust(m)
    for node in actions:
        view = r.for_outcome(node, nodes[node])
        assert view is not r and view.bounds is r.bounds
        parents = view.parents(node)
        _, p = view.outcome_cpt()
        ok = view.cpt(node).support > 0
        assert np.allclose(p[ok], r.bounds[node][ok])
        cell = {q: view.states(q)[0] for q in parents}
        pi = view.p_interval(cell)
        if pi is not None:
            assert pi["low"] <= pi["p"]


def test_robust_settings_defaults_are_the_advisors():
    from pipeline.advise import AdviseSettings

    d = AdviseSettings()
    assert (RobustSettings().quantile, RobustSettings().shrink) == (d.quantile, d.shrink) == (0.1, 10.0)
    assert RobustSettings(shrink=0.0).shrink == 0.0 and RobustSettings(shrink=0.5).shrink == 0.5


def test_variant_counts_need_two_variants_and_read_sim_rows_only(table, fitted):
    from pipeline.causal.params import LearnParams

    m, vc = fitted
    p = LearnParams(labels={"dropOff": "z"}, cv={"folds": 0})
    assert variant_counts(table.drop(columns=["physics_variant"]), m, p) is None
    assert variant_counts(table.assign(physics_variant="a"), m, p) is None
    # Without a source column every row counts; a real row is not counted.
    no_source = variant_counts(table.drop(columns=["source"]), m, p)
    assert no_source == vc
    with_real = table.copy()
    with_real.loc[with_real.index[:100], "source"] = "real"
    got = variant_counts(with_real, m, p)
    assert sum(sum(v["n"]) for v in got["onTop"]["variants"].values()) == len(table) - 100


def test_p_interval_of_a_cell_without_trials_is_none(edged):
    m, vc = edged
    r = robust(m, vc)
    n = m.cpt("onTop").support
    parents = m.parents("onTop")
    if (n == 0).any():
        empty = tuple(int(i[0]) for i in np.nonzero(n == 0))
        assert r.p_interval({q: m.states(q)[i] for q, i in zip(parents, empty)}) is None
    # A cell with one trial still has an interval (n == 1 is not "no trials").
    from pipeline.causal.parameters import CPT
    import dataclasses

    c = m.cpt("onTop")
    sup = c.support.copy()
    sup[(0, 0, 0)] = 1
    one = robust(dataclasses.replace(m, cpts={**m.cpts, "onTop": CPT(c.node, c.parents, c.table, sup)}), vc)
    assert one.p_interval({q: m.states(q)[0] for q in parents})["support"] == 1


def test_a_three_state_outcome_keeps_the_split_of_its_other_states(tmp_path):
    """The tower's action outcomes have success, failure and not_attempted: the bound takes
    success's place, and failure and not_attempted share the rest as they shared 1 - P (or
    equally where 1 - P was 0)."""
    from pipeline.causal.model import fit_model
    from pipeline.causal.params import LearnParams
    from tests.tower_planted import tower_frame

    tower = load_task("cube_tower")
    m = fit_model(tower_frame(6000, seed=1), tower, LearnParams(cv={"folds": 0}))
    node = next(a.outcome for a in tower.actions if a.outcome in m.nodes and len(m.state_names[a.outcome]) == 3)
    r = robust(m)
    old, new = m.cpt(node).table, r.cpt(node).table
    gi = m.state_names[node].index("success")
    oi = [i for i in range(3) if i != gi]
    ok = m.cpt(node).support > 0
    assert np.allclose(new.sum(axis=0), 1.0)
    po = old[oi].sum(axis=0)
    for i in oi:
        split = np.where(po > 0, old[i] / np.where(po > 0, po, 1.0), 0.5)
        assert np.allclose(new[i][ok], (split * (1.0 - new[gi]))[ok])
    # A supported cell where the action always succeeded: the other two states share 1 - bound equally.
    import dataclasses

    from pipeline.causal.parameters import CPT

    c = m.cpt(node)
    cell = tuple(int(i[0]) for i in np.nonzero(c.support > 0))
    t = c.table.copy()
    t[(slice(None), *cell)] = 0.0
    t[(gi, *cell)] = 1.0
    sure = robust(dataclasses.replace(m, cpts={**m.cpts, node: CPT(c.node, c.parents, t, c.support)}))
    col = sure.cpt(node).table[(slice(None), *cell)]
    low = sure.bounds[node][cell]
    assert 0.0 < low < 1.0 and col[gi] == pytest.approx(low)
    assert col[oi[0]] == pytest.approx((1.0 - low) / 2) and col[oi[1]] == pytest.approx((1.0 - low) / 2)


def test_hand_made_counts_with_one_trial(edged):
    """Variants' counts of one trial in a cell still count (n > 0, not n > 1)."""
    import dataclasses

    from pipeline.causal.parameters import CPT

    m, _ = edged
    c = m.cpt("onTop")
    idx = tuple(m.states(v).index(l) for v, l in zip(("xOff", "yOff", "dropOff"), CELL))
    flat = int(np.ravel_multi_index(idx, c.support.shape))
    size = int(c.support.size)

    def counts(a, b):
        return {"onTop": {"parents": list(c.parents), "variants": {
            "a": {"s": [a[0] if i == flat else 0 for i in range(size)], "n": [a[1] if i == flat else 0 for i in range(size)]},
            "b": {"s": [b[0] if i == flat else 0 for i in range(size)], "n": [b[1] if i == flat else 0 for i in range(size)]}}}}

    sup = c.support.copy()
    sup[idx] = 1000
    adapted = dataclasses.replace(m, cpts={**m.cpts, "onTop": CPT(c.node, c.parents, c.table, sup)}, adaptation={"robot": "r"})
    st = RobustSettings()
    # One simulated failure there: the variant's shrunk share is 0.
    assert lower_bounds(adapted, counts((0, 1), (0, 0)), st)["onTop"][idx] == 0.0
    # One simulated success: the simulation's Beta bound of 1 of 1 binds (the variant's share is 1).
    one = float(beta_quantile(np.array(1), np.array(1), 0.1))
    assert lower_bounds(adapted, counts((1, 1), (0, 0)), st)["onTop"][idx] == pytest.approx(one)


def test_a_cell_without_trials_keeps_its_placeholder(edged):
    import dataclasses

    from pipeline.causal.parameters import CPT

    m, vc = edged
    c = m.cpt("onTop")
    sup = c.support.copy()
    sup[(0, 0, 0)] = 0
    t = c.table.copy()
    t[:, 0, 0, 0] = 0.5
    hollow = dataclasses.replace(m, cpts={**m.cpts, "onTop": CPT(c.node, c.parents, t, sup)})
    r = robust(hollow, None)
    assert np.isnan(r.bounds["onTop"][0, 0, 0])
    assert np.array_equal(r.cpt("onTop").table[:, 0, 0, 0], [0.5, 0.5])
    assert r.p_interval({q: m.states(q)[0] for q in c.parents}) is None
    # A cell of one trial has a bound.
    sup[(0, 0, 0)] = 1
    one = robust(dataclasses.replace(m, cpts={**m.cpts, "onTop": CPT(c.node, c.parents, t, sup)}), None)
    assert np.isfinite(one.bounds["onTop"][0, 0, 0])


def test_robust_settings_are_frozen():
    import dataclasses

    with pytest.raises(dataclasses.FrozenInstanceError):
        RobustSettings().quantile = 0.2


# --- rated by the neighbours (RobustSettings.neighbours) ----------------------------------
def test_a_cell_takes_the_worst_bound_of_its_neighbours_along_each_axis_not_the_diagonals():
    from pipeline.explain.robust import worst_of_neighbours

    nan = float("nan")
    bound = np.array([[0.2, 0.9, nan],
                      [0.9, 0.95, 0.9]])
    # Axis 0: two intervals; axis 1: three (state index of the interval below, above).
    axes = {0: (np.array([0, 0]), np.array([1, 1])), 1: (np.array([0, 0, 1]), np.array([1, 2, 2]))}
    got = worst_of_neighbours(bound, axes)
    # (1, 1): its neighbours (0, 1), (1, 0), (1, 2) read 0.9; the diagonal (0, 0) at 0.2 is not
    # one. (1, 2): (0, 2) has no trials and is passed over. (0, 2) stays without trials.
    want = np.array([[0.2, 0.2, nan],
                     [0.2, 0.9, 0.9]])
    np.testing.assert_array_equal(np.isnan(got), np.isnan(want))
    np.testing.assert_allclose(got[~np.isnan(want)], want[~np.isnan(want)])
    # Only the axes given: along axis 1 alone (1, 1) reads min(0.95, 0.9, 0.9) and (1, 0)
    # min(0.9, 0.95); (0, 1) min(0.9, 0.2).
    one = worst_of_neighbours(bound, {1: axes[1]})
    assert (one[1, 1], one[1, 0], one[0, 1], one[0, 0]) == (0.9, 0.9, 0.2, 0.2)
    np.testing.assert_array_equal(worst_of_neighbours(bound, {}), bound)


def test_neighbours_follow_the_intervals_order_skip_na_and_variables_the_robot_cannot_set():
    from types import SimpleNamespace as NS

    from pipeline.explain.robust import neighbour_axes

    spec = NS(model_variables=[NS(name="x", actionable=True), NS(name="t", actionable=False),
                               NS(name="c", actionable=True)])
    model = NS(spec=spec, parents=lambda node: ["c", "x", "t"],
               intervals={"x": NS(labels=["x1", "x2", "x3"]), "t": NS(labels=["t1", "t2"])},
               # The states as the model holds them: not in interval order, and `na`.
               state_names={"c": ["Red", "Blue"], "x": ["x2", "x1", "x3", "na"], "t": ["t1", "t2", "na"]})
    axes = neighbour_axes(model, "out")
    assert list(axes) == [1]  # x only: c is categorical, t is measured
    below, above = axes[1]
    # x2 (state 0) lies between x1 (state 1) and x3 (state 2); x1 has none below, x3 none above.
    assert below.tolist() == [1, 1, 0, 3]
    assert above.tolist() == [2, 0, 2, 3]


def test_an_interval_the_model_has_no_state_for_is_nobodys_neighbour():
    """An interval without a state in the model (no training trial fell in it): the cells on
    either side of it have no neighbour across it, and the intervals after it are still
    looked up."""
    from types import SimpleNamespace as NS

    from pipeline.explain.robust import neighbour_axes

    model = NS(spec=NS(model_variables=[NS(name="x", actionable=True)]), parents=lambda node: ["x"],
               intervals={"x": NS(labels=["x1", "x2", "x3", "x4"])},
               state_names={"x": ["x3", "x1", "x4", "na"]})  # x2 missing
    below, above = neighbour_axes(model, "out")[0]
    # x3 (state 0): nothing below across x2, x4 above; x1 (1): nothing above across x2;
    # x4 (2): x3 below, nothing above; na (3) is itself.
    assert below.tolist() == [0, 1, 0, 3]
    assert above.tolist() == [2, 1, 2, 3]


def test_the_planted_cells_bound_is_the_worst_of_its_neighbours(fitted):
    m, vc = fitted
    own = lower_bounds(m, vc, RobustSettings())["onTop"]
    deep = lower_bounds(m, vc, RobustSettings(neighbours=1))["onTop"]
    parents = list(m.parents("onTop"))
    assert sorted(parents) == ["dropOff", "xOff", "yOff"]
    at = {v: m.states(v).index(l) for v, l in zip(("xOff", "yOff", "dropOff"), CELL)}
    idx = tuple(at[p] for p in parents)
    expected = own[idx]
    for axis, p in enumerate(parents):
        labels = list(m.intervals[p].labels)
        j = labels.index(m.states(p)[idx[axis]])
        for k in (j - 1, j + 1):
            if 0 <= k < len(labels):
                nb = list(idx)
                nb[axis] = m.states(p).index(labels[k])
                expected = min(expected, own[tuple(nb)])
    assert deep[idx] == pytest.approx(expected)
    # The planted centre's neighbours along xOff read 0.97 - 0.22 = 0.75 or less: lower than
    # its own bound, so the rule changes it; no cell is rated above its own bound.
    assert deep[idx] < own[idx] - 0.05
    ok = ~np.isnan(own)
    assert np.all(deep[ok] <= own[ok]) and np.array_equal(np.isnan(deep), np.isnan(own))


def test_the_advisor_rates_by_the_neighbours_by_default(fitted):
    import dataclasses

    m, vc = fitted
    mv = dataclasses.replace(m, variant_counts=vc)
    deep = lower_bounds(m, vc, RobustSettings(neighbours=1))["onTop"]
    own = lower_bounds(m, vc, RobustSettings())["onTop"]
    np.testing.assert_array_equal(Advisor(mv).model_.bounds["onTop"], deep)
    np.testing.assert_array_equal(Advisor(mv, neighbours=0).model_.bounds["onTop"], own)
    st, _ = m.to_states(CENTRE)
    got = Advisor(mv).advise(CENTRE)
    cell = tuple(m.states(p).index(st[p]) for p in m.parents("onTop"))
    assert got.p_success == pytest.approx(float(deep[cell]))
    # The promise's point is still the cell's pooled share; its low end the rating.
    assert got.plan_promise["p"] == pytest.approx(m.p_goal(do={p: st[p] for p in m.parents("onTop")}))
    assert got.plan_promise["low"] == pytest.approx(float(deep[cell]))
