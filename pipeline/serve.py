"""The advisor as JSON over HTTP: the request logic, independent of the socket server.

Routes (all answers are JSON objects):
  GET  /health   {"status": "ok" | "degraded", "models": n, "unavailable": [...]}
  GET  /models   {"models": [{name, task, available, error, outcome, epsilon, margin,
                  variables: [{name, kind, unit, actionable, action, categories,
                  physical_range}]}]}
  POST /advise   body {"model": NAME (optional when one model is served), "plan": {var: value},
                  "history": {var: value} (optional)} -> the Advice (pipeline.advise.Advice)
Errors: {"error": message}; 400 bad JSON, unknown variables, values outside the physical
range (the message `whyfail predict` prints), 404 unknown route or model, 405 wrong method,
411 no Content-Length, 413 body above the limit, 503 a model that failed to load, 500 an
unexpected error in one request (logged; the server keeps serving).
"""

from __future__ import annotations

import json
import logging
import threading
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

from pipeline.errors import WhyfailError

log = logging.getLogger("whyfail.serve")

# Largest request body accepted (bytes); a plan is a few hundred bytes.
MAX_BODY_BYTES = 65536


@dataclass
class ServedModel:
    """One model the server answers for: its advisor, or why it could not be loaded."""

    name: str
    advisor: Any = None
    error: str = ""
    lock: threading.Lock = field(default_factory=threading.Lock)

    def describe(self) -> dict[str, Any]:
        out: dict[str, Any] = {"name": self.name, "available": self.advisor is not None, "error": self.error or None}
        if self.advisor is not None:
            a = self.advisor
            spec = a.spec_
            out.update(
                task=spec.name, outcome=spec.outcome.name, epsilon=a.epsilon, margin=a.margin,
                min_support=a.min_support,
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

    def __init__(self, models: list[ServedModel], max_body: int = MAX_BODY_BYTES):
        self.models = {m.name: m for m in models}
        self.max_body = max_body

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
            req = json.loads(body.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            return 400, {"error": f"request body is not valid JSON: {e}"}
        if not isinstance(req, dict):
            return 400, {"error": f"request body must be a JSON object, got {type(req).__name__}"}
        unknown = sorted(set(req) - {"model", "plan", "history"})
        if unknown:
            return 400, {"error": f"unknown request field(s) {', '.join(unknown)}; fields: model, plan, history"}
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
                advice = served.advisor.advise(req["plan"], req.get("history"))
        except WhyfailError as e:
            return 400, {"error": str(e)}
        return 200, {"model": name, **advice.to_json()}
