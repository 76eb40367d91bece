"""`whyfail serve` under load: the server as it is (uvicorn, pipeline/serve_http.py) against
the standard library's ThreadingHTTPServer it replaced (its handler kept below, as it was
before the change, around the same AdviceService), on the same model and the same requests.

    python benchmarks/serve_load.py [--model models/cube_stacking] [--clients 8] [--requests 2000] [--rounds 1]

Without --model, a small cube model is learned from planted data (as tests/test_serve.py
does). Each server runs in its own process on a free 127.0.0.1 port; `--clients` client
processes each send `--requests` POST /advise on one keep-alive connection (40 plans in
turn), timing each answer (wall time, send to last byte). The clients share the machine's
cores with the server. Prints p50/p99/max per server and the ratio (old / new), checks that
both answer every plan with the same JSON bytes, and ends with one JSON line. Rounds
alternate old and new. Goal: p99 <= 20 ms for the new server.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

GOAL_P99_MS = 20.0
RUN_TIMEOUT_S = 600.0


def old_server(model: str, port_file: str) -> None:
    """The ThreadingHTTPServer of `whyfail serve` before uvicorn (commit 7bde440), serving
    `model` until SIGTERM; writes its port to `port_file`."""
    import threading
    from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

    from pipeline.cli.predict import Params, make_advisor
    from pipeline.explain.records import record_json
    from pipeline.serve import AdviceService, load_models

    service = AdviceService(load_models([model], lambda place: make_advisor(place, Params())))

    class Handler(BaseHTTPRequestHandler):
        protocol_version = "HTTP/1.1"
        server_version = "whyfail-serve"
        disable_nagle_algorithm = True

        def _send(self, status: int, obj: dict, close: bool = False) -> None:
            data = (record_json(obj) + "\n").encode()
            self.send_response(status)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(data)))
            if close:
                self.send_header("Connection", "close")
                self.close_connection = True
            self.end_headers()
            self.wfile.write(data)

        def do_GET(self) -> None:
            self._send(*service.handle("GET", self.path, None))

        def do_POST(self) -> None:
            length = self.headers.get("Content-Length")
            if length is None:
                return self._send(411, {"error": "POST needs a Content-Length header (no chunked bodies)"}, close=True)
            n = int(length)
            if n > service.max_body:
                return self._send(413, {"error": f"request body of {n} bytes is above the limit"}, close=True)
            self._send(*service.handle("POST", self.path, self.rfile.read(n)))

        def log_message(self, fmt: str, *args) -> None:
            pass

    server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    server.daemon_threads = False
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *a: stop.set())
    threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.2}, daemon=True).start()
    Path(port_file).write_text(str(server.server_address[1]))
    stop.wait()
    server.shutdown()


def _plans() -> list[dict]:
    return [{"xOff": -0.03 + 0.06 * (i % 13) / 12, "yOff": 0.03 - 0.06 * (i % 7) / 6, "dropOff": 0.004 + 0.096 * (i % 5) / 4}
            for i in range(40)]


def _request(plan: dict) -> bytes:
    body = json.dumps({"plan": plan}).encode()
    return (b"POST /advise HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
            b"Content-Length: %d\r\n\r\n" % len(body)) + body


def _read_answer(sock: socket.socket, buf: bytearray) -> tuple[int, bytes]:
    """(status, body) of one answer read from `sock` (Content-Length framing)."""
    while b"\r\n\r\n" not in buf:
        chunk = sock.recv(65536)
        if not chunk:
            raise ConnectionError("server closed the connection")
        buf += chunk
    head, _, rest = bytes(buf).partition(b"\r\n\r\n")
    status = int(head.split(b" ", 2)[1])
    length = next(int(line.split(b":", 1)[1]) for line in head.split(b"\r\n")[1:] if line.lower().startswith(b"content-length:"))
    while len(rest) < length:
        chunk = sock.recv(65536)
        if not chunk:
            raise ConnectionError("server closed the connection")
        rest += chunk
    buf[:] = rest[length:]
    return status, rest[:length]


def client(port: int, index: int, n: int, start: float, out) -> None:
    """One client process: `n` requests on one keep-alive connection; sends (latencies in
    seconds, number of non-200 answers) back through `out`."""
    reqs = [_request(p) for p in _plans()]
    sock = socket.create_connection(("127.0.0.1", port))
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    buf = bytearray()
    lat, bad = [], 0
    while time.time() < start:  # all clients begin together
        time.sleep(0.001)
    for i in range(n):
        t = time.perf_counter()
        sock.sendall(reqs[(index * 7 + i) % len(reqs)])
        status, _ = _read_answer(sock, buf)
        lat.append(time.perf_counter() - t)
        bad += status != 200
    sock.close()
    out.send((lat, bad))


def _start(kind: str, model: str, tmp: Path) -> tuple[subprocess.Popen, int]:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "PYTHONUNBUFFERED": "1"}
    if kind == "old":
        port_file = tmp / "old.port"
        port_file.unlink(missing_ok=True)
        proc = subprocess.Popen([sys.executable, __file__, "--old-server", model, str(port_file)], env=env,
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 120
        while not port_file.exists() or not port_file.read_text():
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"the old server did not start: {proc.stderr.read() if proc.poll() is not None else ''}")
            time.sleep(0.05)
        return proc, int(port_file.read_text())
    proc = subprocess.Popen([sys.executable, "-c", "import sys; from pipeline.cli import main; sys.exit(main())",
                             "serve", model, "--port", "0"], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = proc.stdout.readline()
    if "listening on" not in line:
        raise RuntimeError(f"whyfail serve did not start: {line!r} {proc.stderr.read()}")
    return proc, int(line.split("http://127.0.0.1:")[1].split()[0])


def _answers(port: int) -> list[bytes]:
    """The body of the answer to each plan, on one connection."""
    sock = socket.create_connection(("127.0.0.1", port))
    buf = bytearray()
    out = []
    for plan in _plans():
        sock.sendall(_request(plan))
        out.append(_read_answer(sock, buf)[1])
    sock.close()
    return out


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of process `pid` so far (/proc; Linux)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def run_load(kind: str, model: str, clients: int, requests: int, tmp: Path) -> dict:
    """Latency figures of one server under `clients` x `requests`."""
    proc, port = _start(kind, model, tmp)
    try:
        answers = _answers(port)  # also warms the advisor's caches
        cpu0 = _cpu_s(proc.pid)
        ctx = multiprocessing.get_context("spawn")
        pipes, procs = [], []
        start = time.time() + 1.5
        for c in range(clients):
            recv, send = ctx.Pipe(duplex=False)
            p = ctx.Process(target=client, args=(port, c, requests, start, send))
            p.start()
            pipes.append(recv)
            procs.append(p)
        lat, bad = [], 0
        for recv, p in zip(pipes, procs):
            if not recv.poll(RUN_TIMEOUT_S):
                raise RuntimeError(f"{kind}: a client did not finish within {RUN_TIMEOUT_S:.0f} s")
            ls, b = recv.recv()
            lat += ls
            bad += b
            p.join(10)
        wall = time.time() - start
        cpu = _cpu_s(proc.pid) - cpu0
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    lat.sort()
    q = lambda f: lat[min(len(lat) - 1, int(f * len(lat)))] * 1e3  # noqa: E731
    return {"p50_ms": round(q(0.50), 2), "p99_ms": round(q(0.99), 2), "max_ms": round(lat[-1] * 1e3, 2),
            "requests": len(lat), "non_200": bad,
            "server_cpu_ms_per_request": round(cpu / len(lat) * 1e3, 3), "throughput_rps": round(len(lat) / wall, 1), "answers": answers}


def _model(tmp: Path) -> str:
    from pipeline.causal.model import fit_model
    from pipeline.causal.params import LearnParams
    from pipeline.tasks import load_task
    from tests.planted import cube_frame

    m = fit_model(cube_frame(12000, seed=2), load_task("cube_stacking"), LearnParams(labels={"dropOff": "z"}, cv={"folds": 0}))
    place = tmp / "cube_stacking"
    m.save(place)
    return str(place)


def main() -> None:
    if len(sys.argv) == 4 and sys.argv[1] == "--old-server":
        return old_server(sys.argv[2], sys.argv[3])
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", help="model folder (default: a small cube model learned from planted data)")
    ap.add_argument("--clients", type=int, default=8)
    ap.add_argument("--requests", type=int, default=2000, help="requests per client")
    ap.add_argument("--rounds", type=int, default=1, help="rounds of (old, new)")
    args = ap.parse_args()
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="whyfail-serve-load-") as d:
        tmp = Path(d)
        model = args.model or _model(tmp)
        runs: dict[str, list[dict]] = {"old": [], "new": []}
        for r in range(args.rounds):
            for kind in ("old", "new"):
                res = run_load(kind, model, args.clients, args.requests, tmp)
                runs[kind].append(res)
                print(f"round {r + 1} {kind:3}: p50 {res['p50_ms']:6.2f} ms  p99 {res['p99_ms']:6.2f} ms  max {res['max_ms']:7.2f} ms"
                      f"  {res['throughput_rps']:7.1f} req/s  server CPU {res['server_cpu_ms_per_request']:.3f} ms/req"
                      f"  non-200 {res['non_200']}", flush=True)
    load_after = os.getloadavg()
    same = all(o["answers"] == n["answers"] for o, n in zip(runs["old"], runs["new"]))
    best = {k: min(v, key=lambda x: x["p99_ms"]) for k, v in runs.items()}
    ratio_p99 = best["old"]["p99_ms"] / best["new"]["p99_ms"]
    ratio_p50 = best["old"]["p50_ms"] / best["new"]["p50_ms"]
    print(f"best p99: old {best['old']['p99_ms']:.2f} ms, new {best['new']['p99_ms']:.2f} ms (old/new {ratio_p99:.2f}); "
          f"p50 old/new {ratio_p50:.2f}; same answers: {same}; goal p99 <= {GOAL_P99_MS:g} ms: "
          f"{'met' if best['new']['p99_ms'] <= GOAL_P99_MS else 'not met'}; 1-min load average {load_before[0]:.1f} before, "
          f"{load_after[0]:.1f} after (other work on the machine weighs on both servers, on the single event-loop "
          "thread more)")
    figures = {k: [{f: x[f] for f in x if f != "answers"} for x in v] for k, v in runs.items()}
    print(json.dumps({"benchmark": "serve_load", "clients": args.clients, "requests_per_client": args.requests,
                      "cpus": os.cpu_count(), "load_average_before": round(load_before[0], 2),
                      "load_average_after": round(load_after[0], 2), "figures": figures, "best_p99_ms": {k: v["p99_ms"] for k, v in best.items()},
                      "p99_ratio_old_to_new": round(ratio_p99, 2), "p50_ratio_old_to_new": round(ratio_p50, 2),
                      "same_answers": same, "goal_p99_ms": GOAL_P99_MS,
                      "goal_met": best["new"]["p99_ms"] <= GOAL_P99_MS}))


if __name__ == "__main__":
    main()
