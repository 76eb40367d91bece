"""Cross-validation from counts: the behaviours the broader tests let through, on hand-built
count tables over three sphere nodes (contSize -> contHeight, contSize -> inCont; inCont is
independent of contHeight given contSize), with their folds given cell by cell.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from pipeline.causal.cv import cross_validate
from pipeline.causal.data import Encoded
from pipeline.causal.discretize import Intervals
from pipeline.causal.model import fit_encoded
from pipeline.causal.params import LearnParams
from pipeline.errors import ModelError
from pipeline.tasks import load_task

SPHERE = load_task("sphere_dropping")
NODES = ["contSize", "contHeight", "inCont"]
STATES = {"contSize": ["s1", "s2"], "contHeight": ["h1", "h2"], "inCont": ["False", "True"]}
INTERVALS = {"contSize": Intervals("contSize", (0.05, 0.1, 0.2), ("s1", "s2")),
             "contHeight": Intervals("contHeight", (0.02, 0.05, 0.1), ("h1", "h2"))}
# contHeight - contSize is left undirected by the data and knowledge: params direct it.
PARAMS = LearnParams(orient=[("contSize", "contHeight")], cv={"folds": 2})


def planted(n: float) -> np.ndarray:
    """Expected counts of n rows: size fair, height and success follow size (0.8 / 0.2)."""
    t = np.zeros((2, 2, 2))
    for s, h, o in itertools.product((0, 1), repeat=3):
        t[s, h, o] = n * 0.5 * (0.8 if h == s else 0.2) * (0.8 if o == s else 0.2)
    return np.round(t)


def encoded(folds: list[np.ndarray]) -> Encoded:
    counts = np.stack(folds).astype(np.int64)
    n = int(counts.sum())
    return Encoded(nodes=list(NODES), states=STATES, intervals=INTERVALS, counts=counts, n_rows=n, n_sim_rows=n)


def report(folds: list[np.ndarray], params: LearnParams = PARAMS) -> dict:
    enc = encoded(folds)
    return cross_validate(enc, SPHERE, params, fit_encoded(enc, SPHERE, params))


def test_two_folds_are_the_fewest():
    r = report([planted(1000), planted(1000)])
    assert r["folds"] == 2 and r["fold_sizes"] == [1000, 1000]
    enc = encoded([planted(1000)])
    with pytest.raises(ModelError, match="at least 2 folds"):
        cross_validate(enc, SPHERE, PARAMS, fit_encoded(enc, SPHERE, PARAMS))


def test_a_fold_without_rows_is_refused_naming_it():
    with pytest.raises(ModelError, match="fold 2 of 2 holds no rows: use fewer folds for 1000 rows"):
        report([planted(1000), np.zeros((2, 2, 2))])


def test_arcs_of_the_same_frequency_list_by_parent_then_child_in_node_order():
    # Each fold learns contSize -> inCont (knowledge: the outcome is a sink) before the
    # oriented contSize -> contHeight; listed in node order, contHeight first.
    r = report([planted(1000), planted(1000)])
    assert [(a["from"], a["to"], a["frequency"], a["in_model"]) for a in r["arc_frequency"]] == [
        ("contSize", "contHeight", 1.0, True), ("contSize", "inCont", 1.0, True)]


def test_an_infinite_fold_is_listed_by_its_number_and_bdeu_stays_finite():
    # Fold 1 holds every success; fold 2 none. Fold 1's held-out rows are scored by a network
    # trained on fold 2 alone, where P(inCont = True) = 0 (MLE): an infinite loss.
    both = planted(2000)
    fold1, fold2 = both.copy(), both.copy()
    fold1[:, :, 0] = np.round(both[:, :, 0] / 2)
    fold2[:, :, 0] = both[:, :, 0] - fold1[:, :, 0]
    fold2[:, :, 1] = 0
    r = report([fold1, fold2], LearnParams(orient=[("contSize", "contHeight")], cv={"folds": 2}, estimator="mle"))
    assert r["logl_infinite_folds"] == [1]
    assert r["loss"]["logl"]["per_fold"][0] is None and r["loss"]["logl"]["per_fold"][1] > 0
    assert r["loss"]["logl"]["mean"] is None and r["loss"]["logl"]["sd"] is None
    bdeu = r["loss"]["logl_bdeu"]["per_fold"]
    assert all(v is not None and np.isfinite(v) and v > 0 for v in bdeu)
    assert r["loss"]["logl_bdeu"]["mean"] == pytest.approx(np.mean(bdeu))
    # On the finite fold (about 3000 training rows) BDeu and MLE give nearly the same loss; the
    # prediction loss is another figure (a share of rows, here about 0.2).
    logl = r["loss"]["logl"]["per_fold"][1]
    assert bdeu[1] == pytest.approx(logl, abs=0.01) and abs(r["loss"]["pred"]["per_fold"][1] - logl) > 0.5


def test_an_edge_a_fold_leaves_undirected_takes_the_models_direction_and_is_counted():
    # The folds learn without `orient`: contSize - contHeight stays undirected in each, and
    # takes the direction of the full model's arc (fitted with orient, either way).
    enc = encoded([planted(1000), planted(1000)])
    plain = LearnParams(cv={"folds": 2})
    for arc in (("contSize", "contHeight"), ("contHeight", "contSize")):
        model = fit_encoded(enc, SPHERE, LearnParams(orient=[arc], cv={"folds": 2}))
        r = cross_validate(enc, SPHERE, plain, model)
        assert r["fold_arbitrary_orientations"] == 2
        # The same frequency: by parent, then child, in node order (contSize, contHeight, inCont).
        assert [(a["from"], a["to"]) for a in r["arc_frequency"]] == sorted(
            [arc, ("contSize", "inCont")], key=lambda e: (NODES.index(e[0]), NODES.index(e[1])))
    # Reversed: contSize -> inCont (parent contSize) lists before contHeight -> contSize.
    assert [(a["from"], a["to"]) for a in r["arc_frequency"]] == [("contSize", "inCont"), ("contHeight", "contSize")]


def test_progress_counts_one_a_fold():
    seen = []
    enc = encoded([planted(500), planted(500), planted(500)])
    cross_validate(enc, SPHERE, PARAMS, fit_encoded(enc, SPHERE, PARAMS), progress=seen.append)
    assert seen == [1, 1, 1]


def test_a_state_no_row_holds_gives_no_infinite_loss():
    # contHeight h2 in no fold: P(h2) = 0 in every training set, and no held-out row has it.
    folds = [planted(1000), planted(1000)]
    for f in folds:
        f[:, 1, :] = 0
    r = report(folds, LearnParams(cv={"folds": 2}, estimator="mle"))
    assert r["logl_infinite_folds"] == []
    assert all(v is not None and v > 0 for v in r["loss"]["logl"]["per_fold"])


def no_height_effect(n: float) -> np.ndarray:
    """As `planted`, but contHeight independent of contSize (fair)."""
    t = np.zeros((2, 2, 2))
    for s, h, o in itertools.product((0, 1), repeat=3):
        t[s, h, o] = n * 0.5 * 0.5 * (0.8 if o == s else 0.2)
    return np.round(t)


def test_an_arc_half_the_folds_learn_has_frequency_one_half_and_lists_after_the_others():
    # Fold 1's network is learned on fold 2 (no height effect: no contSize - contHeight edge),
    # fold 2's on fold 1 (the edge, oriented by params): 1 of 2 folds.
    r = report([planted(1000), no_height_effect(1000)])
    assert [(a["from"], a["to"], a["frequency"]) for a in r["arc_frequency"]] == [
        ("contSize", "inCont", 1.0), ("contSize", "contHeight", 0.5)]


def test_the_spread_of_two_folds_and_none_with_an_infinite_fold_among_three():
    r = report([planted(1000), planted(1600)])
    pred = r["loss"]["pred"]["per_fold"]
    assert r["loss"]["pred"]["sd"] == pytest.approx(abs(pred[0] - pred[1]) / np.sqrt(2))
    assert r["loss"]["pred"]["mean"] == pytest.approx((pred[0] + pred[1]) / 2)
    # Three folds, fold 1 holding every success: its loss is infinite, the other two finite;
    # neither the mean nor the spread of the three is given.
    both = planted(3000)
    folds = [both.copy(), both.copy(), both.copy()]
    folds[0][:, :, 0] = np.round(both[:, :, 0] / 3)
    folds[1][:, :, 0] = folds[2][:, :, 0] = np.round(both[:, :, 0] / 3)
    folds[1][:, :, 1] = folds[2][:, :, 1] = 0
    r = report(folds, LearnParams(orient=[("contSize", "contHeight")], cv={"folds": 3}, estimator="mle"))
    logl = r["loss"]["logl"]
    assert r["logl_infinite_folds"] == [1] and logl["per_fold"][1] is not None and logl["per_fold"][2] is not None
    assert logl["mean"] is None and logl["sd"] is None
