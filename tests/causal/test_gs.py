"""Grow-Shrink from counts: the G test by hand, orientation rules, background knowledge,
and planted-truth recovery of the paper's two graphs at 100k rows."""

import numpy as np
import pandas as pd
import pytest
from scipy.stats import chi2, chi2_contingency

from pipeline.causal.citest import g_test
from pipeline.causal.counts import Marginals, bincount_cells, fold_of_rows
from pipeline.causal.gs import Knowledge, check_acyclic, grow_shrink, orient
from pipeline.causal.model import fit_model
from pipeline.causal.params import LearnParams
from pipeline.errors import ModelError, ParamsError
from pipeline.tasks import load_task, parse_task
from planted import CUBE_TRUTH, SPHERE_TRUTH, cube_frame, sphere_frame


def test_g_test_by_hand():
    t = np.array([[10, 20], [30, 40]])
    n = t.sum()
    e = t.sum(1, keepdims=True) * t.sum(0, keepdims=True) / n
    g = 2 * np.sum(t * np.log(t / e))
    r = g_test(t)
    assert r.statistic == pytest.approx(g, rel=1e-12)
    assert r.statistic == pytest.approx(chi2_contingency(t, correction=False, lambda_="log-likelihood")[0], rel=1e-12)
    assert r.dof == 1 and r.p_value == pytest.approx(chi2.sf(g, 1))


def test_conditional_g_is_the_sum_over_strata_and_dof_as_bnlearn():
    rng = np.random.default_rng(0)
    t = rng.integers(1, 50, size=(3, 2, 4))
    r = g_test(t)
    per = sum(g_test(t[:, :, k]).statistic for k in range(4))
    assert r.statistic == pytest.approx(per, rel=1e-12)
    assert r.dof == (3 - 1) * (2 - 1) * 4


def test_marginals_of_the_joint_table():
    codes = [np.array([0, 1, 1, 2]), np.array([1, 0, 1, 1]), np.array([0, 0, 0, 1])]
    joint = bincount_cells(codes, (3, 2, 2))
    m = Marginals(joint, ["a", "b", "c"])
    assert m.of(["a"]).tolist() == [1, 2, 1]
    assert m.of(["b", "a"]).tolist() == [[0, 1, 0], [1, 1, 1]]
    assert m.n == 4


def test_folds_are_balanced_and_independent_of_batching():
    whole = fold_of_rows(7, 10, 0, 1003)
    parts = np.concatenate([fold_of_rows(7, 10, 0, 337), fold_of_rows(7, 10, 337, 600), fold_of_rows(7, 10, 937, 66)])
    assert whole.tolist() == parts.tolist()
    sizes = np.bincount(whole, minlength=10)
    assert sizes.max() - sizes.min() <= 1
    assert not np.array_equal(whole, fold_of_rows(8, 10, 0, 1003))


def test_v_structure_then_meek_r1():
    # a - b - c with a, c separated by {} -> a -> b <- c; then b - d, d not adjacent to a: b -> d.
    adj = {frozenset(e) for e in [("a", "b"), ("c", "b"), ("b", "d")]}
    sep = {frozenset(("a", "c")): set(), frozenset(("a", "d")): {"b"}, frozenset(("c", "d")): {"b"}}
    s = orient(["a", "b", "c", "d"], adj, sep, Knowledge())
    assert s.arcs == {("a", "b"): "v-structure", ("c", "b"): "v-structure", ("b", "d"): "meek"}
    assert s.undirected == []


def test_no_v_structure_when_middle_separates():
    adj = {frozenset(e) for e in [("a", "b"), ("c", "b")]}
    s = orient(["a", "b", "c"], adj, {frozenset(("a", "c")): {"b"}}, Knowledge())
    assert s.arcs == {} and s.undirected == [("a", "b"), ("b", "c")]


def test_knowledge_sink_roots_forbidden_required():
    adj = {frozenset(e) for e in [("o", "a"), ("a", "b"), ("r", "b"), ("r", "s")]}
    k = Knowledge(sink="o", roots=("r", "s"), forbidden=(("b", "c"),), required=(("c", "b"),))
    s = orient(["a", "b", "c", "r", "s", "o"], adj, {}, k)
    assert s.arcs[("a", "o")] == "knowledge"
    assert s.arcs[("r", "b")] == "knowledge"
    assert s.arcs[("c", "b")] == "required"
    assert ("r", "s") in s.removed and ("r", "s") not in s.arcs and ("s", "r") not in s.arcs
    with pytest.raises(ParamsError, match="c -> b"):
        orient(["b", "c"], set(), {}, Knowledge(forbidden=(("c", "b"),), required=(("c", "b"),)))


def test_cycle_is_named():
    with pytest.raises(ModelError, match="a -> b -> c -> a"):
        check_acyclic(["a", "b", "c"], [("a", "b"), ("b", "c"), ("c", "a")])


@pytest.fixture(scope="module")
def sphere_model():
    return fit_model(sphere_frame(100_000, seed=11), load_task("sphere_dropping"))


def test_planted_sphere_graph_recovered_exactly(sphere_model):
    assert set(sphere_model.edges) == SPHERE_TRUTH
    assert sphere_model.parents("contColor") == [] and not any("contColor" in e for e in sphere_model.edges)


def test_planted_cube_graph_recovered_exactly():
    m = fit_model(cube_frame(100_000, seed=5), load_task("cube_stacking"))
    assert set(m.edges) == CUBE_TRUTH


def test_background_knowledge_holds(sphere_model):
    spec = sphere_model.spec
    assert all(a != "inCont" for a, _ in sphere_model.edges)
    for v in spec.model_variables:
        if v.randomized:
            assert sphere_model.parents(v.name) == []


def _chain_spec():
    # a and b measured (not randomized); the outcome depends on b; a - b cannot be oriented.
    return parse_task({
        "name": "chain", "scene": "none", "bodies": [],
        "outcome": {"name": "ok", "goal": [True]},
        "variables": [
            {"name": "a", "kind": "categorical", "categories": ["u", "v"], "sample": {"measured": "m"}},
            {"name": "b", "kind": "categorical", "categories": ["u", "v"], "sample": {"measured": "m"}},
        ],
    })


def _chain_frame(n=20_000, seed=0):
    rng = np.random.default_rng(seed)
    a = rng.integers(0, 2, n)
    b = np.where(rng.uniform(size=n) < 0.8, a, 1 - a)
    ok = rng.uniform(size=n) < np.where(b == 1, 0.8, 0.3)
    return pd.DataFrame({"a": np.array(["u", "v"])[a], "b": np.array(["u", "v"])[b], "ok": ok})


def test_undirected_arc_names_the_orient_param():
    with pytest.raises(ModelError, match=r"a - b.*learn\.tasks\.chain\.orient.*\[a, b\] or \[b, a\]"):
        fit_model(_chain_frame(), _chain_spec())


def test_orient_param_directs_it_and_marks_it_hand_oriented():
    m = fit_model(_chain_frame(), _chain_spec(), LearnParams(orient=[("b", "a")]))
    assert set(m.edges) == {("b", "a"), ("b", "ok")}
    assert m.hand_oriented == [("b", "a")]


def test_forbidding_both_directions_removes_the_edge():
    m = fit_model(_chain_frame(), _chain_spec(), LearnParams(forbidden=[("a", "b"), ("b", "a")]))
    assert set(m.edges) == {("b", "ok")}
    assert m.training["removed_by_knowledge"] == [["a", "b"]]


def test_unknown_names_in_params_are_rejected():
    with pytest.raises(ParamsError, match="zz"):
        fit_model(_chain_frame(), _chain_spec(), LearnParams(orient=[("zz", "a")]))


def test_a_function_of_a_randomized_variable_becomes_its_deterministic_child():
    # As in simulation: the curvature is a function of the container type.
    df = sphere_frame(30_000, seed=8)
    df["contCurvature"] = df["contType"].map({"Glass": "None", "Plate": "Low", "Bowl": "High"})
    m = fit_model(df, load_task("sphere_dropping"))
    assert m.arc_origin[("contType", "contCurvature")] == "deterministic"
    assert m.parents("contCurvature") == ["contType"]
    assert {("contType", "contSize"), ("contType", "contHeight")} <= set(m.edges)
    p = m.p_by_category()
    assert p["contCurvature"]["High"] == pytest.approx(p["contType"]["Bowl"], abs=1e-12)


@pytest.mark.parametrize("make,task,truth", [(cube_frame, "cube_stacking", CUBE_TRUTH), (sphere_frame, "sphere_dropping", SPHERE_TRUTH)])
def test_pc_stable_from_the_same_counts_recovers_the_planted_graphs(make, task, truth):
    m = fit_model(make(100_000, seed=3), load_task(task), LearnParams(algorithm="pc"))
    assert set(m.edges) == truth


# --- bnlearn's gs rules (R/backend-indep.R: neighbour, vstruct.detect, vstruct.apply) -------
class ScriptedTester:
    """A CITester whose independences are given by hand: (x, y, conditioning set) -> p."""

    def __init__(self, independent: dict, alpha: float = 0.05) -> None:
        self.alpha = alpha
        self.ind = {(frozenset(k[:2]), frozenset(k[2])): p for k, p in independent.items()}
        self.cache: dict = {}

    def p(self, x, y, z) -> float:
        key = (frozenset((x, y)), frozenset(z))
        self.cache[key] = p = self.ind.get(key, 0.001)
        return p

    def independent(self, x, y, z) -> bool:
        return self.p(x, y, z) > self.alpha


def test_neighbourhood_tie_tests_both_blankets():
    # MB(x) - {y} = {a}, MB(y) - {x} = {b}: same size. Only {b} separates x and y.
    from pipeline.causal.gs import neighbourhood, symmetric

    mbs = {"x": ["y", "a"], "y": ["x", "b"], "a": ["x"], "b": ["y"]}
    t = ScriptedTester({("x", "y", ("b",)): 0.6})
    nb = {n: neighbourhood(t, n, mbs, [], set()) for n in mbs}
    # x's pass tests MB(y) - {x} (bnlearn's smaller() returns its second argument on a tie)
    assert "y" not in nb["x"] and "x" in nb["y"]
    assert "y" not in symmetric(nb, list(mbs))["x"]  # filter AND: either pass removes it
    # with {a} as the separator instead, y's pass removes it
    t = ScriptedTester({("x", "y", ("a",)): 0.6})
    nb = {n: neighbourhood(t, n, mbs, [], set()) for n in mbs}
    assert "y" in nb["x"] and "x" not in nb["y"]


def test_neighbourhood_of_a_single_candidate_is_kept_untested_and_forbidden_pairs_dropped():
    from pipeline.causal.gs import neighbourhood

    t = ScriptedTester({("x", "y", ()): 0.9})
    assert neighbourhood(t, "x", {"x": ["y"], "y": ["x"]}, [], set()) == ["y"]
    mbs = {"x": ["y", "a"], "y": ["x"], "a": ["x"]}
    assert neighbourhood(ScriptedTester({}), "x", mbs, [], {("x", "a"), ("a", "x")}) == ["y"]


def test_vstructure_conditions_on_the_middle_node_and_takes_the_second_blanket_on_a_tie():
    from pipeline.causal.gs import vstructure_test

    # x - z - y; MB(x) - {z, y} = {a}, MB(y) - {z, x} = {b}
    mbs = {"x": ["z", "y", "a"], "y": ["z", "x", "b"]}
    # dependent given {z} and {z, b}; independent given {z, a}: bnlearn tests {b}: v-structure
    is_v, p = vstructure_test(ScriptedTester({("x", "y", ("z", "a")): 0.5}), mbs)("x", "z", "y")
    assert is_v and p == pytest.approx(0.001)
    is_v, _ = vstructure_test(ScriptedTester({("x", "y", ("z", "b")): 0.5}), mbs)("x", "z", "y")
    assert not is_v
    # x independent of y given z alone: no v-structure, whatever the blankets
    assert not vstructure_test(ScriptedTester({("x", "y", ("z",)): 0.3}), mbs)("x", "z", "y")[0]
    # x, y marginally independent does not make a v-structure: z is always in the set
    assert vstructure_test(ScriptedTester({("x", "y", ()): 0.9}), mbs)("x", "z", "y")[0]


def test_conflicting_vstructures_apply_by_increasing_p_value():
    # a - b - c - d: a -> b <- c and b -> c <- d disagree on b - c; the lower p wins.
    adj = {frozenset(e) for e in [("a", "b"), ("b", "c"), ("c", "d")]}
    for p_abc, p_bcd, winner in [(0.001, 0.01, ("c", "b")), (0.01, 0.001, ("b", "c"))]:
        ps = {("a", "b", "c"): p_abc, ("b", "c", "d"): p_bcd}
        s = orient(["a", "b", "c", "d"], adj, {}, Knowledge(), detect=lambda x, z, y: ((x, z, y) in ps, ps.get((x, z, y), 1.0)))
        assert s.arcs[winner] == "v-structure" and winner[::-1] not in s.arcs
    # the last one: b -> c <- d applied, a -> b <- c skipped (c -> b is no longer possible)
    assert s.arcs == {("b", "c"): "v-structure", ("d", "c"): "v-structure"} and s.undirected == [("a", "b")]


def test_pure_data_run_recovers_the_planted_sphere_cpdag_where_the_old_rule_did_not():
    # Knowledge off: only the data. The planted graph's equivalence class has the four
    # arcs into inCont (v-structures: xOff, yOff, contSize, contHeight pairwise unshielded)
    # and contType's three edges undirected. The rule that only tested pairs in each other's
    # Markov blanket turned inCont -> contHeight and pointed arcs into contType (randomized).
    from pipeline.causal.counts import Marginals
    from pipeline.causal.data import encode_table, frame_source
    from pipeline.causal.model import knowledge_of

    spec = load_task("sphere_dropping")
    params = LearnParams(knowledge=False, cv={"folds": 0})
    df = sphere_frame(30_000, seed=0)
    cols = ["trial_id", "source", *spec.model_nodes]
    enc = encode_table(frame_source(df[cols], params.batch_size), spec, params, "planted")
    k = knowledge_of(spec, params)
    assert k.sink is None and k.roots == ()
    s = grow_shrink(Marginals(enc.total, enc.nodes), enc.nodes, k, 0.05)
    assert set(s.arcs) == {(v, "inCont") for v in ("xOff", "yOff", "contSize", "contHeight")}
    assert set(s.arcs.values()) == {"v-structure"}
    assert set(s.undirected) == {("contType", "contSize"), ("contType", "contHeight"), ("contType", "contCurvature")}


def test_knowledge_false_is_a_learn_param_and_defaults_on():
    assert LearnParams().knowledge is True
    spec = load_task("sphere_dropping")
    from pipeline.causal.model import knowledge_of

    k = knowledge_of(spec, LearnParams(forbidden=[("xOff", "yOff")]))
    assert k.sink == "inCont" and "xOff" in k.roots
    k = knowledge_of(spec, LearnParams(knowledge=False, forbidden=[("xOff", "yOff")]))
    assert k.sink is None and k.roots == () and k.forbidden == (("xOff", "yOff"),)
