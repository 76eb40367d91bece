"""`whyfail serve` in a subprocess on a free loopback port, real HTTP requests: good ones
(compared with the in-process Advisor), bad ones, 8 concurrent clients, SIGTERM."""

from __future__ import annotations

import http.client
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from tests.planted import cube_frame

REPO = Path(__file__).resolve().parents[1]
TIMEOUT = 120.0
WHYFAIL = [sys.executable, "-c", "import sys; from pipeline.cli import main; sys.exit(main())"]


@pytest.fixture(scope="module")
def model_dirs(tmp_path_factory):
    from pipeline.causal.model import fit_model
    from pipeline.causal.params import LearnParams
    from pipeline.tasks import load_task

    root = tmp_path_factory.mktemp("serve")
    m = fit_model(cube_frame(12000, seed=2), load_task("cube_stacking"), LearnParams(labels={"dropOff": "z"}, cv={"folds": 0}))
    good = root / "cube_stacking"
    m.save(good)
    broken = root / "broken"
    m.save(broken)
    (broken / "model.json").write_text("{ not json")
    return good, broken


@pytest.fixture(scope="module")
def server(model_dirs):
    good, broken = model_dirs
    env = {**os.environ, "PYTHONPATH": str(REPO), "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(
        [*WHYFAIL, "serve", str(good), str(broken), "--port", "0", "--max-body", "2000"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=REPO,
    )
    line = ""
    deadline = time.monotonic() + TIMEOUT
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if "listening on" in line or proc.poll() is not None:
            break
    if "listening on" not in line:
        proc.kill()
        pytest.fail(f"serve did not start: {line!r} {proc.stderr.read()}")
    port = int(line.split("http://127.0.0.1:")[1].split()[0])
    yield proc, port
    if proc.poll() is None:
        proc.kill()
        proc.wait(10)


def request(port, method, path, body=None, headers=None, conn=None):
    c = conn or http.client.HTTPConnection("127.0.0.1", port, timeout=30)
    data = body if isinstance(body, bytes) or body is None else json.dumps(body).encode()
    c.request(method, path, body=data, headers=headers or {})
    r = c.getresponse()
    out = r.status, json.loads(r.read())
    if conn is None:
        c.close()
    return out


def advisor(good):
    from pipeline.cli.predict import Params, make_advisor

    return make_advisor(good, Params())


def cli_error(argv, capsys):
    from pipeline.cli import main

    assert main(argv) == 2
    return capsys.readouterr().err.split("error: ", 1)[1].strip()


def test_health_and_models(server):
    _, port = server
    assert request(port, "GET", "/health") == (200, {"status": "degraded", "models": 2, "unavailable": ["broken"]})
    status, body = request(port, "GET", "/models")
    assert status == 200
    good, broken = body["models"]
    assert good["name"] == "cube_stacking" and good["available"] and good["task"] == "cube_stacking"
    assert [v["name"] for v in good["variables"]] == ["xOff", "yOff", "dropOff", "colorUp", "colorDown"]
    assert good["variables"][0]["physical_range"] == [-0.15, 0.15] and good["variables"][0]["action"] == 0
    assert not broken["available"] and "model.json" in broken["error"]


def test_advise_answers_as_the_advisor_does(server, model_dirs):
    _, port = server
    plan = {"xOff": 0.025, "yOff": 0.0, "dropOff": 0.01}
    status, body = request(port, "POST", "/advise", {"model": "cube_stacking", "plan": plan})
    assert status == 200
    expected = json.loads(json.dumps(advisor(model_dirs[0]).advise(plan).to_json()))
    assert body == {"model": "cube_stacking", **expected} and body["changed"] == ["xOff"]


def test_bad_requests_get_the_cli_message(server, model_dirs, capsys):
    _, port = server
    good = str(model_dirs[0])
    for plan, items in [
        ({"xOff": 0.5, "yOff": 0.0, "dropOff": 0.01}, ["xOff=0.5", "yOff=0.0", "dropOff=0.01"]),
        ({"xOff": 0.0, "height": 2, "dropOff": 0.01}, ["xOff=0.0", "height=2", "dropOff=0.01"]),
        ({"xOff": 0.0, "yOff": 0.0}, ["xOff=0.0", "yOff=0.0"]),
        ({"xOff": 0.0, "yOff": 0.0, "dropOff": 0.01, "colorUp": "Pink"}, ["xOff=0.0", "yOff=0.0", "dropOff=0.01", "colorUp=Pink"]),
    ]:
        status, body = request(port, "POST", "/advise", {"model": "cube_stacking", "plan": plan})
        assert status == 400 and body["error"] == cli_error(["predict", good, *items], capsys)
    cases = [
        (b"{not json", 400, "not valid JSON"),
        (b"[1, 2]", 400, "must be a JSON object"),
        (b'{"plan": {"xOff": 0}}', 400, "name the model"),
        (b'{"model": "cube_stacking", "plan": [1]}', 400, "expected an object"),
        (b'{"model": "cube_stacking", "plan": {"xOff": 0}, "extra": 1}', 400, "unknown request field"),
        (b'{"model": "nope", "plan": {}}', 404, "no model 'nope'"),
        (b'{"model": "broken", "plan": {"xOff": 0}}', 503, "unavailable"),
        (b"\xff\xfe", 400, "not valid JSON"),
    ]
    for raw, code, msg in cases:
        status, body = request(port, "POST", "/advise", raw, {"Content-Type": "application/json"})
        assert status == code and msg in body["error"], (raw, status, body)
    assert request(port, "GET", "/advise")[0] == 405
    assert request(port, "GET", "/nothing")[0] == 404
    status, body = request(port, "POST", "/advise", b"x" * 2001)
    assert status == 413 and "2001 bytes" in body["error"]
    # Exactly at the limit is accepted (JSON padded with spaces to 2000 bytes).
    ok = json.dumps({"model": "cube_stacking", "plan": {"xOff": 0.0, "yOff": 0.0, "dropOff": 0.01}}).encode()
    assert request(port, "POST", "/advise", ok + b" " * (2000 - len(ok)))[0] == 200
    # The server still answers after all of that.
    assert request(port, "GET", "/health")[0] == 200


def test_eight_concurrent_clients_get_every_answer_right(server, model_dirs):
    _, port = server
    adv = advisor(model_dirs[0])
    plans = [{"xOff": -0.03 + 0.06 * (i % 13) / 12, "yOff": 0.03 - 0.06 * (i % 7) / 6, "dropOff": 0.004 + 0.096 * (i % 5) / 4}
             for i in range(40)]
    expected = [json.loads(json.dumps({"model": "cube_stacking", **adv.advise(p).to_json()})) for p in plans]
    errors: list[str] = []
    done = [0] * 8

    def client(c: int) -> None:
        conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
        try:
            for i in range(200):
                j = (c * 200 + i) % len(plans)
                if i % 50 == 49:  # now and then a bad one in between
                    status, body = request(port, "POST", "/advise", {"model": "cube_stacking", "plan": {"xOff": 9}}, conn=conn)
                    if status != 400:
                        errors.append(f"client {c} request {i}: bad plan answered {status}")
                    continue
                status, body = request(port, "POST", "/advise", {"model": "cube_stacking", "plan": plans[j]}, conn=conn)
                if status != 200 or body != expected[j]:
                    errors.append(f"client {c} request {i}: {status} {body}")
                done[c] += 1
        except Exception as e:  # noqa: BLE001 - reported below
            errors.append(f"client {c}: {type(e).__name__}: {e}")
        finally:
            conn.close()

    threads = [threading.Thread(target=client, args=(c,)) for c in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(TIMEOUT * 3)
    assert not any(t.is_alive() for t in threads)
    assert errors == [] and done == [196] * 8


def test_sigterm_stops_the_server_gracefully(model_dirs):
    env = {**os.environ, "PYTHONPATH": str(REPO), "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen([*WHYFAIL, "serve", str(model_dirs[0]), "--port", "0"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=REPO)
    try:
        line = proc.stdout.readline()
        assert "listening on http://127.0.0.1:" in line, proc.stderr.read()
        port = int(line.split("http://127.0.0.1:")[1].split()[0])
        # One model served: "model" may be left out.
        status, body = request(port, "POST", "/advise", {"plan": {"xOff": 0.0, "yOff": 0.0, "dropOff": 0.01}})
        assert status == 200 and body["changed"] == []
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
        assert proc.returncode == 0 and "stopped" in out, err
        with pytest.raises(OSError):
            request(port, "GET", "/health")
    finally:
        if proc.poll() is None:
            proc.kill()


def test_serve_refuses_when_no_model_loads(model_dirs, capsys):
    from pipeline.cli import main

    assert main(["serve", str(model_dirs[1]), "--port", "0"]) == 2
    assert "no model could be loaded" in capsys.readouterr().err
