"""The closest-solution search, records and the explain/predict commands.

The first half uses small hand-built networks that implement the search's model protocol
(pipeline.explain.search.ExplainModel) with exact inference by enumeration, so every
probability below is worked by hand. The second half fits a real CausalModel (pgmpy) on a
generated table with a planted outcome rule.
"""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest

from pipeline.causal.discretize import Intervals
from pipeline.errors import QueryError
from pipeline.explain.query import check_complete, parse_assignments
from pipeline.explain.records import FIELDS, explanation_record, read_explanations_jsonl, write_explanations
from pipeline.explain.search import Explainer, SearchSettings, searchable_variables
from pipeline.tasks import load_task
from tests.factories import planted_cube_trials


class TinyNetwork:
    """A discrete Bayesian network small enough for exact inference by enumeration."""

    def __init__(self, spec, nodes, parents, states, cpts, intervals, support=None):
        self.spec = spec
        self.outcome = spec.outcome.name
        self.nodes = nodes
        self._parents = parents
        self._states = states
        self._cpts = cpts  # node -> f(state, parent_states dict) -> probability
        self.intervals = intervals
        self._support = support or (lambda config: 100)

    def parents(self, node):
        return list(self._parents.get(node, []))

    def states(self, var):
        return list(self._states[var])

    def to_states(self, values):
        states, outside = {}, []
        for v, x in values.items():
            if v in self.intervals:
                i, out = self.intervals[v].index(x)
                states[v] = self.intervals[v].labels[i]
                if out:
                    outside.append(v)
            else:
                states[v] = x
        return states, outside

    def p_goal(self, evidence, do={}):
        fixed = {**evidence, **do}
        free = [n for n in self.nodes if n not in fixed]
        num = den = 0.0
        for combo in itertools.product(*(self._states[n] for n in free)):
            a = {**fixed, **dict(zip(free, combo))}
            w = 1.0
            for n in self.nodes:
                if n in do:
                    continue
                w *= self._cpts[n](a[n], {p: a[p] for p in self.parents(n)})
            den += w
            if a[self.outcome] == "True":
                num += w
        return num / den

    def support(self, var, config):
        assert var == self.outcome
        return self._support(config)


CUBE_X = [0.0, 0.5, 1.0, 0.85, 0.1]  # P factor of xOff x1..x5 (and of yOff y1..y5)
CUBE_Z = [1.0, 1.0, 0.95, 0.85, 0.6, 0.3, 0.1]  # P factor of dropOff z1..z7


def cube_network(support=None):
    """P(onTop | x, y, z) = CUBE_X[x] * CUBE_X[y] * CUBE_Z[z]; colours are not parents."""
    spec = load_task("cube_stacking")
    xy = (-0.03, -0.018, -0.006, 0.006, 0.018, 0.03)
    z = (0.004, 0.018, 0.032, 0.045, 0.059, 0.073, 0.086, 0.099)
    intervals = {
        "xOff": Intervals("xOff", xy, tuple(f"x{i}" for i in range(1, 6))),
        "yOff": Intervals("yOff", xy, tuple(f"y{i}" for i in range(1, 6))),
        "dropOff": Intervals("dropOff", z, tuple(f"z{i}" for i in range(1, 8))),
    }
    states = {v: list(iv.labels) for v, iv in intervals.items()}
    states.update(colorUp=["Red", "Blue", "Green", "Orange"], colorDown=["Red", "Blue", "Green", "Orange"])
    states["onTop"] = ["False", "True"]
    idx = lambda s: int(s[1:]) - 1  # noqa: E731  "x4" -> 3

    def ontop(s, pa):
        p = CUBE_X[idx(pa["xOff"])] * CUBE_X[idx(pa["yOff"])] * CUBE_Z[idx(pa["dropOff"])]
        return p if s == "True" else 1 - p

    uniform = {v: (lambda s, pa, n=len(states[v]): 1.0 / n) for v in states if v != "onTop"}
    return TinyNetwork(
        spec,
        ["xOff", "yOff", "dropOff", "colorUp", "colorDown", "onTop"],
        {"onTop": ["xOff", "yOff", "dropOff"]},
        states,
        {**uniform, "onTop": ontop},
        intervals,
        support,
    )


CURV_GIVEN_TYPE = {"Glass": [0.8, 0.2, 0.0], "Plate": [0.1, 0.6, 0.3], "Bowl": [0.0, 0.2, 0.8]}
CURVATURES = ["None", "Low", "High"]
IN_X = [0.5, 1.0, 0.5]
IN_CURV = [0.3, 0.7, 0.95]


def sphere_network():
    """contType -> contCurvature -> inCont <- xOff; P(inCont) = IN_X[x] * IN_CURV[c].

    contCurvature is not actionable in the spec: it follows the container type."""
    spec = load_task("sphere_dropping")
    intervals = {"xOff": Intervals("xOff", (-0.06, -0.02, 0.02, 0.06), ("x1", "x2", "x3"))}
    states = {
        "xOff": ["x1", "x2", "x3"],
        "contType": ["Glass", "Plate", "Bowl"],
        "contCurvature": CURVATURES,
        "inCont": ["False", "True"],
    }

    def incont(s, pa):
        p = IN_X[int(pa["xOff"][1]) - 1] * IN_CURV[CURVATURES.index(pa["contCurvature"])]
        return p if s == "True" else 1 - p

    return TinyNetwork(
        spec,
        ["xOff", "contType", "contCurvature", "inCont"],
        {"contCurvature": ["contType"], "inCont": ["xOff", "contCurvature"]},
        states,
        {
            "xOff": lambda s, pa: 1 / 3,
            "contType": lambda s, pa: 1 / 3,
            "contCurvature": lambda s, pa: CURV_GIVEN_TYPE[pa["contType"]][CURVATURES.index(s)],
            "inCont": incont,
        },
        intervals,
    )


CUBE_PRIORITY = ("dropOff", "xOff", "yOff")


def cube_start(x, y, z):
    return {"xOff": x, "yOff": y, "dropOff": z, "colorUp": "Red", "colorDown": "Blue"}


# -- the search, hand-worked -------------------------------------------------------------
def test_colours_are_not_searched_as_they_are_not_ancestors_of_the_outcome():
    m = cube_network()
    assert searchable_variables(m, list(cube_start("x1", "y1", "z1")), CUBE_PRIORITY) == ["dropOff", "xOff", "yOff"]


def test_table1_example2_two_minimal_solutions_first_by_priority():
    # Start (x4, y3, z4): 0.85 * 1 * 0.85 = 0.7225. Depth 1: z3 -> 0.85 * 0.95 = 0.8075 and
    # x3 -> 1 * 0.85 = 0.85 reach 0.8; nothing else does.
    ex = Explainer(cube_network(), SearchSettings(epsilon=0.8, priority=CUBE_PRIORITY))
    r = ex.search(cube_start("x4", "y3", "z4"))
    assert r.p_now == pytest.approx(0.7225)
    assert r.found and r.solution.changed == ("dropOff",)
    assert r.solution.states["dropOff"] == "z3" and r.solution.p == pytest.approx(0.8075)
    assert [(o.changed, o.p) for o in r.others] == [(("xOff",), pytest.approx(0.85))]
    # Depth 1 is completed: the root's 6 children (z3, z5, x3, x5, y2, y4) and nothing deeper.
    assert len(r.tree) == 7 and r.nodes_expanded == 1
    assert r.best_p == pytest.approx(0.85)


def test_priority_decides_which_minimal_solution_comes_first():
    ex = Explainer(cube_network(), SearchSettings(priority=("xOff", "dropOff", "yOff")))
    r = ex.search(cube_start("x4", "y3", "z4"))
    assert r.solution.changed == ("xOff",) and [o.changed for o in r.others] == [("dropOff",)]


def test_min_support_rejects_a_fix_resting_on_too_few_rows():
    thin = {("x3", "y3", "z4")}
    support = lambda c: 5 if (c["xOff"], c["yOff"], c["dropOff"]) in thin else 100  # noqa: E731
    ex = Explainer(cube_network(support), SearchSettings(min_support=20, priority=CUBE_PRIORITY))
    r = ex.search(cube_start("x4", "y3", "z4"))
    assert r.solution.changed == ("dropOff",) and r.others == ()
    node = next(n for n in r.tree if n.states["xOff"] == "x3")
    assert node.p == pytest.approx(0.85) and not node.supported and not node.solution


def test_table1_example1_needs_four_steps_on_two_variables():
    # (x3, y5, z6): 1 * 0.1 * 0.3. Depth 4 holds (y4, z3) 0.85 * 0.95 and (y3, z4) 1 * 0.85;
    # nothing at depth 3 does (best (y4, z4): 0.85 * 0.85).
    ex = Explainer(cube_network(), SearchSettings(priority=CUBE_PRIORITY))
    r = ex.search(cube_start("x3", "y5", "z6"))
    assert r.p_now == pytest.approx(0.03)
    assert r.solution.depth == 4 and set(r.solution.changed) == {"dropOff", "yOff"}
    ps = sorted([r.solution.p] + [o.p for o in r.others])
    assert ps == [pytest.approx(0.8075), pytest.approx(0.85)]


def test_nothing_reaches_epsilon_is_a_result_with_the_best_p():
    # Within 2 steps of (x4, y3, z4) the best is (x3, y3, z3): 1 * 1 * 0.95.
    ex = Explainer(cube_network(), SearchSettings(epsilon=0.99, max_changes=2, priority=CUBE_PRIORITY))
    r = ex.search(cube_start("x4", "y3", "z4"))
    assert not r.found and r.solution is None and r.others == ()
    assert r.best_p == pytest.approx(0.95) and r.stop_reason == "max_changes"


def test_a_search_through_every_state_without_a_solution_is_exhausted():
    # The sphere from (x2, Glass): 3 x 3 states of xOff and contType (curvature released, so
    # no parent-determined shortcut). The best is (x2, Bowl), 0.90, below 0.95: every state is
    # generated (9 nodes: 4 at depth 1, 4 at depth 2) and expanded, then nothing is left.
    ex = Explainer(sphere_network(), SearchSettings(epsilon=0.95, priority=("xOff", "contType")))
    r = ex.search({"xOff": "x2", "contType": "Glass", "contCurvature": "None"})
    assert not r.found and r.stop_reason == "exhausted" and r.best_p == pytest.approx(0.90)
    assert len(r.tree) == 9 and r.nodes_expanded == 9
    assert sorted((n.states["xOff"], n.states["contType"]) for n in r.tree) == sorted(
        itertools.product(("x1", "x2", "x3"), ("Glass", "Plate", "Bowl")))
    # Not expanded: the failure alone, not searched.
    one = ex.search({"xOff": "x2", "contType": "Glass", "contCurvature": "None"}, expand=False)
    assert not one.found and one.stop_reason == "not_searched" and len(one.tree) == 1 and one.nodes_expanded == 0
    assert one.p_now == pytest.approx(0.3) and one.best_p == pytest.approx(0.3)


def test_a_start_outside_the_model_is_refused_by_name():
    ex = Explainer(cube_network(), SearchSettings(priority=CUBE_PRIORITY))
    # A colour is not searched (not an ancestor of the outcome), yet its state is checked.
    with pytest.raises(KeyError, match="colorUp='Pink' is not a state of the model"):
        ex.search(cube_start("x4", "y3", "z4") | {"colorUp": "Pink"})
    with pytest.raises(KeyError, match="zOff='z1' is not a state of the model"):
        ex.search(cube_start("x4", "y3", "z4") | {"zOff": "z1"})


def test_only_an_expanded_parent_determined_search_builds_the_grid():
    # Every outcome parent given and actionable: P is the CPT entry of a grid code. The grid
    # of the searched variables is built for a search that expands, never for the failure
    # alone (a prediction of success).
    ex = Explainer(cube_network(), SearchSettings(priority=CUBE_PRIORITY))
    ex.search(cube_start("x3", "y3", "z1"), expand=False)
    assert ex._grids == {}
    r = ex.search(cube_start("x4", "y3", "z4"))
    assert list(ex._grids) == [r.searchable] and ex._grids[r.searchable] is not None and r.tree_pairs


def test_the_grid_of_a_search_holding_a_parent_is_of_the_held_state():
    # dropOff held (fixed): the grid over xOff and yOff gives P at the failure's own dropOff.
    # From (x5, y3): x4 is 0.85 * CUBE_Z[z]; at z1 that is 0.85 > 0.8, at z3 0.8075 > 0.8, at
    # z4 0.7225, and x3 (1.0 * 0.85) is needed.
    settings = SearchSettings(priority=CUBE_PRIORITY, fixed=("dropOff",))
    ex = Explainer(cube_network(), settings)
    for z, x, p in (("z1", "x4", 0.85), ("z4", "x3", 0.85), ("z3", "x4", 0.8075)):
        r = ex.search(cube_start("x5", "y3", z))
        assert r.tree_pairs and r.solution.states["xOff"] == x and r.solution.states["dropOff"] == z
        assert r.solution.p == pytest.approx(p)
        assert r.tree_dicts() == Explainer(cube_network(), settings).search(cube_start("x5", "y3", z)).tree_dicts()


def test_the_node_limit_stops_the_search_at_exactly_max_nodes():
    # From (x4, y3, z4) nothing exceeds 0.99 within reach of 10 nodes: the root, its 6
    # children, then the first child z3's new children z2, (x3, z3), (x5, z3): 10, and stop.
    ex = Explainer(cube_network(), SearchSettings(epsilon=0.99, max_nodes=10, priority=CUBE_PRIORITY))
    r = ex.search(cube_start("x4", "y3", "z4"))
    assert not r.found and r.stop_reason == "max_nodes" and len(r.tree) == 10 and r.nodes_expanded == 2
    assert [(n.states["xOff"], n.states["dropOff"]) for n in r.tree[7:]] == [("x4", "z2"), ("x3", "z3"), ("x5", "z3")]


def test_an_ordered_variable_steps_to_the_nearest_allowed_state_each_way():
    ex = Explainer(cube_network(), SearchSettings(allowed=(("xOff", ("x1", "x3", "x5")), ("colorUp", ("Red",)))))
    assert ex.neighbours("xOff", "x1") == ["x3"] and ex.neighbours("xOff", "x3") == ["x1", "x5"]
    assert ex.neighbours("xOff", "x2") == ["x1", "x3"] and ex.neighbours("xOff", "x5") == ["x3"]
    # Not limited: one interval each way; a category: every other allowed one.
    assert ex.neighbours("yOff", "y1") == ["y2"] and ex.neighbours("yOff", "y3") == ["y2", "y4"]
    assert ex.neighbours("colorUp", "Blue") == ["Red"] and ex.neighbours("colorUp", "Red") == []
    assert Explainer(cube_network(), SearchSettings()).neighbours("colorUp", "Blue") == ["Red", "Green", "Orange"]


def test_cache_answers_repeated_configurations_without_the_model():
    ex = Explainer(cube_network(), SearchSettings(priority=CUBE_PRIORITY))
    ex.search(cube_start("x4", "y3", "z4"))
    first = ex.queries
    ex.search(cube_start("x4", "y3", "z4") | {"colorUp": "Green"})  # same parent configurations
    # The first search asked once per configuration of the 5 x 5 x 7 parents (the reachable
    # best is checked first); the second asks nothing.
    assert first == 175 and ex.queries == first


def test_unreachable_epsilon_stops_at_once_with_the_best_supported_p():
    # Configurations above 0.9 have too few rows; the best supported is 0.85 (e.g. x4 y3 z1).
    support = lambda c: 5 if CUBE_X[int(c["xOff"][1]) - 1] * CUBE_X[int(c["yOff"][1]) - 1] * CUBE_Z[int(c["dropOff"][1]) - 1] > 0.9 else 100  # noqa: E731
    ex = Explainer(cube_network(support), SearchSettings(epsilon=0.86, priority=CUBE_PRIORITY))
    r = ex.search(cube_start("x4", "y3", "z4"))
    assert not r.found and r.stop_reason == "unreachable" and len(r.tree) == 1
    assert r.best_p == pytest.approx(0.85)
    ex = Explainer(cube_network(support), SearchSettings(epsilon=0.84, priority=CUBE_PRIORITY))
    assert ex.search(cube_start("x4", "y3", "z4")).found


def test_given_curvature_makes_the_type_irrelevant():
    ex = Explainer(sphere_network(), SearchSettings())
    a, _ = ex.query(*(2 * [{"xOff": "x2", "contType": "Glass", "contCurvature": "None"}]))
    b, _ = ex.query(*(2 * [{"xOff": "x2", "contType": "Bowl", "contCurvature": "None"}]))
    assert a == pytest.approx(0.3) and b == pytest.approx(0.3)


def test_intervening_on_the_type_releases_what_the_robot_cannot_set():
    # do(contType=Bowl) releases the glass's curvature (not actionable): 1.0 * (0.2 * 0.7 +
    # 0.8 * 0.95) = 0.90; Plate: 0.1 * 0.3 + 0.6 * 0.7 + 0.3 * 0.95 = 0.735. Curvature itself
    # is not actionable, so it is never changed.
    ex = Explainer(sphere_network(), SearchSettings(priority=("xOff", "contType")))
    r = ex.search({"xOff": "x2", "contType": "Glass", "contCurvature": "None"})
    ps = {n.changed_var + "=" + n.states[n.changed_var]: n.p for n in r.tree[1:]}
    assert ps == {"xOff=x1": pytest.approx(0.15), "xOff=x3": pytest.approx(0.15),
                  "contType=Plate": pytest.approx(0.735), "contType=Bowl": pytest.approx(0.90)}
    assert r.solution.changed == ("contType",) and r.solution.p == pytest.approx(0.90)


# -- records -----------------------------------------------------------------------------
def test_record_has_the_design_fields_and_a_sentence():
    ex = Explainer(cube_network(), SearchSettings(priority=CUBE_PRIORITY))
    rec = explanation_record(ex, {"xOff": 0.015, "yOff": 0.0, "dropOff": 0.05, "colorUp": "Red", "colorDown": "Red"}, trial_id="t1")
    assert tuple(rec) == FIELDS
    assert rec["intervals"] == {"xOff": "x4", "yOff": "y3", "dropOff": "z4", "colorUp": "Red", "colorDown": "Red"}
    assert rec["sentence"] == "The upper cube was stacked too high."
    assert rec["other_solutions"][0]["sentence"] == "The upper cube was stacked too far to the right of the lower cube."
    assert rec["solution_intervals"] == {**rec["intervals"], "dropOff": "z3"}
    # The colours are not connected to onTop: the search state leaves them out.
    assert rec["tree"][0] == {
        "id": 0, "parent": None, "intervals": {"xOff": "x4", "yOff": "y3", "dropOff": "z4"}, "changed_var": None,
        "p": pytest.approx(0.7225), "supported": True, "solution": False,
    }


def test_outside_range_is_flagged_and_explained():
    ex = Explainer(cube_network(), SearchSettings(priority=CUBE_PRIORITY))
    rec = explanation_record(ex, {"xOff": 0.05, "yOff": 0.0, "dropOff": 0.05})
    assert rec["outside_range"] == ["xOff"] and rec["intervals"]["xOff"] == "x5" and rec["found"]


def test_predicted_success_is_not_searched():
    ex = Explainer(cube_network(), SearchSettings(priority=CUBE_PRIORITY))
    rec = explanation_record(ex, {"xOff": 0.0, "yOff": 0.0, "dropOff": 0.01})
    assert not rec["found"] and len(rec["tree"]) == 1 and rec["sentence"].startswith("Nothing to correct")


def test_records_round_trip_parquet_and_jsonl(tmp_path):
    import pyarrow.parquet as pq

    spec = load_task("cube_stacking")
    ex = Explainer(cube_network(), SearchSettings(priority=CUBE_PRIORITY))
    recs = [
        explanation_record(ex, {"xOff": 0.015, "yOff": 0.0, "dropOff": 0.05}, trial_id="a", source="sim"),
        explanation_record(ex, {"xOff": 0.0, "yOff": 0.02, "dropOff": 0.08}, trial_id="b", source="real", robot="ur3"),
    ]
    summary = write_explanations(spec, iter(recs), tmp_path / "e.parquet", tmp_path / "e.jsonl", batch_rows=1)
    assert [s["trial_id"] for s in summary] == ["a", "b"] and summary[0]["changed"] == ["dropOff"]
    t = pq.read_table(tmp_path / "e.parquet")
    # every field but the wall time, which stays in memory (the files are the same bytes each run)
    assert t.column_names == [f for f in FIELDS if f != "search_ms"] and t.num_rows == 2
    row = t.to_pylist()[1]
    assert row["robot"] == "ur3" and row["intervals"]["yOff"] == "y5" and row["values"]["colorUp"] is None
    assert row["tree"][1]["parent"] == 0
    back = read_explanations_jsonl(tmp_path / "e.jsonl")
    assert [b["trial_id"] for b in back] == ["a", "b"] and back[0]["changed"] == ["dropOff"]
    assert json.loads(json.dumps(back[0]))["tree"][0]["parent"] is None
    assert not list(tmp_path.glob(".*tmp"))


# -- query parsing -------------------------------------------------------------------------
@pytest.mark.parametrize(
    "items, message",
    [
        (["zOff=1"], "valid: xOff, yOff, dropOff, colorUp, colorDown"),
        (["xOff=abc"], "not a number"),
        (["colorUp=Pink"], "valid: Red, Blue, Green, Orange"),
        (["xOff"], "expected name=value"),
        (["xOff=2"], "physically plausible range"),
        (["xOff=0", "xOff=1"], "given twice"),
    ],
)
def test_bad_queries_name_the_valid_choices(items, message):
    with pytest.raises(QueryError, match=message):
        parse_assignments(load_task("cube_stacking"), items)


def test_scaling_factor_is_not_a_model_variable():
    with pytest.raises(QueryError, match="not a variable of the causal model"):
        parse_assignments(load_task("sphere_dropping"), ["scalingFactor=0.5"])


def test_missing_parent_is_an_error_listing_required_and_optional():
    spec = load_task("cube_stacking")
    with pytest.raises(QueryError, match="missing dropOff; required .*xOff, yOff, dropOff; optional: colorUp, colorDown"):
        check_complete(spec, {"xOff": 0.0, "yOff": 0.0}, ["xOff", "yOff", "dropOff"])


# -- a real CausalModel fitted on a planted rule --------------------------------------------
# (cube_model_dir: tests/conftest.py, the model of tests/factories.py's planted_cube_trials)


def test_real_model_fast_path_equals_p_goal(cube_model_dir):
    from pipeline.causal.model import CausalModel

    m = CausalModel.load(cube_model_dir)
    ex = Explainer(m, SearchSettings())
    for x, y, z in [("x4", "y3", "z4"), ("x1", "y5", "z7"), ("x3", "y3", "z1")]:
        start = {"xOff": x, "yOff": y, "dropOff": z, "colorUp": "Red", "colorDown": "Green"}
        p, _ = ex.query(start, start)
        assert p == pytest.approx(m.p_goal(start))


def test_real_model_table1_example2(cube_model_dir):
    from pipeline.causal.model import CausalModel

    m = CausalModel.load(cube_model_dir)
    assert sorted(m.parents("onTop")) == ["dropOff", "xOff", "yOff"]
    ex = Explainer(m, SearchSettings(priority=CUBE_PRIORITY))
    rec = explanation_record(ex, {"xOff": 0.015, "yOff": 0.0, "dropOff": 0.05})
    # Planted: 0.88 * 1 * 0.88 now; z3 -> 0.88, x3 -> 0.88 (sampled: within a few points).
    assert rec["intervals"] == {"xOff": "x4", "yOff": "y3", "dropOff": "z4"}
    assert rec["p_now"] == pytest.approx(0.7744, abs=0.05)
    assert rec["changed"] == ["dropOff"] and rec["solution_intervals"]["dropOff"] == "z3"
    assert [o["changed"] for o in rec["other_solutions"]] == [["xOff"]]
    assert rec["sentence"] == "The upper cube was stacked too high."


def run_cli(argv, capsys):
    from pipeline.cli import main

    code = main(argv)
    out = capsys.readouterr()
    return code, out.out, out.err


def test_cli_explain_json_and_text(cube_model_dir, capsys):
    code, out, _ = run_cli(["explain", str(cube_model_dir), "xOff=0.0", "yOff=0.02", "dropOff=0.08", "--json"], capsys)
    rec = json.loads(out)
    assert code == 0 and tuple(rec) == FIELDS
    assert rec["intervals"] == {"xOff": "x3", "yOff": "y5", "dropOff": "z6"} and rec["found"]
    assert rec["sentence"] == "The upper cube was stacked too high and too far to the front of the lower cube."
    code, out, _ = run_cli(["explain", str(cube_model_dir), "xOff=0.015", "yOff=0", "dropOff=0.05"], capsys)
    assert code == 0 and "P(success) now:" in out and "dropOff: z4 -> z3 (3.1, 4.5] cm" in out
    assert "other minimal solutions:" in out


@pytest.mark.parametrize(
    "items, message",
    [
        (["xOff=0", "yOff=0"], "missing dropOff"),
        (["xOff=0", "yOff=0", "dropOff=x"], "not a number"),
        (["xOff=0", "yOff=0", "dropOff=0.02", "colorUp=Pink"], "valid: Red, Blue, Green, Orange"),
        (["xOff=0", "yOff=0", "dropOff=0.02", "height=2"], "valid: xOff, yOff, dropOff"),
    ],
)
def test_cli_bad_input_exits_2_with_the_valid_choices(cube_model_dir, capsys, items, message):
    code, out, err = run_cli(["explain", str(cube_model_dir), *items], capsys)
    assert code == 2 and message in err and out == ""


def test_cli_predict(cube_model_dir, capsys, tmp_path):
    # The centre cell alone is rated above epsilon; with its neighbours (the default) on this
    # small model it is not.
    params = tmp_path / "params.yaml"
    params.write_text("advise: {neighbours: 0}\n")
    code, out, _ = run_cli(["predict", str(cube_model_dir), "xOff=0", "yOff=0", "dropOff=0.01", "--params", str(params)],
                           capsys)
    assert code == 0 and "go ahead" in out
    code, out, _ = run_cli(["predict", str(cube_model_dir), "xOff=0", "yOff=0", "dropOff=0.01"], capsys)
    assert code == 0 and "go ahead" not in out
    code, out, _ = run_cli(["predict", str(cube_model_dir), "xOff=0", "yOff=0", "dropOff=0.2", "--json"], capsys)
    res = json.loads(out)
    assert res["outside_range"] == ["dropOff"] and res["correct"]
    assert res["changed"] == ["dropOff"]


def test_stage_explains_every_failure_deterministically(cube_model_dir, tmp_path, capsys):
    import pyarrow.parquet as pq

    from pipeline.causal.model import CausalModel

    trials = cube_model_dir.parent / "trials.parquet"
    outs = []
    for i in range(2):
        out = tmp_path / f"run{i}" / "cube_stacking.parquet"
        code, _, err = run_cli(
            ["explain", str(cube_model_dir), "--trials", str(trials), "--out", str(out), "--no-closed-loop"], capsys
        )
        assert code == 0, err
        outs.append(out)
    t = pq.read_table(outs[0]).to_pandas()
    df = pq.read_table(trials).to_pandas()
    assert list(t["trial_id"]) == sorted(df.loc[~df["onTop"], "trial_id"])
    assert set(t["source"]) == {"sim", "real"} and (t.loc[t["source"] == "real", "robot"] == "tiago").all()
    # Trees are kept for real trials and trials with a trajectory only.
    has_tree = t["tree"].map(len) > 0
    reviewable = (t["source"] == "real") | t["trial_id"].isin(df.loc[df["has_trajectory"], "trial_id"])
    assert (has_tree == reviewable).all()
    # A record's intervals agree with the model's discretization of its values.
    m = CausalModel.load(cube_model_dir)
    row = t.iloc[0]
    assert m.to_states(dict(row["values"]))[0] == {k: v for k, v in row["intervals"].items() if v is not None}
    a = [dict(r, search_ms=0) for r in read_explanations_jsonl(outs[0].with_suffix(".jsonl"))]
    b = [dict(r, search_ms=0) for r in read_explanations_jsonl(outs[1].with_suffix(".jsonl"))]
    assert a == b and len(a) == len(t)
    # the files are the same bytes in both runs: no wall time in them (it is in the side log)
    assert "search_ms" not in read_explanations_jsonl(outs[0].with_suffix(".jsonl"))[0] and "search_ms" not in t.columns
    for suffix in (".parquet", ".jsonl"):
        assert outs[0].with_suffix(suffix).read_bytes() == outs[1].with_suffix(suffix).read_bytes()
    side = json.loads((outs[0].parent / "cube_stacking.provenance.json").read_text())
    assert side["stage"] == "explain" and side["failures"] == len(t)
    # Each search's own time (not the record's 0.0 placeholder): every one takes some time, and
    # half of them at least the median.
    ms = side["search_ms"]
    assert ms["median"] > 0 and ms["total"] >= ms["median"] * (len(t) - len(t) // 2)


def test_stage_keeps_a_record_for_a_failure_it_cannot_explain(cube_model_dir):
    from pipeline.causal.model import CausalModel
    from pipeline.explain.batch import explain_failures, failed_trials

    m = CausalModel.load(cube_model_dir)
    df = planted_cube_trials(n=40, seed=3)
    df["onTop"] = False
    df["colorUp"] = df["colorUp"].astype(object)
    df.loc[0, "dropOff"] = np.nan
    df.loc[1, "colorUp"] = "Pink"
    recs = list(explain_failures(Explainer(m, SearchSettings()), failed_trials(df, "onTop", (True,))))
    assert len(recs) == 40 and all(tuple(r) == FIELDS for r in recs)
    by_id = {r["trial_id"]: r for r in recs}
    r0, r1 = by_id[df.loc[0, "trial_id"]], by_id[df.loc[1, "trial_id"]]
    assert not r0["found"] and r0["sentence"].startswith("Not explained: the trial has no value for dropOff")
    assert not r1["found"] and "Pink" in r1["sentence"]


def test_column_states_equal_to_states_one_at_a_time_at_and_around_the_edges(cube_model_dir):
    from pipeline.causal.model import CausalModel

    m = CausalModel.load(cube_model_dir)
    checked = 0
    for var, iv in m.intervals.items():
        e = np.asarray(iv.edges)
        # every edge, the floats just either side of it, midpoints, and far outside the range
        xs = [float(x) for x in np.concatenate([e, np.nextafter(e, -np.inf), np.nextafter(e, np.inf), (e[1:] + e[:-1]) / 2])]
        xs += [float(e[0] - 1.0), float(e[-1] + 1.0), 0, float("inf"), float("nan")]
        got = m.column_states(var, xs)
        for x, g in zip(xs, got):
            try:
                st, outside = m.to_states({var: x})
                want = (st[var], var in outside)
            except QueryError:
                want = None
            assert g == want, (var, x)
            checked += 1
        assert got[-1] is None and got[-2] is None and got[-4] == (iv.labels[-1], True) and got[-5] == (iv.labels[0], True)
    assert checked > 50
    # categories and the outcome go through to_states: an unknown category is None
    assert m.column_states("colorUp", ["Red", "Pink", "Red"]) == [("Red", False), None, ("Red", False)]
    assert m.column_states(m.outcome, [True, False]) == [("True", False), ("False", False)]
