"""The advisor as JSON over HTTP: the request logic, independent of the socket server.

Routes (all answers are JSON objects):
  GET  /health   {"status": "ok" | "degraded", "models": n, "unavailable": [...]}
  GET  /models   {"models": [{name, task, available, error, outcome, epsilon, margin,
                  variables: [{name, kind, unit, actionable, action, categories,
                  physical_range}]}]}
  POST /advise   body {"model": NAME (optional when one model is served), "plan": {var: value},
                  "history": {var: value}, "epsilon": number in (0, 1), "margin": number in
                  (0, 0.5], "inventory": {variables, objects} (all optional; docs/advise.md)}
                  -> the Advice (pipeline.advise.Advice)
Errors: {"error": message}; 400 bad JSON (a number literal above MAX_NUMBER_CHARS characters
or arrays/objects nested deeper than MAX_DEPTH included), unknown variables, values outside
the physical range (the message `whyfail predict` prints), an epsilon or margin out of range,
an inventory the task does not know (naming the variable, object or category), 404 unknown
route or model (an adapted model is served as <task>@<robot>, its folder's name), 405
wrong method, 503 a model that failed to load, 500 an unexpected error in one request
(logged; the server keeps serving). The HTTP layer (pipeline/serve_http.py) adds its own:
400 malformed HTTP, 401 no or wrong token, 403 Host or Origin not allowed, 408 timeouts,
411 no Content-Length, 413 body above the limit, 501 unknown method, 503 over the connection
cap or shutting down. `AccessPolicy` (Host allow-list, Origin, token) is plain logic too.
"""

from __future__ import annotations

import hmac
import json
import logging
import re
import threading
from dataclasses import dataclass, field, replace
from typing import Any, Callable, Mapping

from pipeline.errors import ParamsError, WhyfailError

log = logging.getLogger("whyfail.serve")

# Largest request body accepted (bytes); a plan is a few hundred bytes.
MAX_BODY_BYTES = 65536
# Longest JSON number literal accepted (characters): a float64 needs at most 17 significant
# digits and an exponent; int() of a longer literal is quadratic and stops at 4300 digits.
MAX_NUMBER_CHARS = 64
# Advisors kept per served model for requests giving their own epsilon or margin.
MAX_VARIANTS = 16
# Fields of a POST /advise body.
REQUEST_FIELDS = ("model", "plan", "history", "epsilon", "margin", "inventory")
# Deepest nesting of arrays and objects in a request body; a request uses 2 ({"plan": {...}}),
# and json.loads recurses in C (a RecursionError at about a thousand).
MAX_DEPTH = 16

_STRING = re.compile(rb'"(?:[^"\\]|\\.)*"')
_BRACKET = re.compile(rb"[\[\]{}]")


class BodyRefused(Exception):
    """A request body outside the limits (number size, nesting depth); the message says which."""


def nesting_depth(body: bytes) -> int:
    """The deepest nesting of JSON arrays and objects in `body`, brackets inside strings not
    counted (an upper bound for malformed JSON, which json.loads refuses anyway)."""
    depth = deepest = 0
    for m in _BRACKET.finditer(_STRING.sub(b'""', body)):
        if m.group() in (b"[", b"{"):
            depth += 1
            deepest = max(deepest, depth)
        else:
            depth -= 1
    return deepest


def parse_json_body(body: bytes, max_depth: int = MAX_DEPTH, max_number: int = MAX_NUMBER_CHARS) -> Any:
    """json.loads of a request body within the limits: raises BodyRefused for a number literal
    longer than `max_number` characters or nesting deeper than `max_depth`, ValueError
    (UnicodeDecodeError, JSONDecodeError) for a body that is not UTF-8 JSON."""
    # Counting brackets is C-fast; only a body with many of them is scanned properly.
    if body.count(b"[") + body.count(b"{") > max_depth:
        depth = nesting_depth(body)
        if depth > max_depth:
            raise BodyRefused(f"request body nests arrays/objects {depth} deep; at most {max_depth}")

    def number(kind: type) -> Callable[[str], Any]:
        def parse(text: str) -> Any:
            if len(text) > max_number:
                raise BodyRefused(f"number literal of {len(text)} characters ({text[:12]}...); at most {max_number}")
            return kind(text)

        return parse

    return json.loads(body.decode("utf-8"), parse_int=number(int), parse_float=number(float))


@dataclass
class ServedModel:
    """One model the server answers for: its advisor, or why it could not be loaded."""

    name: str
    advisor: Any = None
    error: str = ""
    lock: threading.Lock = field(default_factory=threading.Lock)
    # Advisors of the same model at a request's epsilon and margin, by (epsilon, margin).
    variants: dict = field(default_factory=dict)

    def advisor_at(self, epsilon: float | None, margin: float | None):
        """The advisor at a request's epsilon and margin (None: the served settings); the
        most recent MAX_VARIANTS are kept."""
        a = self.advisor
        key = (a.epsilon if epsilon is None else epsilon, a.margin if margin is None else margin)
        if key == (a.epsilon, a.margin):
            return a
        v = self.variants.pop(key, None)
        if v is None:
            from pipeline.advise import Advisor

            v = Advisor(a.model_, replace(a.settings, epsilon=key[0], margin=key[1]), cache=a.cache)
            if len(self.variants) >= MAX_VARIANTS:
                self.variants.pop(next(iter(self.variants)))
        self.variants[key] = v
        return v

    def describe(self) -> dict[str, Any]:
        out: dict[str, Any] = {"name": self.name, "available": self.advisor is not None, "error": self.error or None}
        if self.advisor is not None:
            a = self.advisor
            spec = a.spec_
            out.update(
                task=spec.name, outcome=spec.outcome.name, epsilon=a.epsilon, margin=a.margin,
                min_support=a.min_support, robot=(a.model_.adaptation or {}).get("robot") if hasattr(a.model_, "adaptation") else None,
                inventory=a.inventory_.inventory.to_json() if a.inventory_ else None,
                variables=[
                    {
                        "name": v.name, "kind": v.kind, "unit": v.unit, "actionable": v.actionable,
                        "action": a.actions_[v.name], "categories": list(v.categories) or None,
                        "physical_range": list(v.physical_range) if v.physical_range else None,
                    }
                    for v in spec.model_variables
                ],
            )
        return out


def load_models(places: list[str], make: Callable[[str], Any]) -> list[ServedModel]:
    """One ServedModel per place (model folder or task name), named by the folder's name;
    a place that fails to load is kept with its error (served as unavailable)."""
    from pathlib import Path

    out: list[ServedModel] = []
    for place in places:
        name = Path(place).name
        if any(m.name == name for m in out):
            raise WhyfailError(f"two models named {name!r}: serve models from folders with distinct names")
        try:
            out.append(ServedModel(name, advisor=make(place)))
        except WhyfailError as e:
            log.error("model %s: %s (served as unavailable)", place, e)
            out.append(ServedModel(name, error=str(e)))
    return out


class AdviceService:
    """Routes requests to the served models; `handle` never raises."""

    def __init__(self, models: list[ServedModel], max_body: int = MAX_BODY_BYTES, max_depth: int = MAX_DEPTH,
                 max_number: int = MAX_NUMBER_CHARS):
        self.models = {m.name: m for m in models}
        self.max_body = max_body
        self.max_depth = max_depth
        self.max_number = max_number

    def handle(self, method: str, path: str, body: bytes | None) -> tuple[int, dict[str, Any]]:
        """(HTTP status, JSON object) of one request."""
        route = path.split("?", 1)[0].rstrip("/") or "/"
        try:
            if route == "/health":
                if method != "GET":
                    return 405, {"error": f"{method} {route}: use GET"}
                bad = [m.name for m in self.models.values() if m.advisor is None]
                return 200, {"status": "degraded" if bad else "ok", "models": len(self.models), "unavailable": bad}
            if route == "/models":
                if method != "GET":
                    return 405, {"error": f"{method} {route}: use GET"}
                return 200, {"models": [m.describe() for m in self.models.values()]}
            if route == "/advise":
                if method != "POST":
                    return 405, {"error": f"{method} {route}: use POST with a JSON body"}
                return self.advise(body or b"")
            return 404, {"error": f"no route {route}; routes: GET /health, GET /models, POST /advise"}
        except Exception as e:  # one request's failure never stops the server
            log.exception("%s %s failed", method, path)
            return 500, {"error": f"internal error: {type(e).__name__}: {e}"}

    def advise(self, body: bytes) -> tuple[int, dict[str, Any]]:
        try:
            req = parse_json_body(body, self.max_depth, self.max_number)
        except BodyRefused as e:
            return 400, {"error": str(e)}
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            return 400, {"error": f"request body is not valid JSON: {e}"}
        if not isinstance(req, dict):
            return 400, {"error": f"request body must be a JSON object, got {type(req).__name__}"}
        unknown = sorted(set(req) - set(REQUEST_FIELDS))
        if unknown:
            return 400, {"error": f"unknown request field(s) {', '.join(unknown)}; fields: {', '.join(REQUEST_FIELDS)}"}
        from pipeline.advise import check_epsilon, check_margin

        settings = {}
        for key, check in (("epsilon", check_epsilon), ("margin", check_margin)):
            if req.get(key) is not None:
                try:
                    settings[key] = check(req[key])
                except ValueError as e:
                    return 400, {"error": str(e)}
        if req.get("inventory") is not None and not isinstance(req["inventory"], Mapping):
            return 400, {"error": f"inventory: expected an object with 'variables' and/or 'objects', got "
                                  f"{type(req['inventory']).__name__}"}
        name = req.get("model")
        if name is None:
            if len(self.models) != 1:
                return 400, {"error": f"name the model: \"model\" is one of {', '.join(self.models)}"}
            name = next(iter(self.models))
        served = self.models.get(name) if isinstance(name, str) else None
        if served is None:
            return 404, {"error": f"no model {name!r}; served: {', '.join(self.models)}"}
        if served.advisor is None:
            return 503, {"error": f"model {name!r} is unavailable: {served.error}"}
        if "plan" not in req:
            return 400, {"error": "no \"plan\": give {\"plan\": {name: value, ...}}"}
        if not isinstance(req["plan"], Mapping):
            return 400, {"error": f"plan: expected an object {{name: value}}, got {type(req['plan']).__name__}"}
        try:
            with served.lock:
                advisor = served.advisor_at(settings.get("epsilon"), settings.get("margin"))
                advice = advisor.advise(req["plan"], req.get("history"), inventory=req.get("inventory"))
        except WhyfailError as e:
            return 400, {"error": str(e)}
        return 200, {"model": name, **advice.to_json()}


@dataclass(frozen=True)
class Limits:
    """Timeouts (seconds) and caps of the HTTP layer."""

    # Connections open at once; one more closes the longest-idle one (or gets a 503).
    max_connections: int = 256
    # Wait for the first byte of a request (after connecting or after the previous answer).
    idle_timeout: float = 15.0
    # From the first byte of a request to the end of its head (request line and headers): 408.
    header_timeout: float = 5.0
    # From the end of the head to the end of the body: 408.
    body_timeout: float = 5.0
    # Answers in flight at SIGTERM get this long before their tasks are cancelled.
    shutdown_timeout: float = 0.5
    # Largest request head (bytes): above, 431.
    max_head: int = 8192

    def __post_init__(self) -> None:
        if self.max_connections < 1:
            raise ParamsError(f"--max-connections {self.max_connections}: must be at least 1")
        for name in ("idle_timeout", "header_timeout", "body_timeout"):
            if not getattr(self, name) > 0:
                raise ParamsError(f"--{name.replace('_', '-')} {getattr(self, name)}: must be a positive number of seconds")



# Host names that always reach a loopback server (the Host header's name, without the port).
LOOPBACK_HOSTS = ("localhost", "127.0.0.1", "[::1]")


def host_name(host: str) -> str:
    """The name part of a Host header value, lowercased: `127.0.0.1:8765` -> `127.0.0.1`,
    `[::1]:8765` -> `[::1]`, `Localhost` -> `localhost`."""
    host = host.strip().lower()
    if host.startswith("["):
        return host.split("]", 1)[0] + "]"
    return host.rsplit(":", 1)[0] if host.count(":") == 1 else host


@dataclass(frozen=True)
class AccessPolicy:
    """Who may use the server, checked before any route: the Host header must name one of
    `hosts` (DNS rebinding: a page under another name that resolves here is refused), a
    request carrying an Origin must come from one of `origins` (no other web page can use the
    server; those origins get CORS headers), and with a `token` every request must carry
    `Authorization: Bearer <token>`."""

    hosts: frozenset[str] = frozenset(LOOPBACK_HOSTS)
    origins: frozenset[str] = frozenset()
    token: str | None = None

    def refuse(self, method: str, host: str | None, origin: str | None, authorization: str | None) -> tuple[int, dict[str, Any]] | None:
        """(status, JSON object) refusing the request, or None when it may go on. A CORS
        preflight (OPTIONS from an allowed origin) is not refused here (the caller answers it)
        and needs no token (browsers send none)."""
        if host is None:
            return 400, {"error": "no Host header"}
        if host_name(host) not in self.hosts:
            return 403, {"error": f"Host {host!r} not allowed; this server answers to {', '.join(sorted(self.hosts))}"
                                  " (--allow-host NAME adds one)"}
        if origin is not None and origin.lower() not in self.origins:
            return 403, {"error": f"Origin {origin!r} not allowed (requests from web pages are refused unless "
                                  "--allow-origin names their origin)"}
        if method == "OPTIONS" and origin is not None:
            return None
        if self.token is not None:
            given = authorization or ""
            scheme, _, value = given.partition(" ")
            if scheme.lower() != "bearer" or not hmac.compare_digest(value.strip().encode(), self.token.encode()):
                what = "no Authorization header" if not given else "wrong token"
                return 401, {"error": f"{what}: send Authorization: Bearer <token>"}
        return None
