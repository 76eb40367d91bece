"""The search's boundaries, on hand-built models that sit exactly on them.

Each model is a real CausalModel: its CPTs are maximum-likelihood estimates from hand-written
counts (pipeline.causal.parameters), saved as XMLBIF through pgmpy and loaded back, so every
probability is a count ratio such as 16/20 = 0.8 exactly, as a learned model's are. The three
cube variables have three intervals each; the colours are roots that the outcome ignores.

The boundaries pinned here: a solution needs P > epsilon (a neighbour at exactly epsilon is
not one, and a failure whose best reachable configuration is exactly epsilon is unreachable);
a configuration with exactly `min_support` training rows is supported; an ordered variable's
lower interval is tried before its higher one.
"""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.causal.counts import Marginals
from pipeline.causal.discretize import Intervals
from pipeline.causal.model import CausalModel
from pipeline.causal.parameters import estimate_cpt
from pipeline.explain.search import Explainer, SearchSettings
from pipeline.tasks import load_task

PARENTS = ("xOff", "yOff", "dropOff")
LABELS = {"xOff": ("x1", "x2", "x3"), "yOff": ("y1", "y2", "y3"), "dropOff": ("z1", "z2", "z3")}
EDGES = {"xOff": (-0.03, -0.01, 0.01, 0.03), "yOff": (-0.03, -0.01, 0.01, 0.03), "dropOff": (0.004, 0.036, 0.068, 0.1)}
COLOURS = ["Red", "Blue", "Green", "Orange"]
# Every configuration not listed in a test: 2 successes in 40 rows (P = 0.05, supported).
DEFAULT = (2, 40)


def hand_model(tmp_path, counts: dict[tuple[str, str, str], tuple[int, int]]) -> CausalModel:
    """The cube model whose onTop CPT is the MLE of `counts`: (x, y, z) -> (successes, rows)."""
    spec = load_task("cube_stacking")
    n = np.zeros((2, 3, 3, 3), dtype=np.int64)  # onTop (False, True), xOff, yOff, dropOff
    for x in range(3):
        for y in range(3):
            for z in range(3):
                key = (LABELS["xOff"][x], LABELS["yOff"][y], LABELS["dropOff"][z])
                ok, rows = counts.get(key, DEFAULT)
                n[1, x, y, z], n[0, x, y, z] = ok, rows - ok
    joint = Marginals(n, ["onTop", *PARENTS])
    cpts = {v: estimate_cpt(joint, v, []) for v in PARENTS}
    for c in ("colorUp", "colorDown"):
        cpts[c] = estimate_cpt(Marginals(np.full(4, 25), [c]), c, [])
    cpts["onTop"] = estimate_cpt(joint, "onTop", list(PARENTS))
    nodes = [*PARENTS, "colorUp", "colorDown", "onTop"]
    states = {**{v: list(LABELS[v]) for v in PARENTS}, "colorUp": COLOURS, "colorDown": COLOURS, "onTop": ["False", "True"]}
    model = CausalModel(
        spec=spec,
        nodes=nodes,
        state_names=states,
        intervals={v: Intervals(v, EDGES[v], LABELS[v]) for v in PARENTS},
        cpts=cpts,
        arc_origin={(p, "onTop"): "required" for p in PARENTS},
    )
    model.save(tmp_path / "model")
    return CausalModel.load(tmp_path / "model", spec)


def start(x: str, y: str, z: str) -> dict[str, str]:
    return {"xOff": x, "yOff": y, "dropOff": z, "colorUp": "Red", "colorDown": "Blue"}


def test_the_hand_built_model_holds_the_count_ratios_exactly(tmp_path):
    m = hand_model(tmp_path, {("x2", "y2", "z2"): (16, 20)})
    # The outcome CPT (what the search reads when every parent is given) holds 16/20 exactly
    # after the XMLBIF round trip; p_goal, a ratio of sums over the joint, is within rounding.
    parents, table = m.outcome_cpt()
    assert parents == list(PARENTS) and table[1, 1, 1] == 0.8 and table[0, 1, 1] == 0.05
    assert m.p_goal({"xOff": "x2", "yOff": "y2", "dropOff": "z2"}) == pytest.approx(0.8, abs=1e-12)
    assert m.support(config={"xOff": "x2", "yOff": "y2", "dropOff": "z2"}) == 20


def test_a_neighbour_at_exactly_epsilon_is_not_a_solution(tmp_path):
    # Failure (x1, y2, z2): 2/40. Its neighbour x2 has 16/20 = 0.8 = epsilon: not above it, so
    # the search goes one level deeper, to (x2, y2, z1): 36/40 = 0.9.
    m = hand_model(tmp_path, {("x2", "y2", "z2"): (16, 20), ("x2", "y2", "z1"): (36, 40)})
    ex = Explainer(m, SearchSettings(epsilon=0.8, min_support=20, priority=("dropOff", "xOff", "yOff")))
    r = ex.search(start("x1", "y2", "z2"))
    tie = [n for n in r.tree if n.parent == 0 and n.states["xOff"] == "x2"]
    assert len(tie) == 1 and tie[0].p == 0.8 and tie[0].supported and not tie[0].solution
    assert r.found and r.solution.depth == 2
    assert r.solution.states == start("x2", "y2", "z1") and r.solution.p == 0.9
    assert r.solution.changed == ("dropOff", "xOff") and r.others == ()


def test_best_reachable_at_exactly_epsilon_is_unreachable(tmp_path):
    # The best supported configuration anywhere is 16/20 = 0.8 (a 5/5 one has too few rows):
    # nothing can exceed epsilon, so nothing is searched and the best P is reported.
    m = hand_model(tmp_path, {("x2", "y2", "z2"): (16, 20), ("x3", "y3", "z3"): (5, 5)})
    ex = Explainer(m, SearchSettings(epsilon=0.8, min_support=20, priority=("dropOff", "xOff", "yOff")))
    r = ex.search(start("x1", "y2", "z2"))
    assert not r.found and r.stop_reason == "unreachable" and len(r.tree) == 1
    assert r.best_p == 0.8 and r.p_now == 0.05


def test_lower_interval_is_tried_before_the_higher(tmp_path):
    # From x2, both x1 (17/20 = 0.85) and x3 (18/20 = 0.9) are solutions at depth 1. The first
    # in breadth-first order is the lower interval, although the higher is more probable.
    m = hand_model(tmp_path, {("x1", "y2", "z2"): (17, 20), ("x3", "y2", "z2"): (18, 20)})
    ex = Explainer(m, SearchSettings(epsilon=0.8, min_support=20, priority=("xOff", "yOff", "dropOff")))
    r = ex.search(start("x2", "y2", "z2"))
    assert [(n.changed_var, n.states[n.changed_var]) for n in r.tree[1:]] == [
        ("xOff", "x1"), ("xOff", "x3"), ("yOff", "y1"), ("yOff", "y3"), ("dropOff", "z1"), ("dropOff", "z3"),
    ]
    assert r.solution.states["xOff"] == "x1" and r.solution.p == 0.85
    assert [(o.states["xOff"], o.p) for o in r.others] == [("x3", 0.9)]


def test_exactly_min_support_rows_is_supported(tmp_path):
    # The failure (x1, y2, z2) has exactly 20 rows: supported. Its neighbour x2 has exactly 20
    # rows and 17/20 = 0.85: the solution. The neighbour z1 has 19/19 = 1.0 on 19 rows: one
    # short, so never offered.
    m = hand_model(tmp_path, {("x1", "y2", "z2"): (1, 20), ("x2", "y2", "z2"): (17, 20), ("x1", "y2", "z1"): (19, 19)})
    ex = Explainer(m, SearchSettings(epsilon=0.8, min_support=20, priority=("dropOff", "xOff", "yOff")))
    r = ex.search(start("x1", "y2", "z2"))
    assert r.tree[0].supported and r.p_now == 0.05
    assert r.found and r.solution.states == start("x2", "y2", "z2") and r.solution.p == 0.85
    assert r.solution.changed == ("xOff",) and r.others == ()
    z1 = next(n for n in r.tree if n.states["dropOff"] == "z1")
    assert z1.p == 1.0 and not z1.supported and not z1.solution
    assert r.best_p == 0.85


@pytest.mark.parametrize("rows", [19, 20])
def test_support_boundary_decides_reachability(tmp_path, rows):
    # The only configuration above epsilon has `rows` rows: 19 is unreachable, 20 is found.
    m = hand_model(tmp_path, {("x3", "y3", "z3"): (rows, rows)})
    ex = Explainer(m, SearchSettings(epsilon=0.8, min_support=20, priority=("dropOff", "xOff", "yOff")))
    r = ex.search(start("x1", "y1", "z1"))
    if rows == 20:
        assert r.found and r.solution.states == start("x3", "y3", "z3") and r.solution.depth == 6
    else:
        assert not r.found and r.stop_reason == "unreachable" and r.best_p == 0.05


def test_a_failure_at_exactly_epsilon_is_explained_not_called_a_success(tmp_path):
    from pipeline.explain.records import explanation_record

    m = hand_model(tmp_path, {("x2", "y2", "z2"): (16, 20), ("x2", "y2", "z1"): (36, 40)})
    ex = Explainer(m, SearchSettings(epsilon=0.8, min_support=20, priority=("dropOff", "xOff", "yOff")))
    rec = explanation_record(ex, {"xOff": 0.0, "yOff": 0.0, "dropOff": 0.05})
    assert rec["p_now"] == 0.8 and rec["found"] and rec["changed"] == ["dropOff"]
    assert rec["solution_intervals"] == {"xOff": "x2", "yOff": "y2", "dropOff": "z1"} and rec["p_solution"] == 0.9
    assert rec["sentence"] == "The upper cube was stacked too high."


def test_fewest_variables_prefers_one_variable_moved_twice(tmp_path):
    # From (x1, y2, z1): two solutions at depth 2, (x2, y2, z2) changing two variables, found
    # first in breadth-first order (dropOff tried first), and (x3, y2, z1) changing xOff alone.
    m = hand_model(tmp_path, {("x2", "y2", "z2"): (18, 20), ("x3", "y2", "z1"): (17, 20)})
    plain = Explainer(m, SearchSettings(epsilon=0.8, min_support=20, priority=("dropOff", "xOff", "yOff")))
    r = plain.search(start("x1", "y2", "z1"))
    assert r.solution.changed == ("dropOff", "xOff") and r.solution.depth == 2
    fewest = Explainer(m, SearchSettings(epsilon=0.8, min_support=20, priority=("dropOff", "xOff", "yOff"),
                                         fewest_variables=True))
    r = fewest.search(start("x1", "y2", "z1"))
    assert r.solution.changed == ("xOff",) and r.solution.states["xOff"] == "x3" and r.solution.p == 0.85
    assert [o.changed for o in r.others] == [("dropOff", "xOff")]


def test_the_other_solutions_list_by_p_highest_first(tmp_path):
    # From (x2, y2, z2), four solutions at depth 1, in breadth-first order x1 (34/40 = 0.85),
    # y1 (35/40 = 0.875), y3 (38/40 = 0.95), z1 (36/40 = 0.9): the first found is the
    # solution, the others by P, highest first (neither breadth-first nor lowest first).
    m = hand_model(tmp_path, {("x1", "y2", "z2"): (34, 40), ("x2", "y1", "z2"): (35, 40),
                              ("x2", "y3", "z2"): (38, 40), ("x2", "y2", "z1"): (36, 40)})
    ex = Explainer(m, SearchSettings(epsilon=0.8, min_support=20, priority=("xOff", "yOff", "dropOff")))
    r = ex.search(start("x2", "y2", "z2"))
    assert r.solution.states == start("x1", "y2", "z2") and r.solution.p == 0.85
    assert [(o.changed, o.p) for o in r.others] == [(("yOff",), 0.95), (("dropOff",), 0.9), (("yOff",), 0.875)]
    assert [o.states["yOff"] for o in r.others] == ["y3", "y2", "y1"]


def test_the_best_p_is_of_supported_nodes_only_the_failure_included(tmp_path):
    # The failure (x2, y2, z2) at 30/40 = 0.75 (supported) beats every node one step away
    # (2/40); the 0.9 two steps away is beyond max_changes = 1: the best P is the failure's.
    far = {("x1", "y1", "z2"): (36, 40)}
    m = hand_model(tmp_path, {("x2", "y2", "z2"): (30, 40), **far})
    ex = Explainer(m, SearchSettings(epsilon=0.8, min_support=20, max_changes=1))
    r = ex.search(start("x2", "y2", "z2"))
    assert not r.found and r.stop_reason == "max_changes" and r.best_p == 0.75 and len(r.tree) == 7
    # The same failure on 10 rows (not supported) counts for nothing: the best is 2/40.
    m = hand_model(tmp_path, {("x2", "y2", "z2"): (9, 10), **far})
    ex = Explainer(m, SearchSettings(epsilon=0.8, min_support=20, max_changes=1))
    r = ex.search(start("x2", "y2", "z2"))
    assert not r.found and r.p_now == 0.9 and r.best_p == 0.05


def test_the_tree_as_dicts_holds_every_node(tmp_path):
    m = hand_model(tmp_path, {("x2", "y2", "z1"): (36, 40)})
    ex = Explainer(m, SearchSettings(epsilon=0.8, min_support=20, priority=("dropOff", "xOff", "yOff")))
    r = ex.search(start("x1", "y2", "z2"))
    assert r.tree_pairs  # the grid search
    d = r.tree_dicts()
    assert len(d) == len(r.tree) > 7
    assert [x["intervals"] for x in d] == [n.states for n in r.tree]
    assert [(x["id"], x["parent"], x["p"]) for x in d] == [(n.id, n.parent, n.p) for n in r.tree]
