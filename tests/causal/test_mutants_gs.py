"""Grow-Shrink's steps the broader tests let through, each on a hand-built count table or
skeleton: the shrink phase of a Markov blanket, the rows a functional relation needs, Meek's
fourth rule, the edges knowledge removed, the default alpha and the test count.

The count tables are exact expected counts of a planted distribution (floats), so every
planted independence has G = 0 (p = 1) and every planted dependence a p-value far below alpha.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from pipeline.causal.citest import g_test
from pipeline.causal.counts import Marginals
from pipeline.causal.gs import CITester, Knowledge, deterministic_children, grow_shrink, markov_blanket, orient


def exact_table(names: list[str], p_of, n: float = 10_000.0) -> Marginals:
    """Binary variables `names`; cell counts n * p_of(dict of states)."""
    t = np.zeros((2,) * len(names))
    for cell in itertools.product((0, 1), repeat=len(names)):
        t[cell] = n * p_of(dict(zip(names, cell)))
    return Marginals(t, list(names))


def bern(p1: float, v: int) -> float:
    return p1 if v else 1.0 - p1


def chain(s: dict) -> float:
    # y -> m -> x: x is independent of y given m.
    return 0.5 * bern(0.8 if s["y"] else 0.2, s["m"]) * bern(0.8 if s["m"] else 0.2, s["x"])


def test_the_shrink_phase_drops_a_member_the_later_ones_screen_off():
    m = exact_table(["y", "m", "x"], chain)
    t = CITester(m, alpha=0.05)
    assert t.p("x", "y", ["m"]) == pytest.approx(1.0) and t.p("x", "y", []) < 1e-9
    # Grow scans y first (dependent on x marginally) and then m; shrink drops y (x _|_ y | m).
    assert markov_blanket(t, "x", ["y", "m", "x"]) == ["m"]
    # A whitelisted member stays whatever the tests say.
    assert markov_blanket(t, "x", ["y", "m", "x"], whitelisted=["y"]) == ["y", "m"]
    # y's blanket is {m}; whitelisted, x is in it from the start (grow would not add it).
    assert markov_blanket(t, "y", ["y", "m", "x"]) == ["m"]
    assert markov_blanket(t, "y", ["y", "m", "x"], whitelisted=["x"]) == ["x", "m"]


def test_the_default_alpha_is_five_percent():
    # G = 2 (2*30 log(30/25) + 2*20 log(20/25)) = 4.03 on 1 dof: p = 0.045.
    m = Marginals(np.array([[30.0, 20.0], [20.0, 30.0]]), ["x", "y"])
    p = g_test(m.of(["x", "y"])).p_value
    assert p == pytest.approx(0.0448, abs=5e-4)
    assert grow_shrink(m, ["x", "y"], Knowledge()).undirected == [("x", "y")]
    assert grow_shrink(m, ["x", "y"], Knowledge(), alpha=0.04).undirected == []
    # G = 2 (2*28 log(28/25) + 2*22 log(22/25)) = 1.44: p = 0.23, independent at the default.
    m = Marginals(np.array([[28.0, 22.0], [22.0, 28.0]]), ["x", "y"])
    assert g_test(m.of(["x", "y"])).p_value == pytest.approx(0.230, abs=1e-3)
    assert grow_shrink(m, ["x", "y"], Knowledge()).undirected == []
    assert grow_shrink(m, ["x", "y"], Knowledge(), alpha=0.25).undirected == [("x", "y")]


def test_a_structure_from_a_skeleton_alone_ran_no_tests():
    s = orient(["a", "b"], {frozenset(("a", "b"))}, {}, Knowledge())
    assert s.n_tests == 0
    m = Marginals(np.array([[30.0, 20.0], [20.0, 30.0]]), ["x", "y"])
    # MB(x): x vs y given {}; MB(y): the same test (cached); the neighbourhoods have one candidate.
    assert grow_shrink(m, ["x", "y"], Knowledge()).n_tests == 1


def _function_table(n_rows: int) -> Marginals:
    # y is a function of x (y = x), 2 x 2 cells: a functional pair needs 10 rows per cell, 40.
    return Marginals(np.array([[n_rows - n_rows // 2, 0], [0, n_rows // 2]]), ["x", "y"])


def test_a_functional_relation_needs_ten_rows_per_cell():
    assert deterministic_children(_function_table(40), ["x", "y"], Knowledge()) == {"y": "x"}
    assert deterministic_children(_function_table(39), ["x", "y"], Knowledge()) == {}


def test_a_constant_is_no_deterministic_child():
    # y takes one state only: trivially a function of x, but not a child the data shows.
    m = Marginals(np.array([[50, 0], [50, 0]]), ["x", "y"])
    assert deterministic_children(m, ["x", "y"], Knowledge()) == {}


def _r4(with_xd: bool):
    # d -> c -> y (knowledge: c -> d and y -> c forbidden), x - c, x - y, and x - d or not.
    edges = [("d", "c"), ("c", "y"), ("x", "c"), ("x", "y")] + ([("x", "d")] if with_xd else [])
    k = Knowledge(forbidden=(("c", "d"), ("y", "c")))
    return orient(["c", "d", "x", "y"], {frozenset(e) for e in edges}, {}, k, detect=lambda x, z, y: (False, 1.0))


def test_meek_rule_four_directs_x_to_y():
    # x - d, d -> c -> y, x adjacent to c, d not adjacent to y: x -> y (R1-R3 do not apply).
    s = _r4(with_xd=True)
    assert s.arcs == {("d", "c"): "knowledge", ("c", "y"): "knowledge", ("x", "y"): "meek"}
    assert s.undirected == [("c", "x"), ("d", "x")]


def test_meek_rule_four_needs_the_edge_x_d():
    # Without x - d, R1 directs c -> x (d -> c, d not adjacent to x) and nothing directs x - y.
    s = _r4(with_xd=False)
    assert s.arcs == {("d", "c"): "knowledge", ("c", "y"): "knowledge", ("c", "x"): "meek"}
    assert s.undirected == [("x", "y")]


def collider(s: dict) -> float:
    # x, w1, w2 independent fair coins, y a noisy OR of the three.
    on = s["x"] + s["w1"] + s["w2"]
    return 0.125 * bern(0.7 if on else 0.3, s["y"])


def test_an_edge_knowledge_removes_is_reported_after_testing_the_smaller_blanket():
    nodes = ["x", "w1", "w2", "y"]
    m = exact_table(nodes, collider, n=2000.0)
    k = Knowledge(forbidden=(("x", "y"), ("y", "x")))
    # Dependent given every subset, and none of the p-values 0 (the largest is what is read).
    ps = [CITester(m, 0.05).p("x", "y", z) for z in ([], ["w1"], ["w2"], ["w1", "w2"])]
    assert 0.0 < min(ps) and max(ps) < 1e-5
    s = grow_shrink(m, nodes, k)
    # MB(x) = {y, w1, w2} (y and its other parents); x - y dependent given every subset of {w1, w2}.
    assert sorted(s.markov_blankets["x"]) == ["w1", "w2", "y"]
    assert s.removed == [("x", "y")]
    assert ("x", "y") not in s.arcs and ("y", "x") not in s.arcs


def test_the_shrink_phase_restarts_its_scan_after_each_removal():
    # y1 -> m <- y2, m -> x: grow adds y1, y2, m; shrink drops y1, then (scan restarted) y2.
    def p_of(s):
        pm = 0.9 if s["y1"] + s["y2"] else 0.1
        return 0.25 * bern(pm, s["m"]) * bern(0.8 if s["m"] else 0.2, s["x"])

    nodes = ["y1", "y2", "m", "x"]
    t = CITester(exact_table(nodes, p_of), alpha=0.05)
    assert markov_blanket(t, "x", nodes) == ["m"]


def _pair_table(rows: list[tuple], names: list[str], per_row: int = 200) -> Marginals:
    """Counts of the listed state combinations, `per_row` each."""
    shape = tuple(max(r[i] for r in rows) + 1 for i in range(len(names)))
    t = np.zeros(shape, dtype=np.int64)
    for r in rows:
        t[r] += per_row
    return Marginals(t, names)


# y = (x > 0): y is a function of x, x is not one of y.
THREE_TO_TWO = [(0, 0), (1, 1), (2, 1)]


def test_a_many_to_one_function_is_a_child_whatever_the_node_order():
    assert deterministic_children(_pair_table(THREE_TO_TWO, ["x", "y"]), ["x", "y"], Knowledge()) == {"y": "x"}
    # The child listed before its parent: found all the same (the scan goes past y itself).
    assert deterministic_children(_pair_table(THREE_TO_TWO, ["x", "y"]), ["y", "x"], Knowledge()) == {"y": "x"}


def test_no_deterministic_child_is_randomized_the_outcome_or_forbidden():
    m = _pair_table(THREE_TO_TWO, ["x", "y"])
    assert deterministic_children(m, ["y", "x"], Knowledge(roots=("y",))) == {}
    assert deterministic_children(m, ["y", "x"], Knowledge(sink="y")) == {}
    # The outcome is no parent either.
    assert deterministic_children(m, ["y", "x"], Knowledge(sink="x")) == {}
    assert deterministic_children(m, ["y", "x"], Knowledge(forbidden=(("x", "y"),))) == {}


def test_a_deterministic_child_is_no_parent_of_another():
    # y = (x > 0), w = y (one-to-one with y): w's parent is x, not the deterministic child y.
    rows = [(0, 0, 0), (1, 1, 1), (2, 1, 1)]
    m = _pair_table(rows, ["x", "y", "w"])
    assert deterministic_children(m, ["y", "w", "x"], Knowledge()) == {"y": "x", "w": "x"}


def test_a_deterministic_child_takes_the_first_parent_in_node_order():
    # y = (x1 > 0) = (x2 > 0), x1 and x2 no functions of each other: y's parent is x1.
    rows = [(0, 0, 0), (1, 1, 1), (1, 2, 1), (2, 1, 1), (2, 2, 1)]
    m = _pair_table(rows, ["x1", "x2", "y"])
    assert deterministic_children(m, ["x1", "x2", "y"], Knowledge()) == {"y": "x1"}
    assert deterministic_children(m, ["x2", "x1", "y"], Knowledge()) == {"y": "x2"}


def test_edges_list_by_parent_then_child_in_node_order():
    from pipeline.causal.gs import Structure

    s = Structure(nodes=["a", "b", "c"], arcs={("b", "c"): "meek", ("a", "c"): "meek", ("b", "a"): "meek"})
    assert s.edges == [("a", "c"), ("b", "a"), ("b", "c")]
    assert s.parents("c") == ["a", "b"]


def test_sepset_triples_without_a_p_value_sort_as_p_zero():
    from pipeline.causal.gs import sepset_test

    # a - b - c - d; a, c separated by {} (p 0.0 given), b, d by {} (no p given: 0): a tie, so
    # node order: the triple at b first, a -> b <- c; b -> c <- d then conflicts and is skipped.
    adjacent = {frozenset(e) for e in (("a", "b"), ("b", "c"), ("c", "d"))}
    sep = {frozenset(("a", "c")): set(), frozenset(("b", "d")): set()}
    s = orient(["a", "b", "c", "d"], adjacent, sep, Knowledge(), detect=sepset_test(sep, {frozenset(("a", "c")): 0.0}))
    assert set(s.arcs) == {("a", "b"), ("c", "b")}


def test_a_shielded_triple_is_no_v_structure():
    # A triangle: every pair adjacent (undirected, or directed by knowledge): nothing to detect.
    calls = []

    def detect(x, z, y):
        calls.append((x, z, y))
        return True, 0.5

    tri = {frozenset(e) for e in (("a", "b"), ("b", "c"), ("a", "c"))}
    s = orient(["a", "b", "c"], tri, {}, Knowledge(), detect=detect)
    assert calls == [] and s.arcs == {} and s.undirected == [("a", "b"), ("a", "c"), ("b", "c")]
    s = orient(["a", "b", "c"], tri, {}, Knowledge(forbidden=(("c", "a"),)), detect=detect)
    assert calls == [] and s.arcs == {("a", "c"): "knowledge"} and s.undirected == [("a", "b"), ("b", "c")]


def test_only_the_unshielded_triples_are_tested():
    calls = []

    def detect(x, z, y):
        calls.append((x, z, y))
        return False, 1.0

    # a - b - c, d alone: the one unshielded triple is (a, b, c).
    s = orient(["a", "b", "c", "d"], {frozenset(("a", "b")), frozenset(("b", "c"))}, {}, Knowledge(), detect=detect)
    assert calls == [("a", "b", "c")] and s.arcs == {}


def test_meek_runs_until_nothing_changes():
    # x -> y <- z (a v-structure), y - m, m - a. Edges are visited in name order: a - m first,
    # when nothing directs it yet; then y -> m (R1); a second sweep gives m -> a (R1).
    adjacent = {frozenset(e) for e in (("x", "y"), ("z", "y"), ("y", "m"), ("m", "a"))}
    s = orient(["x", "z", "y", "m", "a"], adjacent, {}, Knowledge(),
               detect=lambda x, z, y: ((x, z, y) == ("x", "y", "z"), 0.01))
    assert s.arcs == {("x", "y"): "v-structure", ("z", "y"): "v-structure", ("y", "m"): "meek", ("m", "a"): "meek"}
    assert s.undirected == []


def test_a_skipped_v_structure_does_not_stop_the_later_ones():
    # Conflict: a -> b <- c first (p 0.001), then b -> c <- d is skipped; e -> f <- g (p 0.5) still applies.
    edges = [("a", "b"), ("b", "c"), ("c", "d"), ("e", "f"), ("f", "g")]
    ps = {("a", "b", "c"): 0.001, ("b", "c", "d"): 0.01, ("e", "f", "g"): 0.5}
    s = orient(list("abcdefg"), {frozenset(e) for e in edges}, {}, Knowledge(),
               detect=lambda x, z, y: ((x, z, y) in ps, ps.get((x, z, y), 1.0)))
    assert s.arcs == {("a", "b"): "v-structure", ("c", "b"): "v-structure", ("e", "f"): "v-structure",
                      ("g", "f"): "v-structure"}
    assert s.undirected == [("c", "d")]  # c has no parent: R1 does not apply


def test_a_v_structure_that_closes_a_cycle_is_skipped_and_the_later_ones_apply():
    # z -> w -> x by knowledge; x -> z <- y would close x -> z -> w -> x: skipped.
    # p -> q <- r (larger p) applies after it.
    edges = [("x", "z"), ("y", "z"), ("z", "w"), ("w", "x"), ("p", "q"), ("q", "r")]
    k = Knowledge(forbidden=(("w", "z"), ("x", "w")))
    ps = {("x", "z", "y"): 0.001, ("p", "q", "r"): 0.5}
    s = orient(["x", "y", "z", "w", "p", "q", "r"], {frozenset(e) for e in edges}, {}, k,
               detect=lambda x, z, y: ((x, z, y) in ps, ps.get((x, z, y), 1.0)))
    assert ("x", "z") not in s.arcs and ("y", "z") not in s.arcs
    assert s.arcs[("p", "q")] == s.arcs[("r", "q")] == "v-structure"
    # Then R2 (z -> w -> x and z - x): z -> x; y - z stays.
    assert s.arcs[("z", "x")] == "meek" and s.undirected == [("y", "z")]


def test_meek_rule_four_looks_past_a_parent_not_adjacent_to_x():
    # As above with b -> y too (b not adjacent to x), listed before c among y's parents.
    edges = [("b", "y"), ("d", "c"), ("c", "y"), ("x", "c"), ("x", "y"), ("x", "d")]
    k = Knowledge(forbidden=(("y", "b"), ("c", "d"), ("y", "c")))
    s = orient(["b", "c", "d", "x", "y"], {frozenset(e) for e in edges}, {}, k, detect=lambda x, z, y: (False, 1.0))
    assert s.arcs == {("b", "y"): "knowledge", ("d", "c"): "knowledge", ("c", "y"): "knowledge", ("x", "y"): "meek"}
    assert s.undirected == [("c", "x"), ("d", "x")]


def test_a_shielded_pair_does_not_end_the_search_at_its_node():
    calls = []

    def detect(x, z, y):
        calls.append((x, z, y))
        return False, 1.0

    # a, b, c all adjacent to z; a - b adjacent: the pairs (a, c) and (b, c) are unshielded.
    edges = [("a", "z"), ("b", "z"), ("c", "z"), ("a", "b")]
    orient(["a", "b", "c", "z"], {frozenset(e) for e in edges}, {}, Knowledge(), detect=detect)
    assert [c for c in calls if c[1] == "z"] == [("a", "z", "c"), ("b", "z", "c")]


def test_meek_rule_three_directs_x_to_y():
    # c -> y <- d (a v-structure, c and d not adjacent), x - c, x - d, x - y: x -> y.
    edges = [("c", "y"), ("d", "y"), ("x", "c"), ("x", "d"), ("x", "y")]
    s = orient(["c", "d", "x", "y"], {frozenset(e) for e in edges}, {}, Knowledge(),
               detect=lambda x, z, y: ((x, z, y) == ("c", "y", "d"), 0.01))
    assert s.arcs == {("c", "y"): "v-structure", ("d", "y"): "v-structure", ("x", "y"): "meek"}
    assert s.undirected == [("c", "x"), ("d", "x")]
