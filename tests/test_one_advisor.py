"""One advisor: the Python API, `whyfail predict --json` (a subprocess), a real `whyfail serve`
over HTTP and the advisor the prevent stage builds from params give the same answers for the
same plans (30 cube plans drawn as prevent draws them, 10 sphere plans), with the project's
params.yaml as the one source of their settings; adapted models by name in all of them; a
missing model says how to build it."""

from __future__ import annotations

import dataclasses
import http.client
import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
import yaml

from pipeline.advise import Advisor, AdviseSettings
from pipeline.causal.model import CausalModel, fit_model
from pipeline.causal.params import LearnParams
from pipeline.explain.records import record_json
from pipeline.explain.search import SearchSettings
from pipeline.tasks import load_task
from tests.factories import cube_and_adapted_models
from tests.planted import sphere_frame

REPO = Path(__file__).resolve().parents[1]
PARAMS = REPO / "params.yaml"
WHYFAIL = [sys.executable, "-c", "import sys; from pipeline.cli import main; sys.exit(main())"]
ENV = {**os.environ, "PYTHONPATH": str(REPO), "PYTHONUNBUFFERED": "1"}
TIMEOUT = 120.0
CUBE, SPHERE = load_task("cube_stacking"), load_task("sphere_dropping")


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    root = tmp_path_factory.mktemp("one_advisor")
    cube_and_adapted_models(root)
    fit_model(sphere_frame(20000, seed=3), SPHERE, LearnParams(cv={"folds": 0})).save(root / "models" / "sphere_dropping")
    return root


def cube_plans(n: int = 30) -> list[dict]:
    """Plans as the prevent stage draws them (its episodes' sampled values), model variables
    only; every third with its colours in lower case, as an operator might type them."""
    from pipeline.prevent import plan_of

    names = [v.name for v in CUBE.model_variables]
    out = []
    for k in range(n):
        values, _ = plan_of(CUBE, 1000, k)
        plan = {v: values[v] for v in names}
        if k % 3 == 0:
            plan["colorUp"] = plan["colorUp"].lower()
        out.append(plan)
    return out


def sphere_plans(n: int = 10) -> list[dict]:
    rng = np.random.default_rng(5)
    types = ["Glass", "Plate", "Bowl"]
    return [{"xOff": float(rng.uniform(-0.06, 0.06)), "yOff": float(rng.uniform(-0.06, 0.06)),
             "contType": types[k % 3].lower() if k % 2 else types[k % 3],
             "contSize": float(rng.uniform(0.063, 0.3)), "contHeight": float(rng.uniform(0.015, 0.19))}
            for k in range(n)]


def as_json(advice) -> dict:
    return json.loads(record_json(advice.to_json()))


def items(plan: dict) -> list[str]:
    return [f"{k}={v!r}" if isinstance(v, float) else f"{k}={v}" for k, v in plan.items()]


def predict_subprocess(model: str, plan: dict, *extra: str, cwd=REPO) -> tuple[int, str, str]:
    p = subprocess.run([*WHYFAIL, "predict", model, *items(plan), "--json", *extra], capture_output=True, text=True,
                       env=ENV, cwd=cwd, timeout=TIMEOUT)
    return p.returncode, p.stdout, p.stderr


class Server:
    """`whyfail serve` in a subprocess on a free loopback port."""

    def __init__(self, args: list[str], cwd):
        self.proc = subprocess.Popen([*WHYFAIL, "serve", *args, "--port", "0"], stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True, env=ENV, cwd=cwd)
        line = ""
        deadline = time.monotonic() + TIMEOUT
        while time.monotonic() < deadline:
            line = self.proc.stdout.readline()
            if "listening on" in line or self.proc.poll() is not None:
                break
        if "listening on" not in line:
            self.proc.kill()
            pytest.fail(f"serve did not start: {line!r} {self.proc.stderr.read()}")
        self.port = int(line.split("http://127.0.0.1:")[1].split()[0])

    def post(self, body: dict) -> tuple[int, dict]:
        c = http.client.HTTPConnection("127.0.0.1", self.port, timeout=60)
        c.request("POST", "/advise", body=json.dumps(body).encode(), headers={"Content-Type": "application/json"})
        r = c.getresponse()
        out = r.status, json.loads(r.read())
        c.close()
        return out

    def get(self, path: str) -> dict:
        c = http.client.HTTPConnection("127.0.0.1", self.port, timeout=60)
        c.request("GET", path)
        out = json.loads(c.getresponse().read())
        c.close()
        return out

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()


@pytest.fixture(scope="module")
def server(root):
    s = Server(["models/cube_stacking", "models/sphere_dropping", "cube_stacking@ur3", "--params", str(PARAMS)], root)
    yield s
    s.stop()


def test_params_yaml_is_the_advisors_defaults():
    """The advise section of params.yaml, AdviseSettings' defaults, predict's Params defaults
    agree; explain's defaults are the search's."""
    from pipeline.cli.explain import Params as ExplainParams
    from pipeline.cli.predict import Params as AdviseParams

    raw = yaml.safe_load(PARAMS.read_text())
    d = AdviseSettings()
    for key in ("epsilon", "min_support", "margin", "max_changes", "max_nodes", "quantile", "shrink", "neighbours",
                "fallback_gain", "fallback_depth"):
        assert raw["advise"][key] == getattr(d, key) == getattr(AdviseParams(), key), key
    assert (d.epsilon, d.margin) == (0.95, 0.5)
    assert AdviseParams().settings() == d and raw["advise"].get("inventory", {}) == {}
    e = ExplainParams()
    s = SearchSettings()
    assert (e.epsilon, e.min_support, e.max_changes, e.max_nodes) == (s.epsilon, s.min_support, s.max_changes,
                                                                      s.max_nodes)
    assert raw["explain"]["epsilon"] == s.epsilon and raw["explain"]["min_support"] == s.min_support
    # The API's advisor searches in the task's priority, as predict and serve do.
    assert d.priority_of(CUBE) == tuple(load_task_priority("cube_stacking"))


def load_task_priority(task: str) -> list[str]:
    from pipeline.tasks import task_defaults

    return task_defaults("explain", "priority")[task]


def test_the_four_advisors_answer_alike(root, server):
    from pipeline.cli.prevent import advise_params, advisor_for

    cases = [("cube_stacking", p) for p in cube_plans()] + [("sphere_dropping", p) for p in sphere_plans()]
    folders = {t: root / "models" / t for t in ("cube_stacking", "sphere_dropping")}
    api = {t: Advisor(f) for t, f in folders.items()}  # the API at its defaults
    prevent = {t: advisor_for(str(f), advise_params(str(PARAMS))) for t, f in folders.items()}
    with ThreadPoolExecutor(2) as pool:
        cli = list(pool.map(lambda c: predict_subprocess(str(folders[c[0]]), c[1], "--params", str(PARAMS)), cases))
    corrected = 0
    for (task, plan), (code, out, err) in zip(cases, cli):
        expected = as_json(api[task].advise(plan))
        assert code == 0, err
        assert json.loads(out) == expected, plan
        status, body = server.post({"model": task, "plan": plan})
        assert status == 200 and body == {"model": task, **expected}, plan
        assert as_json(prevent[task].advise(plan)) == expected, plan
        corrected += expected["found"]
        # Categories in any case, read as the spec spells them.
        for v in ("colorUp", "contType"):
            if v in plan:
                assert expected["plan"][v] == plan[v].capitalize()
    # The plans exercise corrections as well as plans left alone.
    assert 5 <= corrected < len(cases)


def test_epsilon_and_margin_from_the_command_line_and_the_request(root, server):
    folder = root / "models" / "cube_stacking"
    plan = {"xOff": 0.013, "yOff": 0.0, "dropOff": 0.01}
    default = Advisor(folder).advise(plan)
    low = Advisor(folder, epsilon=0.3, margin=0.1).advise(plan)
    # The plan is rated (with its cell's neighbours) between 0.3 and 0.95: corrected at the
    # default (the best rated correction, which moves xOff), left alone at 0.3.
    assert 0.3 < default.p_success <= 0.95 and default.found and "xOff" in default.changed and not low.correct
    code, out, err = predict_subprocess(str(folder), plan, "--epsilon", "0.3", "--margin", "0.1")
    assert code == 0, err
    assert json.loads(out) == as_json(low)
    status, body = server.post({"model": "cube_stacking", "plan": plan, "epsilon": 0.3, "margin": 0.1})
    assert status == 200 and body == {"model": "cube_stacking", **as_json(low)}
    # The margin places the corrected value: 0.1 and 0.5 of the interval's width inside.
    m = CausalModel.load(folder)
    lo, hi = m.intervals["xOff"].bounds(list(m.intervals["xOff"].labels).index(default.advised_intervals["xOff"]))
    at_01 = Advisor(folder, margin=0.1).advise(plan)
    assert default.advised["xOff"] == pytest.approx((lo + hi) / 2)
    assert at_01.advised["xOff"] == pytest.approx(hi - 0.1 * (hi - lo)) and at_01.margin == 0.1
    status, body = server.post({"model": "cube_stacking", "plan": plan, "margin": 0.1})
    assert status == 200 and body["advised"] == at_01.advised
    # The served settings stay the default for requests that give none.
    assert server.post({"model": "cube_stacking", "plan": plan})[1]["epsilon"] == 0.95


@pytest.mark.parametrize("flag,value,message", [
    ("--epsilon", "1", "--epsilon must be a number in (0, 1), got 1.0"),
    ("--epsilon", "0", "--epsilon must be a number in (0, 1), got 0.0"),
    ("--margin", "0.51", "--margin must be a number in (0, 0.5], got 0.51"),
    ("--margin", "0", "--margin must be a number in (0, 0.5], got 0.0"),
])
def test_bad_settings_on_the_command_line(root, flag, value, message, capsys):
    from pipeline.cli import main

    argv = ["predict", str(root / "models" / "cube_stacking"), "xOff=0", "yOff=0", "dropOff=0.01", flag, value]
    assert main(argv) == 2
    assert message in capsys.readouterr().err


def test_edges_of_the_settings_are_accepted(root, capsys):
    from pipeline.cli import main

    folder = str(root / "models" / "cube_stacking")
    assert main(["predict", folder, "xOff=0", "yOff=0", "dropOff=0.01", "--margin", "0.5", "--epsilon", "0.999",
                 "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["epsilon"] == 0.999


@pytest.mark.parametrize("extra,message", [
    ({"epsilon": 1.0}, "epsilon must be a number in (0, 1), got 1.0"),
    ({"epsilon": 0}, "epsilon must be a number in (0, 1), got 0"),
    ({"epsilon": "0.9"}, "epsilon must be a number in (0, 1), got '0.9'"),
    ({"epsilon": True}, "epsilon must be a number in (0, 1), got True"),
    ({"margin": 0.6}, "margin must be a number in (0, 0.5], got 0.6"),
    ({"margin": 0.0}, "margin must be a number in (0, 0.5], got 0.0"),
    ({"inventory": [1]}, "inventory: expected an object"),
])
def test_bad_settings_in_a_request_get_400(server, extra, message):
    status, body = server.post({"model": "cube_stacking", "plan": {"xOff": 0.0, "yOff": 0.0, "dropOff": 0.01}, **extra})
    assert status == 400 and message in body["error"], body


def test_categories_in_any_case_as_ingest_reads_them(root):
    from pipeline.explain.query import parse_assignments
    from pipeline.ingest import _category

    assert parse_assignments(SPHERE, ["contCurvature=low", "contType=BOWL", "contColor=ReD"]) == {
        "contCurvature": "Low", "contType": "Bowl", "contColor": "Red"}
    for raw in ("low", "LOW", "Low", "none"):
        assert _category(SPHERE.variable("contCurvature"), raw)[0] == parse_assignments(SPHERE, [f"contCurvature={raw}"])[
            "contCurvature"]
    from pipeline.errors import QueryError

    with pytest.raises(QueryError, match="not a category of contCurvature"):
        parse_assignments(SPHERE, ["contCurvature=lo"])
    plan = {"xOff": 0.0, "yOff": 0.0, "contType": "glass", "contSize": 0.07, "contHeight": 0.18}
    a = Advisor(root / "models" / "sphere_dropping").advise(plan)
    assert a.plan["contType"] == "Glass" and a.intervals["contType"] == "Glass"


def test_adapted_models_by_name_in_predict_serve_and_prevent(root, server):
    adapted = CausalModel.load(root / "models" / "cube_stacking@ur3")
    sim = CausalModel.load(root / "models" / "cube_stacking")
    plan = {"xOff": 0.0, "yOff": 0.0, "dropOff": 0.09}
    a, s = Advisor(adapted).advise(plan), Advisor(sim).advise(plan)
    # The robot fails more from high drops: the adapted model rates the plan lower.
    assert a.p_success < s.p_success
    code, out, err = predict_subprocess("cube_stacking@ur3", plan, cwd=root)
    assert code == 0, err
    assert json.loads(out) == as_json(a)
    status, body = server.post({"model": "cube_stacking@ur3", "plan": plan})
    assert status == 200 and body == {"model": "cube_stacking@ur3", **as_json(a)}
    served = {m["name"]: m for m in server.get("/models")["models"]}
    assert served["cube_stacking@ur3"]["robot"] == "ur3" and served["cube_stacking"]["robot"] is None
    # prevent: the adapted model by name, its figures under its own key beside the task's.
    p = subprocess.run([*WHYFAIL, "prevent", "cube_stacking", "cube_stacking@ur3", "--episodes", "3", "--workers", "1",
                        "--out", "prevention.json", "--params", str(PARAMS)],
                       capture_output=True, text=True, env=ENV, cwd=root, timeout=600)
    assert p.returncode == 0, p.stderr
    metrics = json.loads((root / "prevention.json").read_text())
    assert set(metrics) == {"cube_stacking", "cube_stacking@ur3"}
    assert metrics["cube_stacking@ur3"]["model"] == "cube_stacking@ur3"
    assert metrics["cube_stacking@ur3"]["default"]["episodes"] == 3


def test_a_missing_model_says_how_to_build_it(tmp_path):
    code, out, err = predict_subprocess("cube_stacking", {"xOff": 0.0, "yOff": 0.0, "dropOff": 0.01}, cwd=tmp_path)
    assert code == 2 and out == ""
    assert ("no model at models/cube_stacking: build it with 'dvc repro learn@cube_stacking' or 'whyfail learn "
            "data/cube_stacking/trials.parquet --task cube_stacking --out models/cube_stacking'") in err
    code, _, err = predict_subprocess("cube_stacking@ur3", {"xOff": 0.0}, cwd=tmp_path)
    assert code == 2 and "no model at models/cube_stacking@ur3: build it with 'dvc repro adapt@cube_stacking-ur3'" in err
    assert "--robot ur3 --out models/cube_stacking@ur3" in err
    code, _, err = predict_subprocess("elsewhere/cube_stacking", {"xOff": 0.0}, cwd=tmp_path)
    assert code == 2 and "no model at elsewhere/cube_stacking: build it with" in err
    code, _, err = predict_subprocess("nothing_here", {"xOff": 0.0}, cwd=tmp_path)
    assert code == 2 and "'nothing_here' is not a task" in err
    # serve and prevent say the same.
    p = subprocess.run([*WHYFAIL, "prevent", "sphere_dropping", "--episodes", "1"], capture_output=True, text=True,
                       env=ENV, cwd=tmp_path, timeout=TIMEOUT)
    assert p.returncode == 2 and "no model at models/sphere_dropping: build it with 'dvc repro learn@sphere_dropping'" in p.stderr


class WithInterval:
    """A model offering `p_interval` (the robust wrapper's hook), here P +- 0.05 of the cell."""

    def __init__(self, model):
        self._m = model
        self.asked: list[dict] = []

    def __getattr__(self, name):
        return getattr(self._m, name)

    def p_interval(self, states):
        self.asked.append(dict(states))
        p = float(self._m.p_goal({}, dict(states)))
        return {"p": p, "low": max(0.0, p - 0.05), "high": min(1.0, p + 0.05), "level": 0.9}


def test_promises_come_from_the_models_p_interval(root):
    sim = CausalModel.load(root / "models" / "cube_stacking")
    plan = {"xOff": 0.025, "yOff": 0.0, "dropOff": 0.01}
    # Rated by the point estimate, a CausalModel has no p_interval: no promise.
    plain = Advisor(sim, rating="estimate").advise(plan)
    assert plain.promise is None and plain.plan_promise is None
    assert plain.to_json()["promise"] is None and "plan_promise" in plain.to_json()
    wrapped = WithInterval(sim)
    a = Advisor(wrapped, rating="estimate").advise(plan)
    assert a.found and a.changed == ["xOff"]
    parents = sim.parents(sim.outcome)
    assert a.plan_promise == {"p": pytest.approx(plain.p_success), "low": pytest.approx(plain.p_success - 0.05),
                              "high": pytest.approx(plain.p_success + 0.05), "level": 0.9}
    assert a.promise["p"] == pytest.approx(a.p_advised)
    # Asked with the outcome's parents only: the advised states, and the plan's.
    assert {p: a.advised_intervals[p] for p in parents} in wrapped.asked
    assert {p: a.intervals[p] for p in parents} in wrapped.asked
    assert all(set(q) == set(parents) for q in wrapped.asked)
    assert dataclasses.asdict(a)["promise"] == a.promise


def test_serve_takes_epsilon_and_margin_flags(root):
    folder = root / "models" / "cube_stacking"
    plan = {"xOff": 0.013, "yOff": 0.0, "dropOff": 0.01}
    s = Server(["models/cube_stacking", "--epsilon", "0.6", "--margin", "0.1"], root)
    try:
        served = s.get("/models")["models"][0]
        assert (served["epsilon"], served["margin"]) == (0.6, 0.1)
        status, body = s.post({"plan": plan})
        assert status == 200 and body == {"model": "cube_stacking", **as_json(Advisor(folder, epsilon=0.6, margin=0.1)
                                                                             .advise(plan))}
        # A request's own epsilon still wins for its answer.
        status, body = s.post({"plan": plan, "epsilon": 0.95})
        assert body == {"model": "cube_stacking", **as_json(Advisor(folder, epsilon=0.95, margin=0.1).advise(plan))}
    finally:
        s.stop()
    p = subprocess.run([*WHYFAIL, "serve", "models/cube_stacking", "--epsilon", "1.5", "--port", "0"],
                       capture_output=True, text=True, env=ENV, cwd=root, timeout=TIMEOUT)
    assert p.returncode == 2 and "--epsilon must be a number in (0, 1), got 1.5" in p.stderr and "listening" not in p.stdout


def test_a_tasks_own_settings_in_the_api_predict_serve_and_prevent(root, tmp_path):
    """advise.tasks.cube_stacking.epsilon: the cube's advisor takes it in the API, predict,
    serve and prevent alike; the sphere keeps the common epsilon; a command-line flag wins."""
    from pipeline.cli.predict import Params as AdviseParams
    from pipeline.cli.prevent import advise_params, advisor_for

    raw = yaml.safe_load(PARAMS.read_text())
    raw["advise"]["tasks"] = {"cube_stacking": {"epsilon": 0.6}}
    raw["advise"]["neighbours"] = 0  # the cell's own bound: the plan below is rated in (0.6, 0.95)
    params = tmp_path / "params.yaml"
    params.write_text(yaml.safe_dump(raw, sort_keys=False))
    cube, sphere = (str(root / "models" / t) for t in ("cube_stacking", "sphere_dropping"))
    plan = {"xOff": 0.013, "yOff": 0.0, "dropOff": 0.01}  # rated between 0.6 and 0.95
    settings = AdviseParams(**raw["advise"]).settings()
    own = Advisor(cube, settings).advise(plan)
    assert own.epsilon == 0.6 and not own.correct
    assert as_json(own) == as_json(Advisor(cube, epsilon=0.6, neighbours=0).advise(plan))
    assert Advisor(sphere, settings).epsilon == 0.95 == advisor_for(sphere, advise_params(str(params))).epsilon
    assert advisor_for(cube, advise_params(str(params))).epsilon == 0.6
    # A keyword override (the API) or a flag (predict, serve) wins over the task's own.
    assert Advisor(cube, settings, epsilon=0.9).epsilon == 0.9
    code, out, err = predict_subprocess(cube, plan, "--params", str(params))
    assert code == 0, err
    assert json.loads(out) == as_json(own)
    code, out, err = predict_subprocess(cube, plan, "--params", str(params), "--epsilon", "0.9")
    assert code == 0 and json.loads(out)["epsilon"] == 0.9 and json.loads(out)["correct"], err
    s = Server([cube, sphere, "--params", str(params)], root)
    try:
        served = {m["task"]: m["epsilon"] for m in s.get("/models")["models"]}
        assert served == {"cube_stacking": 0.6, "sphere_dropping": 0.95}
        status, body = s.post({"model": "cube_stacking", "plan": plan})
        assert status == 200 and body == {"model": "cube_stacking", **as_json(own)}
    finally:
        s.stop()
    p = subprocess.run([*WHYFAIL, "prevent", cube, sphere, "--episodes", "2", "--workers", "1",
                        "--out", str(tmp_path / "prevention.json"), "--params", str(params)],
                       capture_output=True, text=True, env=ENV, cwd=root, timeout=600)
    assert p.returncode == 0, p.stderr
    metrics = json.loads((tmp_path / "prevention.json").read_text())
    assert {t: m["advisor"]["epsilon"] for t, m in metrics.items()} == {"cube_stacking": 0.6, "sphere_dropping": 0.95}


@pytest.mark.parametrize("own,message", [
    ({"epsilon": 1.5}, r"advise\.tasks\.cube_stacking\.epsilon|tasks.*epsilon"),
    ({"epsilom": 0.9}, r"epsilom"),
])
def test_bad_task_settings_are_refused_naming_them(tmp_path, own, message):
    from pipeline.cli.predict import Params as AdviseParams
    from pipeline.errors import ParamsError
    from pipeline.params import load_section

    raw = yaml.safe_load(PARAMS.read_text())
    raw["advise"]["tasks"] = {"cube_stacking": own}
    params = tmp_path / "params.yaml"
    params.write_text(yaml.safe_dump(raw, sort_keys=False))
    with pytest.raises(ParamsError, match=message):
        load_section(params, "advise", AdviseParams)
    with pytest.raises(ValueError, match="tasks.cube_stacking"):
        AdviseSettings(tasks={"cube_stacking": own})


def test_for_task_replaces_only_the_tasks_own_settings():
    s = AdviseSettings(min_support=7, tasks={"cube_tower": {"epsilon": 0.85, "fallback_gain": None}})
    tower, cube = s.for_task("cube_tower"), s.for_task("cube_stacking")
    assert (tower.epsilon, tower.fallback_gain, tower.min_support, tower.tasks) == (0.85, None, 7, {})
    assert cube == s and (cube.epsilon, cube.fallback_gain) == (0.95, 0.05)
