"""`whyfail serve`'s HTTP layer on real sockets (the real command in a subprocess on a free
127.0.0.1 port, a small real model): SIGTERM with idle and half-sent clients, timeouts,
300 idle connections, JSON for every error, the token, and web pages in headless Chromium
(another origin, a DNS-rebinding name). The request limits and the access policy are also
tested as plain functions."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import pytest

from tests.planted import cube_frame

REPO = Path(__file__).resolve().parents[1]
WHYFAIL = [sys.executable, "-c", "import sys; from pipeline.cli import main; sys.exit(main())"]
PLAN = {"xOff": 0.0, "yOff": 0.0, "dropOff": 0.01}
# Far above what any answer here takes: a test waiting this long has found a hang.
HANG_S = 30.0


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    from pipeline.causal.model import fit_model
    from pipeline.causal.params import LearnParams
    from pipeline.tasks import load_task

    place = tmp_path_factory.mktemp("serve_http") / "cube_stacking"
    fit_model(cube_frame(12000, seed=2), load_task("cube_stacking"), LearnParams(labels={"dropOff": "z"}, cv={"folds": 0})).save(place)
    return place


class Server:
    """A `whyfail serve` subprocess; `port` once it listens; stderr kept in a file."""

    def __init__(self, model, *args: str, env: dict | None = None, verbose: bool = False, tmp: Path | None = None):
        self.err_path = Path(tmp or "/tmp") / f"serve-{os.getpid()}-{time.monotonic_ns()}.err"
        self.err = self.err_path.open("w")
        env = {**os.environ, "PYTHONPATH": str(REPO), "PYTHONUNBUFFERED": "1", **(env or {})}
        self.proc = subprocess.Popen([*WHYFAIL, *(["-v"] if verbose else []), "serve", str(model), "--port", "0", *args],
                                     stdout=subprocess.PIPE, stderr=self.err, text=True, env=env, cwd=REPO)
        line = self.proc.stdout.readline()
        if "listening on http://127.0.0.1:" not in line:
            self.stop()
            pytest.fail(f"serve did not start: {line!r} {self.stderr()}")
        self.port = int(line.split("http://127.0.0.1:")[1].split()[0])

    def stderr(self) -> str:
        self.err.flush()
        return self.err_path.read_text()

    def threads(self) -> int:
        return len(os.listdir(f"/proc/{self.proc.pid}/task"))

    def sockets(self) -> int:
        n = 0
        for fd in os.listdir(f"/proc/{self.proc.pid}/fd"):
            try:
                n += os.readlink(f"/proc/{self.proc.pid}/fd/{fd}").startswith("socket:")
            except OSError:
                pass
        return n

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)
        self.err.close()
        self.err_path.unlink(missing_ok=True)


@pytest.fixture
def serve(model_dir, tmp_path):
    started: list[Server] = []

    def start(*args: str, **kw) -> Server:
        s = Server(model_dir, *args, tmp=tmp_path, **kw)
        started.append(s)
        return s

    yield start
    for s in started:
        s.stop()


def connect(port: int) -> socket.socket:
    s = socket.create_connection(("127.0.0.1", port), timeout=HANG_S)
    s.settimeout(HANG_S)
    return s


def read_answer(s: socket.socket) -> tuple[int, dict[str, str], bytes]:
    """(status, headers lowercased, body) of one answer, framed by Content-Length; raises
    socket.timeout when none comes."""
    buf = b""
    while b"\r\n\r\n" not in buf:
        chunk = s.recv(65536)
        if not chunk:
            raise ConnectionError(f"closed before an answer: {buf!r}")
        buf += chunk
    head, _, body = buf.partition(b"\r\n\r\n")
    lines = head.decode("latin-1").split("\r\n")
    headers = {k.strip().lower(): v.strip() for k, v in (line.split(":", 1) for line in lines[1:])}
    n = int(headers.get("content-length", "0"))
    while len(body) < n:
        chunk = s.recv(65536)
        if not chunk:
            break
        body += chunk
    return int(lines[0].split()[1]), headers, body


def ask(port: int, raw: bytes) -> tuple[int, dict[str, str], bytes]:
    with connect(port) as s:
        s.sendall(raw)
        return read_answer(s)


def closed_by_server(s: socket.socket) -> bool:
    """True when the server closed `s` (EOF or reset); waits up to HANG_S."""
    try:
        return s.recv(1) == b""
    except ConnectionResetError:
        return True


def post(body: bytes, host: str = "127.0.0.1", extra: str = "") -> bytes:
    return (f"POST /advise HTTP/1.1\r\nHost: {host}\r\nContent-Type: application/json\r\n{extra}"
            f"Content-Length: {len(body)}\r\n\r\n").encode() + body


def get(path: str, host: str = "127.0.0.1", extra: str = "") -> bytes:
    return f"GET {path} HTTP/1.1\r\nHost: {host}\r\n{extra}\r\n".encode()


# --- the request limits and the access policy, as functions ------------------------------------

def test_depth_and_number_limits_are_exact():
    from pipeline.serve import BodyRefused, nesting_depth, parse_json_body

    assert nesting_depth(b'{"a": [[1], {"b": [2]}]}') == 4
    assert nesting_depth(b'{"a": "[[[[{{{{", "b": "\\"[["}') == 1  # brackets in strings (and escaped quotes) do not count
    deep: list = []
    for _ in range(15):
        deep = [deep]
    assert parse_json_body(b"[" * 16 + b"]" * 16, max_depth=16) == deep  # 16 deep: accepted, parsed
    with pytest.raises(BodyRefused, match="17 deep; at most 16"):
        parse_json_body(b"[" * 17 + b"]" * 17, max_depth=16)
    assert parse_json_body(b"[" + b"1" * 64 + b"]", max_number=64) == [int("1" * 64)]
    with pytest.raises(BodyRefused, match="65 characters"):
        parse_json_body(b"[" + b"1" * 65 + b"]", max_number=64)
    with pytest.raises(BodyRefused, match="65 characters"):
        parse_json_body(b'{"x": 0.' + b"1" * 63 + b"}", max_number=64)
    # Numbers come back as json.loads gives them.
    assert parse_json_body(b'{"x": 0.025, "n": 3, "e": 1e-3}') == {"x": 0.025, "n": 3, "e": 0.001}


def test_access_policy_host_origin_token():
    from pipeline.serve import AccessPolicy, host_name

    assert [host_name(h) for h in ("127.0.0.1:8765", "[::1]:80", "LocalHost", "[::1]")] == ["127.0.0.1", "[::1]", "localhost", "[::1]"]
    p = AccessPolicy(origins=frozenset({"http://localhost:3000"}), token="t" * 20)
    ok = "Bearer " + "t" * 20
    assert p.refuse("GET", "127.0.0.1:8765", None, ok) is None
    assert p.refuse("GET", "localhost", None, "bearer " + "t" * 20) is None
    assert p.refuse("GET", "127.0.0.1.rebind.test:8765", None, ok)[0] == 403
    assert p.refuse("GET", "rebind.test:8765", None, ok)[0] == 403
    assert p.refuse("GET", None, None, ok)[0] == 400
    assert p.refuse("POST", "127.0.0.1", "http://127.0.0.1:9999", ok)[0] == 403
    assert p.refuse("POST", "127.0.0.1", "null", ok)[0] == 403
    assert p.refuse("POST", "127.0.0.1", "HTTP://LOCALHOST:3000", ok) is None
    assert p.refuse("POST", "127.0.0.1", None, None) == (401, {"error": "no Authorization header: send Authorization: Bearer <token>"})
    assert p.refuse("POST", "127.0.0.1", None, "Bearer " + "t" * 19)[0] == 401
    assert p.refuse("POST", "127.0.0.1", None, "Basic " + "t" * 20)[0] == 401
    # A preflight from an allowed origin carries no token; from another origin it is refused.
    assert p.refuse("OPTIONS", "127.0.0.1", "http://localhost:3000", None) is None
    assert p.refuse("OPTIONS", "127.0.0.1", "http://localhost:3001", None)[0] == 403
    assert AccessPolicy().refuse("POST", "127.0.0.1", None, None) is None  # no token configured


def test_command_line_policy(monkeypatch):
    import argparse

    from pipeline.cli.serve import is_loopback, policy_of
    from pipeline.errors import ParamsError

    monkeypatch.delenv("WHYFAIL_SERVE_TOKEN", raising=False)
    assert [is_loopback(b) for b in ("127.0.0.1", "127.0.0.2", "::1", "[::1]", "localhost", "0.0.0.0", "::", "192.168.1.5")] == \
        [True, True, True, True, True, False, False, False]

    def ns(bind="127.0.0.1", token=None, hosts=(), origins=()):
        return argparse.Namespace(bind=bind, token=token, allow_host=list(hosts), allow_origin=list(origins))

    p = policy_of(ns(hosts=["Robot-PC.local", "fe80::1"], origins=["http://LOCALHOST:3000/"]))
    assert p.hosts == {"localhost", "127.0.0.1", "[::1]", "robot-pc.local", "[fe80::1]"} and p.token is None
    assert p.origins == {"http://localhost:3000"}
    for bad in ("http://localhost:3000/page", "*", "ftp://localhost", "localhost:3000"):
        with pytest.raises(ParamsError, match="--allow-origin"):
            policy_of(ns(origins=[bad]))
    with pytest.raises(ParamsError, match="WHYFAIL_SERVE_TOKEN"):
        policy_of(ns(bind="192.168.1.5"))
    p = policy_of(ns(bind="192.168.1.5", token="x" * 16))
    assert "192.168.1.5" in p.hosts and p.token == "x" * 16
    assert "0.0.0.0" not in policy_of(ns(bind="0.0.0.0", token="x" * 16)).hosts
    monkeypatch.setenv("WHYFAIL_SERVE_TOKEN", "y" * 16)
    assert policy_of(ns(bind="0.0.0.0")).token == "y" * 16
    with pytest.raises(ParamsError, match="at least 16"):
        policy_of(ns(token="x" * 15))


# --- the real server ----------------------------------------------------------------------------

def test_sigterm_stops_with_idle_and_half_sent_clients(serve):
    # Timeouts far away: only the shutdown may end these connections.
    srv = serve("--idle-timeout", "120", "--header-timeout", "120", "--body-timeout", "120")
    keep_alive = connect(srv.port)
    keep_alive.sendall(get("/health"))
    assert read_answer(keep_alive)[0] == 200
    fresh = connect(srv.port)
    half_head = connect(srv.port)
    half_head.sendall(b"GET /health HTTP/1.1\r\nHo")
    half_body = connect(srv.port)
    half_body.sendall(post(json.dumps({"plan": PLAN}).encode())[:-5])
    time.sleep(0.5)  # the server has read what was sent
    # Requests whole in the server's socket when the signal comes: answered, then closed.
    plans = [{**PLAN, "xOff": 0.01 * k} for k in range(4)]
    in_flight = [connect(srv.port) for _ in plans]
    for s, plan in zip(in_flight, plans):
        s.sendall(post(json.dumps({"plan": plan}).encode()))
    # no wait: some may still be in the kernel's accept queue, or accepted and not yet read,
    # when the signal comes (the shutdown drains both)
    t = time.monotonic()
    srv.proc.send_signal(signal.SIGTERM)
    for s, plan in zip(in_flight, plans):
        status, _, body = read_answer(s)
        assert status == 200 and json.loads(body)["plan"] == plan, body
        assert closed_by_server(s)
    status, _, body = read_answer(half_body)
    assert status == 503 and "shutting down" in json.loads(body)["error"]
    for s in (keep_alive, fresh, half_head):
        assert closed_by_server(s)
    out, _ = srv.proc.communicate(timeout=HANG_S)
    took = time.monotonic() - t
    assert srv.proc.returncode == 0 and "stopped" in out, srv.stderr()
    print(f"stopped {took:.2f} s after SIGTERM with 8 clients connected (4 answered in flight)")
    with pytest.raises(OSError):
        connect(srv.port)


def test_sigint_stops_it_too(serve):
    srv = serve("--idle-timeout", "120")
    s = connect(srv.port)
    s.sendall(get("/health"))
    assert read_answer(s)[0] == 200
    srv.proc.send_signal(signal.SIGINT)
    assert closed_by_server(s)
    out, _ = srv.proc.communicate(timeout=HANG_S)
    assert srv.proc.returncode == 0 and "stopped" in out


def test_short_body_and_slow_head_get_408(serve):
    srv = serve("--body-timeout", "1", "--header-timeout", "1", "--idle-timeout", "120")
    with connect(srv.port) as s:
        s.sendall(b"POST /advise HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Length: 500\r\n\r\n{}")
        status, headers, body = read_answer(s)
        assert status == 408 and headers["content-type"] == "application/json"
        assert json.loads(body)["error"] == "request body not complete within 1 s: 2 of 500 bytes (Content-Length)"
        assert closed_by_server(s)
    with connect(srv.port) as s:
        s.sendall(b"GET /health HTTP/1.1\r\nHost: 127.0.0.1\r\n")  # no blank line: the head never ends
        status, _, body = read_answer(s)
        assert status == 408 and "request head" in json.loads(body)["error"]
    # A head sent a byte at a time gets no more time than one sent at once (the timer is not
    # restarted by each byte): the 408 comes while the trickle (8 s) is still going.
    import select

    head = b"GET /health HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: " + b"a" * 40
    with connect(srv.port) as s:
        sent = 0
        for b in head:
            if select.select([s], [], [], 0)[0]:
                break  # the server answered
            try:
                s.sendall(bytes([b]))
            except OSError:
                break
            sent += 1
            time.sleep(0.1)
        assert sent < len(head)
        assert read_answer(s)[0] == 408
    # The server answers normally afterwards.
    assert ask(srv.port, get("/health", extra="Connection: close\r\n"))[0] == 200


def test_idle_connections_are_closed_and_capped(serve):
    srv = serve("--max-connections", "50", "--idle-timeout", "120", "--header-timeout", "120")
    before = srv.threads()
    idle = [connect(srv.port) for _ in range(300)]
    time.sleep(1.0)
    try:
        # No thread per connection; the longest-idle ones were closed to stay at 50.
        assert srv.threads() <= before
        assert srv.sockets() <= 50 + 4  # the listener, the event loop's self-pipe pair, one being accepted
        status, _, body = ask(srv.port, get("/health", extra="Connection: close\r\n"))
        assert status == 200 and json.loads(body)["status"] == "ok"
        closed = 0
        for s in idle:
            s.settimeout(0.05)
            try:
                closed += s.recv(1) == b""
            except (socket.timeout, BlockingIOError):
                pass
            except ConnectionResetError:
                closed += 1
        assert closed >= 250
    finally:
        for s in idle:
            s.close()
    # 50 connections each in the middle of a request are not idle: a 51st is answered 503.
    busy = [connect(srv.port) for _ in range(50)]
    for s in busy:
        s.sendall(b"GET /health HTTP/1.1\r\nHo")
    time.sleep(1.0)
    try:
        status, headers, body = ask(srv.port, get("/health"))
        assert status == 503 and headers["content-type"] == "application/json" and "too many connections" in json.loads(body)["error"]
    finally:
        for s in busy:
            s.close()


def test_a_connection_that_never_asks_is_closed_after_the_idle_timeout(serve):
    srv = serve("--idle-timeout", "1")
    with connect(srv.port) as s:
        assert closed_by_server(s)
    with connect(srv.port) as s:  # and after an answer, the same
        s.sendall(get("/health"))
        assert read_answer(s)[0] == 200
        assert closed_by_server(s)


def test_every_error_is_json(serve):
    srv = serve("--idle-timeout", "120")
    deep = b'{"plan": ' + b"[" * 20000 + b"]" * 20000 + b"}"
    cases = [
        (b"GARBAGE\r\n\r\n", 400, "malformed HTTP request"),
        (b"GET /h\xffalth HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n", 400, "malformed HTTP request"),
        (b"POST /advise HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Length: -5\r\n\r\n", 400, "Content-Length"),
        (b"OPTIONS /advise HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n", 405, "use POST"),
        (b"BREW /advise HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n", 501, "not implemented"),
        (get("/nothing"), 404, "no route"),
        (get("/advise"), 405, "use POST"),
        (b"POST /advise HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n", 411, "Content-Length"),
        (post(b'{"plan": {"xOff": ' + b"1" * 4301 + b"}}"), 400, "number literal of 4301 characters"),
        (post(deep), 400, "nests arrays/objects 20001 deep"),
        (b"GET /health HTTP/1.0\r\n\r\n", 400, "no Host header"),
    ]
    for raw, code, text in cases:
        status, headers, body = ask(srv.port, raw)
        assert (status, headers.get("content-type")) == (code, "application/json"), (raw[:40], status, headers, body[:200])
        assert text in json.loads(body)["error"], (raw[:40], body)
        assert "server" not in headers or "python" not in headers["server"].lower()
    # HEAD: a 405 with the JSON headers and, as HEAD wants, no body.
    with connect(srv.port) as s:
        s.sendall(b"HEAD /health HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n")
        data = b""
        while chunk := s.recv(65536):
            data += chunk
    head, _, rest = data.partition(b"\r\n\r\n")
    assert head.startswith(b"HTTP/1.1 405") and b"content-type: application/json" in head.lower() and rest == b""
    # No Server header naming the software (nor its version).
    status, headers, _ = ask(srv.port, get("/health"))
    assert status == 200 and "server" not in headers
    # The server still serves a good request.
    status, _, body = ask(srv.port, post(json.dumps({"plan": PLAN}).encode()))
    assert status == 200 and json.loads(body)["model"] == "cube_stacking"


def test_host_allow_list(serve):
    srv = serve("--allow-host", "robot-lab.example")
    for host, code in [("127.0.0.1", 200), (f"127.0.0.1:{srv.port}", 200), (f"localhost:{srv.port}", 200),
                       ("robot-lab.example", 200), (f"rebind.test:{srv.port}", 403), ("127.0.0.1.nip.io", 403)]:
        status, _, body = ask(srv.port, get("/models", host=host))
        assert status == code, (host, status, body[:200])
        if code == 403:
            assert "not allowed" in json.loads(body)["error"] and b"variables" not in body


def test_token_required_outside_loopback_and_checked(serve, model_dir):
    env = {k: v for k, v in os.environ.items() if k != "WHYFAIL_SERVE_TOKEN"}
    r = subprocess.run([*WHYFAIL, "serve", str(model_dir), "--bind", "0.0.0.0", "--port", "0"], capture_output=True, text=True,
                       timeout=120, env={**env, "PYTHONPATH": str(REPO)}, cwd=REPO)
    assert r.returncode == 2 and "--token" in r.stderr and "WHYFAIL_SERVE_TOKEN" in r.stderr, r.stderr
    r = subprocess.run([*WHYFAIL, "serve", str(model_dir), "--port", "0", "--token", "short"], capture_output=True, text=True,
                       timeout=120, env={**env, "PYTHONPATH": str(REPO)}, cwd=REPO)
    assert r.returncode == 2 and "at least 16" in r.stderr
    token = "s3cret-token-of-the-lab"
    srv = serve(env={"WHYFAIL_SERVE_TOKEN": token})
    body = json.dumps({"plan": PLAN}).encode()
    status, headers, answer = ask(srv.port, post(body))
    assert status == 401 and headers["www-authenticate"] == "Bearer" and "no Authorization" in json.loads(answer)["error"]
    assert ask(srv.port, post(body, extra=f"Authorization: Bearer {token}x\r\n"))[0] == 401
    assert ask(srv.port, get("/health", extra=f"Authorization: Bearer {token[:-1]}\r\n"))[0] == 401
    status, _, answer = ask(srv.port, post(body, extra=f"Authorization: Bearer {token}\r\n"))
    assert status == 200 and json.loads(answer)["model"] == "cube_stacking"


# --- web pages in headless Chromium -------------------------------------------------------------

class _Page(BaseHTTPRequestHandler):
    def do_GET(self) -> None:
        data = b"<!doctype html><title>another origin</title><p>a page on another port"
        self.send_response(200)
        self.send_header("Content-Type", "text/html")
        self.send_header("Content-Length", str(len(data)))
        self.end_headers()
        self.wfile.write(data)

    def log_message(self, *args) -> None:
        pass


@pytest.fixture
def browser():
    from tests.review.cdp import find_chromium

    binary = find_chromium()
    if binary is None:
        pytest.skip("no Chromium or Chrome on this machine (Debian: apt-get install -y chromium; or set WHYFAIL_CHROMIUM)")
    pytest.importorskip("websocket", reason="websocket-client (the test extra) is not installed")
    from tests.review.cdp import Browser

    with Browser(binary, width=800, height=600, extra_args=["--host-resolver-rules=MAP rebind.test 127.0.0.1"]) as b:
        yield b


@pytest.fixture
def other_origin():
    page = ThreadingHTTPServer(("127.0.0.1", 0), _Page)
    threading.Thread(target=page.serve_forever, daemon=True).start()
    yield f"http://127.0.0.1:{page.server_address[1]}"
    page.shutdown()
    page.server_close()


def _navigate(browser, url: str) -> None:
    browser.call("Page.navigate", url=url)
    deadline = time.monotonic() + 60
    while browser.evaluate("location.href") != url or browser.evaluate("document.readyState") != "complete":
        if time.monotonic() > deadline:
            raise TimeoutError(url)
        browser.pump(0.1)


FETCH_JS = """(async () => {{
  try {{
    const r = await fetch({url!r}, {opts});
    return {{type: r.type, status: r.status, text: r.type === "opaque" ? "" : await r.text()}};
  }} catch (e) {{ return {{error: String(e)}}; }}
}})()"""


def _fetch(browser, url: str, **opts) -> dict:
    return browser.evaluate(FETCH_JS.format(url=url, opts=json.dumps(opts)))


def test_a_page_on_another_origin_cannot_run_a_search(serve, browser, other_origin):
    srv = serve(verbose=True)
    _navigate(browser, other_origin + "/")
    body = json.dumps({"plan": PLAN})
    # The "simple" request a page may send anywhere: no preflight, the answer unreadable, but
    # the server would run the search. It is refused before any route.
    r = _fetch(browser, f"http://127.0.0.1:{srv.port}/advise", method="POST", mode="no-cors",
               headers={"Content-Type": "text/plain"}, body=body)
    assert r.get("type") == "opaque", r
    r = _fetch(browser, f"http://127.0.0.1:{srv.port}/models")
    assert "error" in r, r  # no CORS: the page reads nothing
    deadline = time.monotonic() + HANG_S
    while '"POST /advise HTTP/1.1"' not in srv.stderr() and time.monotonic() < deadline:
        time.sleep(0.1)
    log = srv.stderr()
    posts = [line for line in log.splitlines() if '"POST /advise HTTP/1.1"' in line]
    assert posts and all(line.rstrip().endswith("403") for line in posts), log
    assert not any('"GET /models HTTP/1.1" 200' in line for line in log.splitlines()), log


def test_an_allowed_origin_gets_cors(serve, browser, other_origin):
    srv = serve("--allow-origin", other_origin)
    _navigate(browser, other_origin + "/")
    r = _fetch(browser, f"http://127.0.0.1:{srv.port}/advise", method="POST",
               headers={"Content-Type": "application/json"}, body=json.dumps({"plan": PLAN}))
    assert r.get("status") == 200 and json.loads(r["text"])["model"] == "cube_stacking", r
    r = _fetch(browser, f"http://127.0.0.1:{srv.port}/models")
    assert r.get("status") == 200 and json.loads(r["text"])["models"][0]["name"] == "cube_stacking", r


def test_a_page_under_a_rebinding_name_reads_nothing(serve, browser):
    srv = serve()
    # The browser resolves rebind.test to 127.0.0.1 (as after a DNS rebinding): the page's
    # origin is http://rebind.test:PORT, the server's own port, so its requests are
    # same-origin for the browser. Only the Host header tells them apart.
    origin = f"http://rebind.test:{srv.port}"
    _navigate(browser, origin + "/health")
    assert browser.evaluate("location.origin") == origin
    r = _fetch(browser, "/models")
    assert r.get("status") == 403 and "variables" not in r["text"] and "not allowed" in json.loads(r["text"])["error"], r
    r = _fetch(browser, "/advise", method="POST", headers={"Content-Type": "application/json"}, body=json.dumps({"plan": PLAN}))
    assert r.get("status") == 403 and "p_success" not in r["text"], r


def _shutdown_with_a_full_accept_queue(drain: bool) -> list[socket.socket]:
    """A server (in process) with five connections queued on its listening socket, their
    requests sent, when its graceful shutdown starts (no turn of the event loop between the
    connects and the shutdown); with `drain` False the drain is given no time. The clients."""
    import asyncio

    from pipeline.serve import AccessPolicy, AdviceService, Limits
    from pipeline.serve_http import make_server

    async def scenario():
        listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        listener.bind(("127.0.0.1", 0))
        listener.listen(64)
        listener.setblocking(False)
        server = make_server(AdviceService([]), AccessPolicy(), Limits(), lambda: None)
        server.config.load()
        server.lifespan = server.config.lifespan_class(server.config)
        await server.startup(sockets=[listener])
        queued = [connect(listener.getsockname()[1]) for _ in range(5)]  # the kernel's handshake only
        for s in queued:
            s.sendall(get("/health"))
        if not drain:
            server.drain_accept_queue = lambda: asyncio.sleep(0)
        await server.shutdown(sockets=[listener])  # drains, then closes
        return queued

    return asyncio.run(scenario())


def test_connections_queued_at_shutdown_are_answered_not_reset():
    """Connections the kernel has queued on the listening socket, with their requests sent,
    when the graceful shutdown starts: accepted and answered before the socket closes (closing
    it with them queued resets them)."""
    for s in _shutdown_with_a_full_accept_queue(drain=True):
        status, _, body = read_answer(s)
        assert status == 200 and json.loads(body)["models"] == 0, body
        assert closed_by_server(s)
        s.close()


def test_without_the_drain_queued_connections_are_reset():
    """The same queue, the drain given no time: what the drain prevents (each connection is
    reset or closed unanswered), so that the test above measures the drain, not luck."""
    unanswered = 0
    for s in _shutdown_with_a_full_accept_queue(drain=False):
        try:
            read_answer(s)
        except (ConnectionError, OSError):
            unanswered += 1
        s.close()
    assert unanswered == 5
