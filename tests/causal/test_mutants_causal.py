"""The causal model's statistics at their boundaries, and parameters that must have an effect.

Each test pins a behaviour a one-token bug breaks and the broader tests let through: a
p-value equal to alpha (dependent, as bnlearn: independence needs p > alpha), a tie in the
order v-structures are applied (node order, stable), a value on a range bound (inside), the
smallest number of bins (2), the CV seed (it deals the rows to other folds), and the state of
an action that was not attempted.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2

from pipeline.causal.citest import g_test
from pipeline.causal.counts import Marginals, fold_of_rows
from pipeline.causal.gs import CITester, Knowledge, all_subsets_test, orient
from pipeline.causal.params import LearnParams
from pipeline.errors import QueryError
from pipeline.explain.query import parse_assignments
from pipeline.tasks import load_task

# x, y, z binary: x and y dependent within each z, p about 0.03.
TABLE = np.array([[[30, 20], [20, 30]], [[18, 30], [30, 22]]], dtype=float)


def test_g_test_by_hand():
    # Two 2x2 tables; G = 2 sum n log(n n_z / (n_xz n_yz)), dof (2-1)(2-1)*2 = 2.
    g = 0.0
    for z in range(2):
        t = TABLE[:, :, z]
        n = t.sum()
        for i in range(2):
            for j in range(2):
                g += 2 * t[i, j] * np.log(t[i, j] * n / (t[i].sum() * t[:, j].sum()))
    r = g_test(TABLE)
    assert r.statistic == pytest.approx(g) and r.dof == 2
    assert r.p_value == pytest.approx(np.exp(-g / 2))  # chi-square with 2 dof: survival exp(-x/2)


def test_g_test_by_hand_with_cells_of_one_and_zero():
    # Cells of count 1 count (1 log(...) is not 0); empty cells add nothing (0 log 0 = 0).
    # One 2x2 table (no Z): n = 10, rows 5 and 5, columns 2 and 8.
    t = np.array([[1, 4], [1, 4]], dtype=float)
    assert g_test(t).statistic == pytest.approx(0.0, abs=1e-12)
    t = np.array([[1, 0], [1, 8]], dtype=float)
    # 2 [1 log(1*10/(1*2)) + 1 log(1*10/(9*2)) + 8 log(8*10/(9*8))] = 2 [log 5 + log(10/18) + 8 log(10/9)]
    g = 2 * (np.log(5) + np.log(10 / 18) + 8 * np.log(10 / 9))
    r = g_test(t)
    assert r.statistic == pytest.approx(g) and r.dof == 1
    assert r.p_value == pytest.approx(chi2.sf(g, 1))


def test_a_p_value_equal_to_alpha_is_dependence():
    p = g_test(TABLE).p_value
    assert 0.001 < p < 0.2
    m = Marginals(TABLE, ["x", "y", "z"])
    assert not CITester(m, alpha=p).independent("x", "y", ["z"])
    assert CITester(m, alpha=np.nextafter(p, 0.0)).independent("x", "y", ["z"])
    assert all_subsets_test(CITester(m, alpha=p), "x", "y", [], fixed=("z",)) == (False, p)
    assert all_subsets_test(CITester(m, alpha=np.nextafter(p, 0.0)), "x", "y", [], fixed=("z",)) == (True, p)


def _chain(detect):
    # Skeleton a - b - c - d: the unshielded triples (a, b, c) and (b, c, d) both read as
    # v-structures and conflict on b - c; the first applied wins.
    adjacent = {frozenset(e) for e in (("a", "b"), ("b", "c"), ("c", "d"))}
    return orient(["a", "b", "c", "d"], adjacent, {}, Knowledge(), detect=detect)


def test_v_structures_tied_in_p_apply_in_node_order():
    s = _chain(lambda x, z, y: (True, 0.5))
    # z = b comes first in node order: a -> b <- c; then b -> c <- d is skipped (c -> b is set).
    assert set(s.arcs) == {("a", "b"), ("c", "b")}
    assert s.undirected == [("c", "d")]


def test_v_structures_apply_by_increasing_p():
    # The triple at c has the smaller largest p-value: it goes first.
    s = _chain(lambda x, z, y: (True, 0.01 if z == "c" else 0.02))
    assert set(s.arcs) == {("b", "c"), ("d", "c")}
    assert s.undirected == [("a", "b")]


def test_two_bins_are_the_fewest():
    assert LearnParams(bins={"xOff": 2}).bins == {"xOff": 2}
    with pytest.raises(ValueError, match="bins.xOff must be at least 2"):
        LearnParams(bins={"xOff": 1})


def test_the_cv_seed_deals_rows_to_other_folds():
    a, b = fold_of_rows(1, 10, 0, 1000), fold_of_rows(2, 10, 0, 1000)
    assert not np.array_equal(a, b)
    assert np.array_equal(a, fold_of_rows(1, 10, 0, 1000))
    # Each block of 10 rows is dealt one row to each fold, whatever the seed.
    for f in (a, b):
        assert all(sorted(f[i : i + 10]) == list(range(10)) for i in range(0, 1000, 10))
    # A row's fold does not depend on where the batch starts.
    assert np.array_equal(fold_of_rows(1, 10, 37, 100), a[37:137])


def test_the_cv_seed_of_the_learn_params_reaches_the_folds():
    from pipeline.causal.data import encode_table, frame_source
    from tests.planted import cube_frame

    spec = load_task("cube_stacking")
    df = cube_frame(400)
    counts = [encode_table(frame_source(df), spec, LearnParams(cv={"folds": 5, "seed": s})).counts for s in (1, 2)]
    # The fold axis holds each fold's counts: same totals, other rows in each fold.
    assert np.array_equal(counts[0].sum(axis=0), counts[1].sum(axis=0))
    assert not np.array_equal(counts[0], counts[1])


def test_a_value_on_a_physical_range_bound_is_inside():
    spec = load_task("cube_stacking")  # xOff: physical range [-0.15, 0.15] m
    assert parse_assignments(spec, ["xOff=0.15"]) == {"xOff": 0.15}
    assert parse_assignments(spec, ["xOff=-0.15"]) == {"xOff": -0.15}
    for x in ("0.1500001", "-0.1500001"):
        with pytest.raises(QueryError, match="outside the physically plausible range"):
            parse_assignments(spec, [f"xOff={x}"])


def test_an_ingested_value_on_a_physical_range_bound_is_inside():
    from pipeline.ingest import _number

    v = load_task("cube_stacking").variable("dropOff")  # physical range [0.0, 0.3] m
    assert _number(v, "0.0") == (0.0, None) and _number(v, "0.3") == (0.3, None)
    assert _number(v, "0.31")[0] is None and "outside the physical range" in _number(v, "0.31")[1]
    assert _number(v, "-0.001")[0] is None


def test_a_not_attempted_action_is_its_own_state_with_its_own_rows():
    from pipeline.causal.data import encode_table, frame_source
    from pipeline.tasks import ABSENT, ACTION_SUCCESS
    from tests.tower_planted import tower_frame

    spec = load_task("cube_tower")
    df = tower_frame(6000, seed=1)
    enc = encode_table(frame_source(df), spec, LearnParams(cv={"folds": 0}))
    # xOff_2 is null exactly where action 1 did not succeed: those rows are the state ABSENT.
    assert enc.states["xOff_2"][-1] == ABSENT and ABSENT not in enc.states["xOff_1"]
    axis = 1 + enc.nodes.index("xOff_2")
    per_state = enc.counts.sum(axis=tuple(i for i in range(enc.counts.ndim) if i != axis))
    not_attempted = int((df["onTop_1"] != ACTION_SUCCESS).sum())
    assert 0 < not_attempted < len(df) == enc.n_rows
    assert per_state[-1] == not_attempted
    assert per_state[:-1].sum() == len(df) - not_attempted and per_state[:-1].min() > 0


def test_smaller_takes_the_second_list_on_a_tie():
    from pipeline.causal.gs import smaller

    a, b = ["x"], ["y"]
    assert smaller(a, b) is b and smaller(["x", "z"], b) is b and smaller(a, ["y", "z"]) is a


def test_blankets_are_made_symmetric_by_and():
    from pipeline.causal.gs import symmetric

    sets = {"a": ["b", "c"], "b": ["a"], "c": [], "d": ["a"]}
    assert symmetric(sets, ["a", "b", "c", "d"]) == {"a": ["b"], "b": ["a"], "c": [], "d": []}


def test_all_subsets_stop_at_the_first_independence_and_report_the_largest_p():
    # x, y given z: p about 0.03 (TABLE). Given z and w, where w splits every cell in two
    # halves, G is the same and its dof doubles: a larger p. Subsets are tried in size order.
    t4 = np.stack([TABLE / 2, TABLE / 2], axis=-1)
    m = Marginals(t4, ["x", "y", "z", "w"])
    p, p_zw = g_test(TABLE).p_value, g_test(t4).p_value
    assert p < p_zw < 0.5
    # Independent given {z} already: stops there.
    assert all_subsets_test(CITester(m, alpha=0.01), "x", "y", ["w"], fixed=("z",)) == (True, pytest.approx(p))
    # Dependent given {z}, independent given {z, w}: the largest p seen is p_zw.
    assert all_subsets_test(CITester(m, alpha=p), "x", "y", ["w"], fixed=("z",)) == (True, pytest.approx(p_zw))
    # Dependent given both: no separation, the largest p seen still reported.
    assert all_subsets_test(CITester(m, alpha=p_zw), "x", "y", ["w"], fixed=("z",)) == (False, pytest.approx(p_zw))


# -- discretization: printing, bounds, the errors' numbers ---------------------------------------


def test_intervals_print_in_cm_to_a_tenth():
    from pipeline.causal.discretize import Intervals

    iv = Intervals("z", (-0.0001, 0.1, 0.0125 + 0.1, 0.25), ("z1", "z2", "z3"))
    # -0.01 cm rounds to 0 (not "-0"); 0.1 m is 10 cm exactly; 11.25 cm prints 11.2 (a tenth,
    # round half to even of 11.25 in binary: 11.2).
    assert iv.describe() == "z1: [0, 10], z2: (10, 11.2], z3: (11.2, 25]"
    assert iv.printed_unit == "cm"
    # A unit without a print conversion prints as it is.
    s = Intervals("scalingFactor", (0.4, 0.55, 1.0), ("s1", "s2"), unit="1")
    assert s.describe() == "s1: [0.4, 0.6], s2: (0.6, 1]" and s.printed_unit == "1"


def test_values_on_the_trained_bounds_are_inside():
    from pipeline.causal.discretize import Intervals

    iv = Intervals("x", (0.0, 1.0, 2.0), ("x1", "x2"))
    idx, outside = iv.codes(np.array([0.0, 1.0, 2.0, -1e-9, 2.0 + 1e-9]))
    assert idx.tolist() == [0, 0, 1, 0, 1] and outside.tolist() == [False, False, False, True, True]
    assert iv.index(2.0) == (1, False) and iv.index(0.0) == (0, False)


def test_edges_must_increase_strictly():
    from pipeline.causal.discretize import Intervals
    from pipeline.errors import ModelError

    for edges in ((0.0, 0.0, 1.0), (0.0, 1.0, 1.0), (0.0, 2.0, 1.0, 3.0)):
        with pytest.raises(ModelError, match="edges are not increasing"):
            Intervals("x", edges, tuple(f"x{i}" for i in range(1, len(edges))))


def test_the_discretization_errors_give_their_numbers():
    from pipeline.causal.discretize import exact_breaks, make_intervals
    from pipeline.errors import ModelError

    with pytest.raises(ModelError, match=r"not distinct \(\[0\.123457, 0\.123457, 0\.5, 1\.0\]\): too many equal values "
                                         r"for 3 intervals"):
        make_intervals("dropOff", np.array([0.1234567, 0.1234567, 0.5, 1.0]), "z")
    with pytest.raises(ModelError, match="no values to discretize"):
        exact_breaks(np.array([]), 3)
