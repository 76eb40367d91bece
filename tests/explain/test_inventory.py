"""The inventory (pipeline/explain/inventory.py): advice only the lab can carry out. Values on
the grid (hand-worked), the search's allowed states (inside the search, not a filter after
it), the lab's containers for the sphere task, and every bad inventory's message, through
the API, `whyfail predict --inventory` and `whyfail serve`."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import yaml

from pipeline.advise import Advisor, AdviseSettings
from pipeline.causal.discretize import Intervals
from pipeline.causal.model import fit_model
from pipeline.causal.params import LearnParams
from pipeline.explain.inventory import InventoryError, Reach, parse_inventory, place, resolve
from pipeline.explain.search import Explainer, SearchSettings
from pipeline.tasks import load_task
from tests.planted import cube_frame, sphere_frame

# The paper's advisor (point estimates, no fallback): these tests check its mechanics on
# planted probabilities; tests/explain/test_robust.py checks the default rating by the bound.
PAPER = dict(rating="estimate", fallback_gain=None)

CUBE, SPHERE = load_task("cube_stacking"), load_task("sphere_dropping")
BAD_X = {"xOff": 0.025, "yOff": 0.0, "dropOff": 0.01}
# Intervals [0, 1], (1, 2], (2, 3] cm.
IV = Intervals("xOff", (0.0, 0.01, 0.02, 0.03), ("x1", "x2", "x3"))
CONTAINERS = [
    {"name": "bowl-23", "contType": "Bowl", "contSize": 0.23, "contHeight": 0.06},
    {"name": "plate-17", "contType": "plate", "contSize": 0.17, "contHeight": 0.03},
    {"name": "glass-8", "contType": "Glass", "contSize": 0.08, "contHeight": 0.12},
]


@pytest.fixture(scope="module")
def cube():
    return fit_model(cube_frame(30000, seed=4), CUBE, LearnParams(labels={"dropOff": "z"}, cv={"folds": 0}))


@pytest.fixture(scope="module")
def sphere():
    return fit_model(sphere_frame(20000, seed=3), SPHERE, LearnParams(cv={"folds": 0}))


def edges(m, var, label):
    iv = m.intervals[var]
    return iv.bounds(list(iv.labels).index(label))


# --- values on the grid, hand-worked --------------------------------------------------------
def test_a_value_is_rounded_to_the_nearest_multiple_of_the_step_inside_the_interval():
    s5 = Reach(step=0.005)
    assert place(s5, IV, 1, 0.015, 0.03) == 0.015
    assert place(s5, IV, 1, 0.0162, 0.03) == 0.015  # nearest: down
    assert place(s5, IV, 1, 0.0178, 0.0) == 0.02  # nearest: up
    # A tie goes to the value nearer the plan.
    assert place(s5, IV, 1, 0.0175, 0.03) == 0.02
    assert place(s5, IV, 1, 0.0175, 0.0) == 0.015
    # The lower edge (1 cm) is the interval below's: 0.01 is not offered for x2.
    assert place(s5, IV, 1, 0.0101, 0.0) == 0.015
    assert place(Reach(step=0.01), IV, 1, 0.0101, 0.0) == 0.02  # the upper edge is x2's own
    assert place(Reach(step=0.01), IV, 0, 0.004, 0.0) == 0.0  # the first interval is closed
    assert place(Reach(step=0.01), IV, 0, 0.006, 0.0) == 0.01
    # The trained range's upper edge is on the grid and x3's own.
    assert place(s5, IV, 2, 0.0299, 0.0) == 0.03


def test_the_reachable_range_is_closed_and_clips_the_value():
    assert place(Reach(range=(0.0125, 0.015), step=0.005), IV, 1, 0.019, 0.03) == 0.015  # max reachable
    assert place(Reach(range=(0.0125, 0.0149), step=0.005), IV, 1, 0.015, 0.03) is None  # no multiple left
    assert place(Reach(range=(0.015, 0.016), step=0.005), IV, 1, 0.011, 0.0) == 0.015  # min reachable
    assert place(Reach(range=(0.012, 0.018)), IV, 1, 0.019, 0.03) == 0.018
    assert place(Reach(range=(0.012, 0.018)), IV, 1, 0.011, 0.0) == 0.012
    assert place(Reach(range=(0.02, 0.025)), IV, 1, 0.015, 0.0) == 0.02  # one point: the shared edge
    assert place(Reach(range=(0.021, 0.025)), IV, 1, 0.015, 0.0) is None
    # Without a range: inside the interval's bounds; the exclusive lower edge moved off by one ulp.
    assert place(None, IV, 1, 0.005, 0.0) == math.nextafter(0.01, 1.0)
    assert place(Reach(range=(0.0, 0.01)), IV, 1, 0.005, 0.0) is None
    assert place(None, IV, 2, 0.04, 0.0) == 0.03  # never outside the trained range


# --- the search moves only within the inventory -----------------------------------------------
def test_allowed_states_shape_the_searchs_steps(cube):
    settings = SearchSettings(allowed=(("xOff", ("x1", "x3")), ("colorUp", ("Red", "Blue"))))
    ex = Explainer(cube, settings)
    assert ex.neighbours("xOff", "x5") == ["x3"]  # x4 is skipped, one step
    assert ex.neighbours("xOff", "x3") == ["x1"]  # nothing allowed above
    assert ex.neighbours("xOff", "x2") == ["x1", "x3"]  # a plan's own state may be anything
    assert ex.neighbours("colorUp", "Green") == ["Red", "Blue"]
    assert ex.neighbours("colorUp", "Red") == ["Blue"]
    free = Explainer(cube, SearchSettings())
    assert free.neighbours("xOff", "x5") == ["x4"] and free.neighbours("colorUp", "Red") == ["Blue", "Green", "Orange"]


def test_a_correction_stays_inside_the_range_on_the_grid(cube):
    adv = Advisor(cube, **PAPER, epsilon=0.8, min_support=5)
    free = adv.advise(BAD_X)
    assert free.changed == ["xOff"] and free.advised_intervals["xOff"] == "x3"
    lo, hi = edges(cube, "xOff", "x3")
    inv = {"variables": {"xOff": {"range": [lo, 0.03], "step": 0.001}}}
    a = adv.advise(BAD_X, inventory=inv)
    assert a.changed == ["xOff"] and a.advised_intervals["xOff"] == "x3"
    x = a.advised["xOff"]
    k = round(x / 0.001)
    assert x == round(k * 0.001, 12) and lo < x <= hi and x >= lo
    assert cube.to_states({"xOff": x})[0]["xOff"] == "x3"
    # The range's min exactly at x3's upper edge: that edge is the one value left (closed range,
    # the interval's upper edge its own).
    a = adv.advise(BAD_X, inventory={"variables": {"xOff": {"range": [hi, 0.03]}}})
    assert a.advised_intervals["xOff"] == "x3" and a.advised["xOff"] == hi
    # Just above it: x3 is out of reach; the search finds no other way above 0.8.
    a = adv.advise(BAD_X, inventory={"variables": {"xOff": {"range": [math.nextafter(hi, 1.0), 0.03]}}})
    assert a.correct and not a.found and a.changed == [] and a.advised == BAD_X
    assert "limited to the lab's inventory" in a.sentence
    # Restricted inside the search, not filtered after it: the search never generated x3.
    ex = adv.explainer(tuple(), 0, adv.allowed({"variables": {"xOff": {"range": [math.nextafter(hi, 1.0), 0.03]}}}))
    start, _ = cube.to_states(BAD_X)
    tree = ex.search(start).tree_dicts()
    assert tree and all(n["intervals"]["xOff"] in ("x4", "x5") for n in tree)


def test_grid_steps_too_coarse_for_an_interval_skip_it(cube):
    adv = Advisor(cube, **PAPER, epsilon=0.8, min_support=5)
    lo3, hi3 = edges(cube, "xOff", "x3")
    step = 0.04  # multiples 0 and +-0.04: only 0 lies in the trained range, inside x3
    al = adv.allowed({"variables": {"xOff": {"step": step}}})
    assert dict(al.allowed)["xOff"] == ("x3",)
    a = adv.advise(BAD_X, inventory={"variables": {"xOff": {"step": step}}})
    assert a.advised["xOff"] == 0.0 and a.advised_intervals["xOff"] == "x3"


def test_the_settings_inventory_is_the_default_and_a_request_replaces_it(cube):
    lo, hi = edges(cube, "xOff", "x3")
    settings = AdviseSettings(**PAPER, epsilon=0.8, min_support=5, inventory={"cube_stacking": {"variables": {
        "xOff": {"range": [math.nextafter(hi, 1.0), 0.03]}}}})
    adv = Advisor(cube, settings)
    assert not adv.advise(BAD_X).found
    assert adv.advise(BAD_X, inventory={"variables": {}}).found  # an empty one: no limit


# --- the lab's containers ----------------------------------------------------------------------
SPHERE_BAD = {"xOff": 0.0, "yOff": 0.0, "contType": "Glass", "contSize": 0.07, "contHeight": 0.18}


def test_a_container_correction_names_one_of_the_labs_containers(sphere):
    adv = Advisor(sphere, **PAPER, epsilon=0.85, min_support=5)
    free = adv.advise(SPHERE_BAD)
    assert free.found and free.lab_object is None
    a = adv.advise(SPHERE_BAD, inventory={"objects": CONTAINERS})
    assert a.found and a.lab_object == "glass-8"
    assert {v: a.advised[v] for v in ("contType", "contSize", "contHeight")} == {
        "contType": "Glass", "contSize": 0.08, "contHeight": 0.12}
    assert set(a.changed) == {"contSize", "contHeight"} and "glass-8" in a.sentence
    assert sphere.to_states(a.advised)[0] == a.advised_intervals
    # Without the glass the advice takes another of the lab's containers or none.
    b = adv.advise(SPHERE_BAD, inventory={"objects": CONTAINERS[:2]})
    if b.found:
        chosen = next(c for c in CONTAINERS if c["name"] == b.lab_object)
        assert b.advised["contSize"] == chosen["contSize"] and b.advised["contHeight"] == chosen["contHeight"]
        assert b.advised["contType"].lower() == chosen["contType"].lower()


def test_every_container_correction_is_a_lab_container(sphere):
    adv = Advisor(sphere, **PAPER, epsilon=0.8, min_support=5)
    rng = np.random.default_rng(2)
    names = ("contType", "contSize", "contHeight")
    lab = {(c["contType"].capitalize(), c["contSize"], c["contHeight"]): c["name"] for c in CONTAINERS}
    uses = 0
    for _ in range(25):
        plan = {"xOff": float(rng.uniform(-0.05, 0.05)), "yOff": float(rng.uniform(-0.05, 0.05)),
                "contType": str(rng.choice(["Glass", "Plate", "Bowl"])), "contSize": float(rng.uniform(0.063, 0.3)),
                "contHeight": float(rng.uniform(0.015, 0.19))}
        a = adv.advise(plan, inventory={"objects": CONTAINERS})
        moved = tuple(a.advised[v] for v in names) != tuple(plan[v] for v in names)
        if moved:
            uses += 1
            assert lab[tuple(a.advised[v] for v in names)] == a.lab_object
        else:
            assert a.lab_object is None
    assert uses >= 3


# --- bad inventories -------------------------------------------------------------------------
@pytest.mark.parametrize("raw,message", [
    ({"objects": [{"name": "mug", "contType": "Mug", "contSize": 0.1, "contHeight": 0.1}]},
     "inventory.objects[0] (mug).contType: 'Mug' is not a contType of task 'sphere_dropping'; valid: Glass, Plate, Bowl"),
    ({"variables": {"xOff": {"range": [0.05, -0.05]}}}, "inventory.variables.xOff.range: min 0.05 is above max -0.05"),
    ({"variables": {"xOff": {"range": [-5, 5]}}}, "outside the physically plausible range [-0.3, 0.3] m of xOff"),
    ({"variables": {"xOff": {"step": 0}}}, "inventory.variables.xOff.step: 0 must be positive"),
    ({"variables": {"xOff": {"step": -0.01}}}, "step: -0.01 must be positive"),
    ({"variables": {"xOff": {"range": [0.0]}}}, "expected [min, max] in m"),
    ({"variables": {"height": {"range": [0, 1]}}}, "task 'sphere_dropping' has no model variable 'height'"),
    ({"variables": {"contCurvature": {"categories": ["Low"]}}}, "contCurvature is not set by the robot"),
    ({"variables": {"contColor": {"categories": ["Red", "Pink"]}}}, "'Pink' is not a contColor"),
    ({"variables": {"contColor": {"categories": []}}}, "empty: no contColor is available"),
    ({"variables": {"contColor": {"range": [0, 1]}}}, "contColor is categorical"),
    ({"variables": {"xOff": {"categories": ["a"]}}}, "xOff is continuous"),
    ({"variables": {"xOff": {"ranges": [0, 1]}}}, "unknown key(s) ranges"),
    ({"shelves": []}, "unknown key(s) shelves"),
    ({"objects": [CONTAINERS[0], {"name": "x", "contType": "Bowl", "contSize": 0.2}]},
     "inventory.objects[1] (x): names contType, contSize; every object names the same variables as the first"),
    ({"objects": [CONTAINERS[0], dict(CONTAINERS[0])]}, "two objects named 'bowl-23'"),
    ({"objects": [{"name": "big", "contType": "Bowl", "contSize": 3.0, "contHeight": 0.1}]},
     "inventory.objects[0] (big).contSize: 3 m is outside the physically plausible range [0.01, 1] m"),
    ({"objects": CONTAINERS, "variables": {"contSize": {"range": [0.1, 0.2]}}}, "contSize is set by the objects"),
])
def test_bad_inventories_are_refused_naming_what_is_wrong(raw, message):
    with pytest.raises(InventoryError) as e:
        parse_inventory(SPHERE, raw)
    assert message in str(e.value)


def test_an_inventory_no_correction_can_satisfy_names_the_variable(sphere):
    with pytest.raises(InventoryError, match=r"inventory.variables.xOff: no value the lab can reach: its range "
                                             r"\[0.2, 0.25\] m lies outside the trained range"):
        resolve(parse_inventory(SPHERE, {"variables": {"xOff": {"range": [0.2, 0.25]}}}), sphere)
    with pytest.raises(InventoryError, match=r"xOff: no value the lab can reach: no multiple of its step 0.25 m"):
        resolve(parse_inventory(SPHERE, {"variables": {"xOff": {"range": [0.01, 0.05], "step": 0.25}}}), sphere)
    # An inventory of the settings is checked when the advisor is made.
    with pytest.raises(InventoryError, match="advise.inventory.sphere_dropping.variables.xOff"):
        Advisor(sphere, AdviseSettings(inventory={"sphere_dropping": {"variables": {"xOff": {"range": [0.2, 0.25]}}}}))
    # Categories in any case, as everywhere.
    inv = parse_inventory(SPHERE, {"variables": {"contColor": {"categories": ["red", "BLUE"]}}})
    assert inv.reach("contColor").categories == ("Red", "Blue")


# --- through predict and serve ----------------------------------------------------------------
def test_predict_reads_an_inventory_file(tmp_path, sphere, capsys):
    from pipeline.cli import main

    folder = tmp_path / "sphere_dropping"
    sphere.save(folder)
    path = tmp_path / "lab.yaml"
    path.write_text(yaml.safe_dump({"objects": CONTAINERS}))
    # Rated by the cell's own bound (neighbours 0): this small model's cells rated with their
    # neighbours reach no container correction.
    params = tmp_path / "params.yaml"
    params.write_text("advise: {neighbours: 0}\n")
    argv = ["predict", str(folder), *[f"{k}={v}" for k, v in SPHERE_BAD.items()], "--epsilon", "0.85", "--json",
            "--params", str(params)]
    assert main([*argv, "--inventory", str(path)]) == 0
    got = json.loads(capsys.readouterr().out)
    # predict with those params is the API with the same settings (rated by the bound).
    expected = Advisor(sphere, epsilon=0.85, neighbours=0).advise(SPHERE_BAD, inventory={"objects": CONTAINERS})
    assert got["lab_object"] == expected.lab_object and got["advised"] == expected.advised
    assert got["lab_object"] in {c["name"] for c in CONTAINERS}
    json_path = tmp_path / "lab.json"
    json_path.write_text(json.dumps({"objects": CONTAINERS}))
    assert main([*argv, "--inventory", str(json_path)]) == 0
    assert json.loads(capsys.readouterr().out) == got
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump({"objects": [{"name": "mug", "contType": "Mug", "contSize": 0.1, "contHeight": 0.1}]}))
    assert main([*argv, "--inventory", str(bad)]) == 2
    assert f"--inventory {bad}.objects[0] (mug).contType: 'Mug' is not a contType" in capsys.readouterr().err
    assert main([*argv, "--inventory", str(tmp_path / "none.yaml")]) == 2
    assert "none.yaml: file not found" in capsys.readouterr().err


def test_serve_takes_an_inventory_in_the_request(tmp_path, sphere):
    from pipeline.cli.predict import Params, make_advisor
    from pipeline.serve import AdviceService, ServedModel

    folder = tmp_path / "sphere_dropping"
    sphere.save(folder)
    svc = AdviceService([ServedModel("sphere_dropping", make_advisor(folder, Params(**PAPER)))])

    def post(body):
        return svc.handle("POST", "/advise", json.dumps(body).encode())

    status, body = post({"plan": SPHERE_BAD, "epsilon": 0.85, "inventory": {"objects": CONTAINERS}})
    assert status == 200 and body["lab_object"] == "glass-8" and body["advised"]["contSize"] == 0.08
    status, body = post({"plan": SPHERE_BAD, "inventory": {"objects": [
        {"name": "mug", "contType": "Mug", "contSize": 0.1, "contHeight": 0.1}]}})
    assert status == 400 and "'Mug' is not a contType of task 'sphere_dropping'" in body["error"]
    status, body = post({"plan": SPHERE_BAD, "inventory": {"variables": {"xOff": {"range": [0.2, 0.25]}}}})
    assert status == 400 and "xOff: no value the lab can reach" in body["error"]


def test_float_fuzz_keeps_the_last_multiple_of_the_step():
    iv = Intervals("xOff", (0.0, 0.1, 0.2, 0.3), ("x1", "x2", "x3"))
    # 0.3 / 0.1 is 2.9999999999999996 in floating point: 0.3 is the third multiple, x3's one.
    assert place(Reach(step=0.1), iv, 2, 0.29, 0.0) == 0.3
    assert place(Reach(step=0.1), iv, 1, 0.19, 0.0) == 0.2


def test_a_one_point_range_is_a_range():
    inv = parse_inventory(SPHERE, {"variables": {"xOff": {"range": [0.01, 0.01]}}})
    assert inv.reach("xOff").range == (0.01, 0.01)


def test_a_plan_keeps_its_own_container_when_the_fix_is_elsewhere(sphere):
    # A container the lab's list does not hold, planned too far right: the fix moves xOff and
    # leaves the container as planned (the inventory limits changes, not the plan).
    plan = {"xOff": 0.05, "yOff": 0.0, "contType": "Plate", "contSize": 0.25, "contHeight": 0.02}
    adv = Advisor(sphere, **PAPER, epsilon=0.7, min_support=5)
    free = adv.advise(plan)
    a = adv.advise(plan, inventory={"objects": CONTAINERS})
    assert free.changed == ["xOff"] and a.changed == ["xOff"] and a.lab_object is None
    assert a.advised == free.advised
    states = sphere.to_states(plan)[0]
    lab = {tuple(sphere.to_states({k: c[k] for k in ("contSize", "contHeight")})[0].values()) for c in CONTAINERS}
    assert (states["contSize"], states["contHeight"]) not in lab  # the plan's container is not the lab's


def test_of_two_fitting_containers_the_nearest_to_the_plan(sphere):
    glass9 = {"name": "glass-9", "contType": "Glass", "contSize": 0.09, "contHeight": 0.115}
    adv = Advisor(sphere, **PAPER, epsilon=0.85, min_support=5)
    for objects in ([glass9, CONTAINERS[2]], [CONTAINERS[2], glass9]):
        a = adv.advise(SPHERE_BAD, inventory={"objects": objects})
        assert a.lab_object == "glass-8" and a.advised["contSize"] == 0.08
    far = {"name": "glass-10", "contType": "Glass", "contSize": 0.10, "contHeight": 0.116}
    assert adv.advise(SPHERE_BAD, inventory={"objects": [far, glass9]}).lab_object == "glass-9"


def test_resolved_categories_are_the_search_allowed_states(sphere, cube):
    al = resolve(parse_inventory(SPHERE, {"variables": {"contColor": {"categories": ["blue", "Red"]}}}), sphere)
    # In the model's state order, whatever order the lab lists them in.
    assert al.allowed == (("contColor", ("Red", "Blue")),) and al.joint == ()
    al = resolve(parse_inventory(CUBE, {"variables": {"colorUp": {"categories": ["Green"]}}}), cube)
    assert al.allowed == (("colorUp", ("Green",)),)
    al = resolve(parse_inventory(SPHERE, {"objects": CONTAINERS}), sphere)
    names, combos = al.joint[0]
    assert names == ("contType", "contSize", "contHeight")
    assert combos == {tuple(sphere.to_states({k: c[k].capitalize() if isinstance(c[k], str) else c[k] for k in names})[0][k]
                            for k in names) for c in CONTAINERS}
    assert dict(al.allowed)["contType"] == ("Glass", "Plate", "Bowl")


def test_per_request_settings_and_inventories_are_bounded(tmp_path, cube, monkeypatch):
    import pipeline.advise
    from pipeline.cli.predict import Params, make_advisor
    from pipeline.serve import MAX_VARIANTS, AdviceService, ServedModel

    folder = tmp_path / "cube_stacking"
    cube.save(folder)
    # The cell's own rating: no fallback search, so the settings have one explainer.
    served = ServedModel("cube_stacking", make_advisor(folder, Params(min_support=5, neighbours=0)))
    svc = AdviceService([served])
    plan = {"xOff": 0.013, "yOff": 0.0, "dropOff": 0.01}
    for k in range(MAX_VARIANTS + 3):
        eps = 0.5 + k / 100
        status, body = svc.handle("POST", "/advise", json.dumps({"plan": plan, "epsilon": eps}).encode())
        assert status == 200 and body["epsilon"] == eps
        assert body["correct"] == (not body["p_success"] > eps)
    assert len(served.variants) == MAX_VARIANTS
    monkeypatch.setattr(pipeline.advise, "MAX_REQUEST_INVENTORIES", 3)
    adv = served.advisor
    own = adv.advise(BAD_X).to_json()
    iv = cube.intervals["yOff"]
    # Five inventories with five different allowed sets of yOff (from interval i up).
    for i in range(5):
        lo = iv.bounds(i)[1]
        adv.advise(BAD_X, inventory={"variables": {"yOff": {"range": [lo, 0.03]}}})
    assert len(adv._request_keys) == 3 and len(adv._explainers) == 4  # three, and the settings' own
    # The same allowed states share an explainer: no new key.
    adv.advise(BAD_X, inventory={"variables": {"yOff": {"range": [iv.bounds(4)[1], 0.03]}}})
    assert len(adv._request_keys) == 3
    # The settings' explainer survives the requests' inventories.
    assert adv.advise(BAD_X).to_json() == own == make_advisor(folder, Params(min_support=5, neighbours=0)).advise(
        BAD_X).to_json()
    assert len(adv._explainers) == 4


def test_the_params_inventory_reaches_every_advisor(tmp_path, sphere):
    from pipeline.cli.predict import Params, make_advisor
    from pipeline.cli.prevent import advise_params, advisor_for
    from pipeline.errors import WhyfailError
    from pipeline.serve import ServedModel

    folder = tmp_path / "sphere_dropping"
    sphere.save(folder)
    params = tmp_path / "params.yaml"
    params.write_text(yaml.safe_dump({"advise": {"epsilon": 0.85, "min_support": 5, **PAPER,
                                                 "inventory": {"sphere_dropping": {"objects": CONTAINERS}}}}))
    adv = advisor_for(str(folder), advise_params(str(params)))
    a = adv.advise(SPHERE_BAD)
    assert a.lab_object == "glass-8"
    assert a.to_json() == Advisor(sphere, **PAPER, epsilon=0.85, min_support=5).advise(
        SPHERE_BAD, inventory={"objects": CONTAINERS}).to_json()
    described = ServedModel("sphere_dropping", adv).describe()["inventory"]
    assert [o["name"] for o in described["objects"]] == ["bowl-23", "plate-17", "glass-8"]
    assert described["objects"][1]["contType"] == "Plate"  # as the spec spells it
    # Another task's inventory does not touch this one.
    other = Params(inventory={"cube_stacking": {"variables": {"xOff": {"step": 0.001}}}}, epsilon=0.85, min_support=5,
                   **PAPER)
    assert make_advisor(folder, other).advise(SPHERE_BAD).lab_object is None
    params.write_text(yaml.safe_dump({"advise": {"inventory": {"sphere_dropping": {"objects": [
        {"name": "mug", "contType": "Mug", "contSize": 0.1, "contHeight": 0.1}]}}}}))
    with pytest.raises(WhyfailError, match=r"advise.inventory.sphere_dropping.objects\[0\] \(mug\).contType: 'Mug'"):
        advisor_for(str(folder), advise_params(str(params)))


# --- a lab's container realized at its own size -------------------------------------------------
def test_realize_sets_the_knob_from_the_exact_size_inside_the_cell():
    from pipeline.explain.closed_loop import realize
    from pipeline.sim.simulator import load_scene_module

    scene = load_scene_module(SPHERE.scene)
    iv = {"contSize": Intervals("contSize", (0.05, 0.07, 0.09, 0.3), ("s1", "s2", "s3")),
          "contHeight": Intervals("contHeight", (0.01, 0.1, 0.2), ("h1", "h2"))}
    values = {"xOff": 0.0, "yOff": 0.0, "contType": "Glass", "scalingFactor": 0.5, "contColor": "red"}
    # the glass of rim 8 cm: its knob, not the midpoint of s2 (7-9 cm)
    out = realize(SPHERE, iv, values, {"contSize": "s2"}, ["contSize"], "nearest", None, scene, margin=0.5,
                  exact={"contSize": 0.081})
    assert out["scalingFactor"] == pytest.approx(scene.scaling_for_size("Glass", 0.081), rel=1e-12)
    mid = realize(SPHERE, iv, values, {"contSize": "s2"}, ["contSize"], "nearest", None, scene, margin=0.5)
    assert mid["scalingFactor"] == pytest.approx(scene.scaling_for_size("Glass", 0.08), rel=1e-12)
    # an exact size is kept even where the cell's interval ends before it (the lab's object
    # was chosen by its states; the scene's shape decides the rest)
    out = realize(SPHERE, iv, values, {"contSize": "s2"}, ["contSize"], "nearest", None, scene, margin=0.5,
                  exact={"contSize": 0.095})
    assert out["scalingFactor"] == pytest.approx(scene.scaling_for_size("Glass", 0.095), rel=1e-12)
    # the spec's first variable with an exact value sets the knob (contSize, in either order of
    # the change); the other follows the shape
    both = {"contSize": "s2", "contHeight": "h2"}
    out = realize(SPHERE, iv, values, both, ["contSize", "contHeight"], "nearest", None, scene, margin=0.5,
                  exact={"contSize": 0.08, "contHeight": 0.12})
    assert out["scalingFactor"] == pytest.approx(scene.scaling_for_size("Glass", 0.08), rel=1e-12)
    out = realize(SPHERE, iv, values, both, ["contHeight", "contSize"], "nearest", None, scene, margin=0.5,
                  exact={"contSize": 0.08, "contHeight": 0.12})
    assert out["scalingFactor"] == pytest.approx(scene.scaling_for_size("Glass", 0.08), rel=1e-12)
    out = realize(SPHERE, iv, values, both, ["contHeight", "contSize"], "nearest", None, scene, margin=0.5,
                  exact={"contHeight": 0.12})
    assert out["scalingFactor"] == pytest.approx(scene.scaling_for_height("Glass", 0.12), rel=1e-12)
    # never beyond the knob's physical range (scalingFactor 0.05-5)
    out = realize(SPHERE, iv, values, {"contSize": "s2"}, ["contSize"], "nearest", None, scene, margin=0.5,
                  exact={"contSize": 1e-4})
    assert out["scalingFactor"] == 0.05


def test_prevent_simulates_the_labs_container_at_its_own_size(sphere):
    """Episodes of the prevention experiment in real pybullet, the advice limited to the lab's
    containers: every advised run that changed the container ran it at the lab container's
    rim size as the scene measured it (not the middle of the advised size interval)."""
    from pipeline.advise import AdviseSettings
    from pipeline.prevent import run_episodes

    settings = AdviseSettings(**PAPER, epsilon=0.85, min_support=5, inventory={SPHERE.name: {"objects": CONTAINERS}})
    adv = Advisor(sphere, settings=settings)
    episodes = run_episodes(SPHERE, adv, "default", range(40), seed=7)
    sizes = {c["contSize"] for c in CONTAINERS}
    used = [e for e in episodes if "contSize" in e.changed and e.realizable]
    assert len(used) >= 3, [e.changed for e in episodes]
    for e in used:
        # (the scene measures the rim of the scaled mesh: within 0.2 mm of the size asked for)
        assert min(abs(e.realized["contSize"] - s) for s in sizes) < 2e-4, (e.k, e.realized)
