"""The advice service's logic (pipeline/serve.py) without a socket: routes, the request checks
in the order they are made, the per-request advisors kept, the models' descriptions, the
HTTP limits' checks and the access policy, each at the edge of what it accepts."""

from __future__ import annotations

import json

import pytest

import pipeline.serve
from pipeline.advise import Advisor
from pipeline.errors import ParamsError, WhyfailError
from pipeline.serve import (
    MAX_VARIANTS, AccessPolicy, AdviceService, BodyRefused, Limits, ServedModel, host_name, load_models, nesting_depth,
    parse_json_body,
)
from pipeline.tasks import load_task
from tests.planted import cube_frame

CUBE = load_task("cube_stacking")
PLAN = {"xOff": 0.025, "yOff": 0.0, "dropOff": 0.01}


@pytest.fixture(scope="module")
def advisor():
    from pipeline.causal.model import fit_model
    from pipeline.causal.params import LearnParams

    m = fit_model(cube_frame(30000, seed=4), CUBE, LearnParams(labels={"dropOff": "z"}, cv={"folds": 0}))
    return Advisor(m, rating="estimate", fallback_gain=None, epsilon=0.8, min_support=5)


def post(svc, body, path="/advise"):
    raw = body if isinstance(body, bytes) else json.dumps(body).encode()
    return svc.handle("POST", path, raw)


# --- the body's limits -----------------------------------------------------------------------
def test_nesting_is_counted_only_where_the_brackets_are_many():
    assert nesting_depth(b"[]") == 1 and nesting_depth(b"[][]") == 1 and nesting_depth(b"[[]][[[]]]") == 3
    assert nesting_depth(b'"[["') == 0 and nesting_depth(b"") == 0
    # Exactly max_depth brackets: not scanned, accepted; one nested more: refused.
    assert parse_json_body(b"[[[]]]", max_depth=3) == [[[]]]
    assert parse_json_body(b"[[], [], []]", max_depth=3) == [[], [], []]  # 4 brackets, depth 2
    assert parse_json_body(b"[[[]], []]", max_depth=3) == [[[]], []]  # 4 brackets, depth 3: at the limit
    with pytest.raises(BodyRefused, match="4 deep; at most 3"):  # objects count as arrays do
        parse_json_body(b'{"a": {"b": {"c": {}}}}', max_depth=3)
    with pytest.raises(BodyRefused, match="4 deep; at most 3"):
        parse_json_body(b'[{"b": [{}]}]', max_depth=3)
    with pytest.raises(BodyRefused, match="nests arrays/objects 4 deep; at most 3"):
        parse_json_body(b"[[[[]]]]", max_depth=3)
    with pytest.raises(BodyRefused, match=r"number literal of 3 characters \(1.5\.\.\.\); at most 2"):
        parse_json_body(b"[1.5]", max_number=2)
    assert parse_json_body(b"[15, 1.5]", max_number=3) == [15, 1.5]
    assert isinstance(parse_json_body(b"[15]")[0], int) and isinstance(parse_json_body(b"[1.0]")[0], float)


# --- routes ----------------------------------------------------------------------------------
def test_routes_methods_and_paths(advisor):
    svc = AdviceService([ServedModel("cube", advisor), ServedModel("gone", error="no such folder")])
    assert svc.handle("GET", "/health", None) == (200, {"status": "degraded", "models": 2, "unavailable": ["gone"]})
    assert svc.handle("GET", "/health/?x=1", None)[0] == 200  # a trailing slash and a query string
    assert svc.handle("POST", "/health", b"") == (405, {"error": "POST /health: use GET"})
    assert svc.handle("POST", "/models", b"") == (405, {"error": "POST /models: use GET"})
    assert svc.handle("GET", "/advise", None) == (405, {"error": "GET /advise: use POST with a JSON body"})
    assert svc.handle("GET", "/", None)[0] == 404 and svc.handle("GET", "", None)[0] == 404
    assert svc.handle("GET", "/nothing", None) == (
        404, {"error": "no route /nothing; routes: GET /health, GET /models, POST /advise"})
    ok = AdviceService([ServedModel("cube", advisor)])
    assert ok.handle("GET", "/health", None) == (200, {"status": "ok", "models": 1, "unavailable": []})
    models = svc.handle("GET", "/models", None)[1]["models"]
    assert [m["name"] for m in models] == ["cube", "gone"]
    assert models[1] == {"name": "gone", "available": False, "error": "no such folder"}
    d = models[0]
    assert d["available"] and d["error"] is None and d["task"] == "cube_stacking" and d["outcome"] == "onTop"
    assert (d["epsilon"], d["margin"], d["min_support"], d["robot"], d["inventory"]) == (0.8, 0.5, 5, None, None)
    x = next(v for v in d["variables"] if v["name"] == "xOff")
    assert x["action"] == 0 and x["categories"] is None and x["physical_range"] == list(CUBE.variable("xOff").physical_range)
    # An adapted model names its robot.
    import dataclasses

    adapted = Advisor(dataclasses.replace(advisor.model_, adaptation={"robot": "ur3"}), advisor.settings)
    assert ServedModel("cube@ur3", adapted).describe()["robot"] == "ur3"
    c = next(v for v in d["variables"] if v["name"] == "colorUp")
    assert c["categories"] == list(CUBE.variable("colorUp").categories) and c["physical_range"] is None


def test_an_unexpected_error_is_a_500_and_the_service_goes_on(advisor):
    class Broken:
        def describe(self):
            raise RuntimeError("boom")

    svc = AdviceService([ServedModel("cube", advisor)])
    svc.models["broken"] = Broken()
    assert svc.handle("GET", "/models", None) == (500, {"error": "internal error: RuntimeError: boom"})
    assert svc.handle("GET", "/health", None)[0] == 500  # Broken has no advisor attribute either
    del svc.models["broken"]
    assert svc.handle("GET", "/health", None)[0] == 200


# --- POST /advise, its checks in order -------------------------------------------------------
def test_advise_checks_each_field(advisor):
    one = AdviceService([ServedModel("cube", advisor)])
    two = AdviceService([ServedModel("cube", advisor), ServedModel("gone", error="broken folder")])
    assert post(one, b"[1]") == (400, {"error": "request body must be a JSON object, got list"})
    assert post(one, b"\xff")[0] == 400 and post(one, b"{")[1]["error"].startswith("request body is not valid JSON")
    assert post(one, {"plan": PLAN, "foo": 1, "bar": 2}) == (
        400, {"error": "unknown request field(s) bar, foo; fields: model, plan, history, epsilon, margin, inventory"})
    assert post(one, {"plan": PLAN, "epsilon": 1.5}) == (400, {"error": "epsilon must be a number in (0, 1), got 1.5"})
    assert post(one, {"plan": PLAN, "margin": 0.7}) == (400, {"error": "margin must be a number in (0, 0.5], got 0.7"})
    assert post(one, {"plan": PLAN, "inventory": [1]}) == (
        400, {"error": "inventory: expected an object with 'variables' and/or 'objects', got list"})
    assert post(two, {"plan": PLAN}) == (400, {"error": 'name the model: "model" is one of cube, gone'})
    assert post(two, {"plan": PLAN, "model": "nope"}) == (404, {"error": "no model 'nope'; served: cube, gone"})
    assert post(two, {"plan": PLAN, "model": ["cube"]})[0] == 404
    assert post(two, {"plan": PLAN, "model": "gone"}) == (503, {"error": "model 'gone' is unavailable: broken folder"})
    assert post(one, {}) == (400, {"error": 'no "plan": give {"plan": {name: value, ...}}'})
    assert post(one, {"plan": [1]}) == (400, {"error": "plan: expected an object {name: value}, got list"})
    assert post(one, {"plan": {"xOff": 9.0, "yOff": 0.0, "dropOff": 0.01}})[0] == 400  # the Advisor's QueryError
    # Null settings are the served ones; a served model named or not.
    status, body = post(two, {"plan": PLAN, "model": "cube", "epsilon": None, "margin": None, "inventory": None})
    assert status == 200 and body == {"model": "cube", **advisor.advise(PLAN).to_json()}
    assert post(one, {"plan": PLAN})[1] == body
    # An inventory object is the request's (the Advisor's inventory= argument).
    inv = {"variables": {"yOff": {"range": [-0.03, 0.03]}}}
    status, body = post(one, {"plan": PLAN, "inventory": inv})
    assert status == 200 and body == {"model": "cube", **advisor.advise(PLAN, inventory=inv).to_json()}


def test_a_requests_settings_get_their_own_advisor_and_the_latest_are_kept(advisor, monkeypatch):
    served = ServedModel("cube", advisor)
    assert served.advisor_at(None, None) is advisor and served.advisor_at(0.8, 0.5) is advisor
    assert served.variants == {}
    a = served.advisor_at(0.6, None)
    assert (a.epsilon, a.margin, a.min_support) == (0.6, 0.5, 5) and a is not advisor
    b = served.advisor_at(None, 0.25)
    assert (b.epsilon, b.margin) == (0.8, 0.25)
    assert served.advisor_at(0.6, 0.5) is a and list(served.variants) == [(0.8, 0.25), (0.6, 0.5)]
    monkeypatch.setattr(pipeline.serve, "MAX_VARIANTS", 2)
    c = served.advisor_at(0.7, 0.5)
    # The least recently asked, (0.8, 0.25), made room.
    assert list(served.variants) == [(0.6, 0.5), (0.7, 0.5)] and served.variants[(0.7, 0.5)] is c
    assert served.advisor_at(0.6, 0.5) is a and served.advisor_at(0.8, 0.25) is not b
    # The cap docs/serve.md states.
    from pathlib import Path

    docs = (Path(__file__).resolve().parents[1] / "docs" / "serve.md").read_text()
    assert f"an advisor for each of the {MAX_VARIANTS} most recent pairs" in " ".join(docs.split())


def test_models_load_by_folder_name_and_a_failure_is_kept():
    def make(place):
        if "bad" in place:
            raise WhyfailError(f"{place}: no model")
        return f"advisor of {place}"

    out = load_models(["models/cube_stacking", "elsewhere/bad", "sphere_dropping"], make)
    assert [(m.name, m.advisor, m.error) for m in out] == [
        ("cube_stacking", "advisor of models/cube_stacking", ""), ("bad", None, "elsewhere/bad: no model"),
        ("sphere_dropping", "advisor of sphere_dropping", "")]
    with pytest.raises(WhyfailError, match="two models named 'cube_stacking'"):
        load_models(["a/cube_stacking", "b/cube_stacking"], make)


# --- the HTTP layer's limits and policy ------------------------------------------------------
def test_the_limits_are_checked_at_their_edges():
    assert Limits(max_connections=1, idle_timeout=1e-6, header_timeout=1e-6, body_timeout=1e-6).max_connections == 1
    for bad, msg in (({"max_connections": 0}, "--max-connections 0: must be at least 1"),
                     ({"idle_timeout": 0.0}, "--idle-timeout 0.0: must be a positive"),
                     ({"header_timeout": -1.0}, "--header-timeout -1.0: must be a positive"),
                     ({"body_timeout": 0.0}, "--body-timeout 0.0: must be a positive")):
        with pytest.raises(ParamsError, match=msg):
            Limits(**bad)


def test_host_names_and_the_access_policy():
    assert host_name(" Example.ORG:80 ") == "example.org" and host_name("::1") == "::1"
    assert host_name("[::1]") == "[::1]" and host_name("a:b:c") == "a:b:c"
    p = AccessPolicy(origins=frozenset({"http://lab.test"}), token="s3cret")
    auth = "Bearer s3cret"
    assert p.refuse("GET", None, None, auth) == (400, {"error": "no Host header"})
    assert p.refuse("GET", "evil.test", None, auth)[0] == 403
    assert p.refuse("GET", "localhost:1", "http://other.test", auth)[0] == 403
    assert p.refuse("GET", "localhost:1", "HTTP://LAB.TEST", auth) is None  # an origin in any case
    # A preflight from an allowed origin needs no token; any other request does.
    assert p.refuse("OPTIONS", "localhost:1", "http://lab.test", None) is None
    assert p.refuse("OPTIONS", "localhost:1", None, None)[0] == 401
    assert p.refuse("GET", "localhost:1", "http://lab.test", None)[0] == 401  # an allowed origin still needs it
    assert p.refuse("GET", "localhost:1", None, None) == (401, {"error": "no Authorization header: send Authorization: Bearer <token>"})
    assert p.refuse("GET", "localhost:1", None, "Bearer nope") == (401, {"error": "wrong token: send Authorization: Bearer <token>"})
    assert p.refuse("GET", "localhost:1", None, "Basic s3cret")[0] == 401
    assert p.refuse("GET", "127.0.0.1:8765", None, "bearer  s3cret ") is None
    assert AccessPolicy().refuse("GET", "[::1]:8765", None, None) is None


def test_a_long_number_literal_is_named_by_its_first_twelve_characters():
    with pytest.raises(BodyRefused, match=r"^number literal of 20 characters \(123456789012\.\.\.\); at most 16$"):
        parse_json_body(b"[" + b"1234567890" * 2 + b"]", max_number=16)


def test_the_limits_table_of_docs_serve_md_gives_the_defaults():
    """docs/serve.md, "Timeouts and limits": each default as the code has it."""
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "docs" / "serve.md").read_text()
    rows = {cells[0]: cells[1] for line in text.splitlines() if line.startswith("| ")
            for cells in [[c.strip() for c in line.strip("|").split("|")]] if len(cells) >= 2}
    d = Limits()
    assert rows["request body"] == f"{pipeline.serve.MAX_BODY_BYTES:,} bytes"
    assert rows["time for a request head, from its first byte"] == f"{d.header_timeout:g} s"
    assert rows["time for a request body, from the end of its head"] == f"{d.body_timeout:g} s"
    assert rows["idle connection (before its first request, or after an answer)"] == f"{d.idle_timeout:g} s"
    assert rows["connections open at once"] == f"{d.max_connections}"
    assert rows["incomplete request head"] == f"{d.max_head // 1024} KB" and d.max_head % 1024 == 0
    assert rows["JSON number literal"] == f"{pipeline.serve.MAX_NUMBER_CHARS} characters"
    assert rows["JSON nesting (arrays and objects)"] == f"{pipeline.serve.MAX_DEPTH}"
    assert rows["answers in flight at shutdown"] == f"{d.shutdown_timeout:g} s"
