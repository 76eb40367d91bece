"""`whyfail serve MODEL... [--bind 127.0.0.1] [--port 8765]`: the advisor as JSON over HTTP
(`POST /advise`, `GET /health`, `GET /models`; pipeline/serve.py), so that a robot
controller in any language can ask before each action.

The standard library's ThreadingHTTPServer: no dependency, one thread a connection (HTTP/1.1
keep-alive), and the work is a few hundred microseconds of Python under the GIL, which an
asynchronous framework would not speed up. Loopback only unless `--bind` says otherwise.
SIGTERM or SIGINT: stop accepting, finish the requests in flight, exit 0.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

from pipeline.cli import lazy_models
from pipeline.errors import ParamsError, WhyfailError

HELP = "serve the advisor as JSON over HTTP: POST /advise, GET /health, GET /models (loopback by default)"
log = logging.getLogger("whyfail.serve")

DEFAULT_PORT = 8765


def _models() -> dict[str, type]:
    """The params models of `whyfail serve`, built on first use: `whyfail serve --help`
    imports no pydantic (the module `__getattr__` below)."""
    from pipeline.cli.predict import Params as AdviseParams

    class Params(AdviseParams):
        """The `advise` section of params.yaml (the Advisor's settings), as `whyfail predict`."""

    return {"Params": Params}


__getattr__ = lazy_models(__name__, _models, "Params")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from pipeline.serve import MAX_BODY_BYTES

    parser.add_argument("models", nargs="+", metavar="MODEL|TASK", help="model folders (or task names, meaning models/TASK)")
    parser.add_argument("--bind", default="127.0.0.1", help="address to listen on (default 127.0.0.1: this machine only)")
    parser.add_argument("--port", type=int, default=DEFAULT_PORT, help=f"TCP port (default {DEFAULT_PORT}; 0: any free port)")
    parser.add_argument("--max-body", type=int, default=MAX_BODY_BYTES, help=f"largest request body in bytes (default {MAX_BODY_BYTES}; larger: 413)")


def make_handler(service):
    class Handler(BaseHTTPRequestHandler):
        protocol_version = "HTTP/1.1"
        server_version = "whyfail-serve"
        # Headers and body are two writes: without TCP_NODELAY the second waits for the
        # client's delayed ACK (~40 ms a request on keep-alive connections).
        disable_nagle_algorithm = True

        def _send(self, status: int, obj: dict, close: bool = False) -> None:
            from pipeline.explain.records import record_json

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
            try:
                n = int(length)
                if n < 0:
                    raise ValueError
            except ValueError:
                return self._send(400, {"error": f"bad Content-Length {length!r}"}, close=True)
            if n > service.max_body:
                # The body is not read: answer and drop the connection.
                return self._send(413, {"error": f"request body of {n} bytes is above the limit of {service.max_body}"}, close=True)
            self._send(*service.handle("POST", self.path, self.rfile.read(n)))

        def _other(self) -> None:
            self._send(405, {"error": f"{self.command} not allowed: GET /health, GET /models, POST /advise"}, close=True)

        do_PUT = do_DELETE = do_PATCH = _other

        def log_message(self, fmt: str, *args) -> None:  # per-request lines only with -v
            log.debug("%s " + fmt, self.address_string(), *args)

    return Handler


def run(args: argparse.Namespace, params: Params) -> int:
    from pipeline.cli.predict import make_advisor
    from pipeline.serve import AdviceService, load_models

    if not 0 <= args.port <= 65535:
        raise ParamsError(f"--port {args.port}: not a TCP port (0-65535)")
    if args.max_body < 1:
        raise ParamsError(f"--max-body {args.max_body}: must be positive")
    models = load_models(args.models, lambda place: make_advisor(place, params))
    if all(m.advisor is None for m in models):
        raise WhyfailError("no model could be loaded: " + "; ".join(f"{m.name}: {m.error}" for m in models))
    service = AdviceService(models, args.max_body)
    try:
        server = ThreadingHTTPServer((args.bind, args.port), make_handler(service))
    except OSError as e:
        raise ParamsError(f"cannot listen on {args.bind}:{args.port}: {e.strerror or e}") from None
    server.daemon_threads = False  # server_close() waits for requests in flight
    if args.bind not in ("127.0.0.1", "localhost", "::1"):
        log.warning("listening on %s: reachable from other machines (no authentication)", args.bind)
    host, port = server.server_address[:2]
    stop = threading.Event()

    def on_signal(signum, frame) -> None:
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    loop = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.2}, name="serve", daemon=True)
    loop.start()
    print(f"whyfail serve: listening on http://{host}:{port} ({', '.join(m.name for m in models)})", flush=True)
    try:
        while not stop.wait(0.5):
            pass
    finally:
        server.shutdown()
        server.server_close()
        loop.join()
        for s, h in old.items():
            signal.signal(s, h)
    print("whyfail serve: stopped", flush=True)
    sys.stdout.flush()
    return 0
