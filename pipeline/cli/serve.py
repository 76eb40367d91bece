"""`whyfail serve MODEL... [--bind 127.0.0.1] [--port 8765]`: the advisor as JSON over HTTP
(`POST /advise`, `GET /health`, `GET /models`; pipeline/serve.py), so that a robot
controller in any language can ask before each action.

uvicorn's HTTP/1.1 server (h11), with the timeouts, connection cap, JSON errors and graceful
stop of pipeline/serve_http.py (docs/serve.md says why this stack). Loopback only unless
`--bind` says otherwise, and then only with a token. The Host header must name this server
(loopback names, the bind address, `--allow-host`); requests from web pages (an Origin
header) are refused unless `--allow-origin` names their origin. SIGTERM or SIGINT: stop
accepting, close idle connections, finish the requests in flight, exit 0.
"""

from __future__ import annotations

import argparse
import ipaddress
import logging
import os
import socket
import sys

from pipeline.cli import lazy_models
from pipeline.errors import ParamsError, WhyfailError

HELP = "serve the advisor as JSON over HTTP: POST /advise, GET /health, GET /models (loopback by default)"
log = logging.getLogger("whyfail.serve")

DEFAULT_PORT = 8765
TOKEN_ENV = "WHYFAIL_SERVE_TOKEN"
MIN_TOKEN_CHARS = 16


def _models() -> dict[str, type]:
    """The params models of `whyfail serve`, built on first use: `whyfail serve --help`
    imports no pydantic (the module `__getattr__` below)."""
    from pipeline.cli.predict import Params as AdviseParams

    class Params(AdviseParams):
        """The `advise` section of params.yaml (the Advisor's settings), as `whyfail predict`."""

    return {"Params": Params}


__getattr__ = lazy_models(__name__, _models, "Params")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from pipeline.serve import MAX_BODY_BYTES, Limits

    d = Limits()
    from pipeline.cli.predict import add_settings_arguments

    parser.add_argument("models", nargs="+", metavar="MODEL|TASK",
                        help="model folders, task names (models/TASK) or adapted models' names (models/TASK@ROBOT); "
                             "served under the folder's name")
    add_settings_arguments(parser)
    parser.add_argument("--bind", default="127.0.0.1", help="address to listen on (default 127.0.0.1: this machine only; "
                        f"any other needs --token)")
    parser.add_argument("--port", type=int, default=DEFAULT_PORT, help=f"TCP port (default {DEFAULT_PORT}; 0: any free port)")
    parser.add_argument("--token", help=f"require 'Authorization: Bearer TOKEN' on every request (at least {MIN_TOKEN_CHARS} "
                        f"characters; default: ${TOKEN_ENV}; required when --bind is not a loopback address)")
    parser.add_argument("--allow-host", action="append", default=[], metavar="NAME",
                        help="another name clients use in the Host header (repeatable; always allowed: localhost, "
                        "127.0.0.1, [::1] and the --bind address)")
    parser.add_argument("--allow-origin", action="append", default=[], metavar="URL",
                        help="a web origin (scheme://host[:port]) whose pages may call the server, with CORS "
                        "(repeatable; default none: requests carrying an Origin header are refused)")
    parser.add_argument("--max-body", type=int, default=MAX_BODY_BYTES, help=f"largest request body in bytes (default {MAX_BODY_BYTES}; larger: 413)")
    parser.add_argument("--max-connections", type=int, default=d.max_connections, metavar="N",
                        help=f"connections open at once (default {d.max_connections}; one more closes the longest-idle one, "
                        "or gets 503)")
    parser.add_argument("--idle-timeout", type=float, default=d.idle_timeout, metavar="S",
                        help=f"seconds a connection may wait before its next request (default {d.idle_timeout:g})")
    parser.add_argument("--header-timeout", type=float, default=d.header_timeout, metavar="S",
                        help=f"seconds for a request's head once begun (default {d.header_timeout:g}; then 408)")
    parser.add_argument("--body-timeout", type=float, default=d.body_timeout, metavar="S",
                        help=f"seconds for a request's body after its head (default {d.body_timeout:g}; then 408)")


def is_loopback(bind: str) -> bool:
    """True for an address that only this machine can reach (127.0.0.0/8, ::1, localhost)."""
    if bind.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(bind.strip("[]")).is_loopback
    except ValueError:
        return False


def _origin(url: str) -> str:
    """An --allow-origin value, checked and lowercased: scheme://host[:port], nothing else."""
    from urllib.parse import urlsplit

    u = urlsplit(url)
    if u.scheme not in ("http", "https") or not u.netloc or u.path not in ("", "/") or u.query or u.fragment or "@" in u.netloc:
        raise ParamsError(f"--allow-origin {url!r}: give an origin, scheme://host[:port] (e.g. http://localhost:3000)")
    return f"{u.scheme}://{u.netloc}".lower()


def _listen(bind: str, port: int) -> socket.socket:
    """A listening TCP socket on bind:port (IPv4 or IPv6 as the address says)."""
    try:
        family, kind, proto, _, addr = socket.getaddrinfo(bind.strip("[]"), port, type=socket.SOCK_STREAM,
                                                         flags=socket.AI_PASSIVE)[0]
        sock = socket.socket(family, kind, proto)
    except OSError as e:
        raise ParamsError(f"cannot listen on {bind}:{port}: {e.strerror or e}") from None
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(addr)
        sock.listen(1024)
    except OSError as e:
        sock.close()
        raise ParamsError(f"cannot listen on {bind}:{port}: {e.strerror or e}") from None
    return sock


def policy_of(args: argparse.Namespace):
    """The AccessPolicy of the command line: Host names, origins and token (checked)."""
    from pipeline.serve import LOOPBACK_HOSTS, AccessPolicy, host_name

    token = args.token if args.token is not None else os.environ.get(TOKEN_ENV) or None
    if token is not None and (len(token) < MIN_TOKEN_CHARS or not token.isprintable() or " " in token):
        raise ParamsError(f"the token must be at least {MIN_TOKEN_CHARS} printable characters without spaces "
                          "(e.g. python -c 'import secrets; print(secrets.token_urlsafe(24))')")
    if token is None and not is_loopback(args.bind):
        raise ParamsError(f"--bind {args.bind} is reachable from other machines: give --token TOKEN (or set {TOKEN_ENV}); "
                          "clients then send 'Authorization: Bearer TOKEN'")
    hosts = set(LOOPBACK_HOSTS)
    bind = args.bind.strip("[]")
    if bind not in ("0.0.0.0", "::"):
        hosts.add(f"[{bind}]".lower() if ":" in bind else bind.lower())
    for name in args.allow_host:
        if not name or "/" in name or name != name.strip():
            raise ParamsError(f"--allow-host {name!r}: give a host name or address (no scheme, no path)")
        hosts.add(host_name(f"[{name}]" if name.count(":") > 1 and not name.startswith("[") else name))
    return AccessPolicy(hosts=frozenset(hosts), origins=frozenset(_origin(u) for u in args.allow_origin), token=token)


def run(args: argparse.Namespace, params: Params) -> int:
    from pipeline.cli.predict import make_advisor, overrides_of
    from pipeline.serve import AdviceService, Limits, load_models

    if not 0 <= args.port <= 65535:
        raise ParamsError(f"--port {args.port}: not a TCP port (0-65535)")
    if args.max_body < 1:
        raise ParamsError(f"--max-body {args.max_body}: must be positive")
    limits = Limits(max_connections=args.max_connections, idle_timeout=args.idle_timeout,
                    header_timeout=args.header_timeout, body_timeout=args.body_timeout)
    policy = policy_of(args)
    overrides = overrides_of(args)
    params.settings(**overrides)  # bad settings: an error before any model is loaded
    models = load_models(args.models, lambda place: make_advisor(place, params, **overrides))
    if all(m.advisor is None for m in models):
        raise WhyfailError("no model could be loaded: " + "; ".join(f"{m.name}: {m.error}" for m in models))
    service = AdviceService(models, args.max_body)
    from pipeline.serve_http import serve

    sock = _listen(args.bind, args.port)
    host, port = sock.getsockname()[:2]
    shown = f"[{host}]" if ":" in host else host
    if not is_loopback(args.bind):
        log.warning("listening on %s: reachable from other machines (token required)", args.bind)

    def started() -> None:
        print(f"whyfail serve: listening on http://{shown}:{port} ({', '.join(m.name for m in models)})", flush=True)

    try:
        serve(service, policy, limits, sock, started, access_log=args.verbose)
    finally:
        sock.close()
    print("whyfail serve: stopped", flush=True)
    sys.stdout.flush()
    return 0
