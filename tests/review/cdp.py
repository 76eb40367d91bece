"""A small Chrome DevTools Protocol client for tests: headless Chromium driven over a
websocket (websocket-client), with every event kept (network requests, console messages)."""

from __future__ import annotations

import base64
import json
import os
import shutil
import signal
import socket
import subprocess
import tempfile
import time
import urllib.request
from pathlib import Path

CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
# WebGPU on SwiftShader (Vulkan on the CPU): rerun's viewer then compiles its pipelines without
# blocking the page, which loads a review in about half the time of WebGL on SwiftShader, the
# fallback Chromium picks by itself without a GPU (measured on a 2-core machine).
SOFTWARE_WEBGPU_ARGS = ("--enable-unsafe-webgpu", "--enable-features=Vulkan,WebGPU", "--use-vulkan=swiftshader",
                        "--use-webgpu-adapter=swiftshader", "--use-angle=swiftshader")


def find_chromium() -> str | None:
    """The path of a Chromium or Chrome binary (WHYFAIL_CHROMIUM first), or None."""
    env = os.environ.get("WHYFAIL_CHROMIUM")
    if env and Path(env).exists():
        return env
    for name in CHROMIUM_NAMES:
        path = shutil.which(name)
        if path:
            return path
    return None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Browser:
    """Headless Chromium with one page, driven over the DevTools protocol; a context manager
    that kills the browser (its process group) and removes its profile on exit."""

    def __init__(self, binary: str, width: int = 1600, height: int = 1000, timeout_s: float = 30.0,
                 extra_args: list[str] | None = None):
        import websocket  # websocket-client (the test extra)

        self.profile = tempfile.mkdtemp(prefix="whyfail-chromium-")
        port = _free_port()
        self.proc = subprocess.Popen(
            [
                binary, "--headless=new", "--no-sandbox", "--remote-debugging-address=127.0.0.1",
                f"--remote-debugging-port={port}", f"--user-data-dir={self.profile}", "--no-first-run",
                "--disable-background-networking", "--disable-component-update", "--disable-sync",
                "--disable-default-apps", "--disable-extensions", "--mute-audio",
                f"--window-size={width},{height}", *(extra_args or []), "about:blank",
            ],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
        )
        deadline = time.monotonic() + timeout_s
        ws_url = None
        while ws_url is None:
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.close()
                raise RuntimeError(f"{binary} did not open its DevTools port")
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=2) as r:
                    pages = [t for t in json.load(r) if t.get("type") == "page"]
                ws_url = pages[0]["webSocketDebuggerUrl"] if pages else None
            except OSError:
                pass
            if ws_url is None:
                time.sleep(0.2)
        self.ws = websocket.create_connection(ws_url, timeout=timeout_s, suppress_origin=True)
        self._id = 0
        self.events: list[dict] = []
        for domain in ("Page", "Network", "Runtime", "Log"):
            self.call(f"{domain}.enable")
        self.call("Emulation.setDeviceMetricsOverride", width=width, height=height, deviceScaleFactor=1, mobile=False)

    def call(self, method: str, timeout_s: float = 180.0, **params) -> dict:
        """Send one command and return its result (events that arrive meanwhile are kept)."""
        self._id += 1
        my = self._id
        self.ws.send(json.dumps({"id": my, "method": method, "params": params}))
        deadline = time.monotonic() + timeout_s
        while True:
            self.ws.settimeout(max(0.1, deadline - time.monotonic()))
            msg = json.loads(self.ws.recv())
            if msg.get("id") == my:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg.get("result", {})
            if "method" in msg:
                self.events.append(msg)
            if time.monotonic() > deadline:
                raise TimeoutError(method)

    def pump(self, seconds: float) -> None:
        """Collect events for `seconds` (the page keeps running meanwhile)."""
        end = time.monotonic() + seconds
        while True:
            left = end - time.monotonic()
            if left <= 0:
                return
            self.ws.settimeout(left)
            try:
                msg = json.loads(self.ws.recv())
            except Exception:  # websocket timeout: the wait is over
                return
            if "method" in msg:
                self.events.append(msg)

    def evaluate(self, expression: str, timeout_s: float = 180.0):
        """The value of a JavaScript expression in the page (awaited if a promise)."""
        r = self.call("Runtime.evaluate", timeout_s=timeout_s, expression=expression, returnByValue=True, awaitPromise=True)
        if "exceptionDetails" in r:
            raise RuntimeError(f"{expression}: {r['exceptionDetails'].get('text')}")
        return r.get("result", {}).get("value")

    def screenshot(self, path, timeout_s: float = 180.0) -> Path:
        """A PNG of the page, written to `path`."""
        data = self.call("Page.captureScreenshot", timeout_s=timeout_s, format="png")["data"]
        path = Path(path)
        path.write_bytes(base64.b64decode(data))
        return path

    def click(self, x: float, y: float, hold_s: float = 1.0) -> None:
        """A left click; the button is held `hold_s` so that a slow page sees press and release
        in different frames."""
        self.call("Input.dispatchMouseEvent", type="mouseMoved", x=x, y=y)
        self.pump(hold_s)
        self.call("Input.dispatchMouseEvent", type="mousePressed", x=x, y=y, button="left", buttons=1, clickCount=1)
        self.pump(hold_s)
        self.call("Input.dispatchMouseEvent", type="mouseReleased", x=x, y=y, button="left", buttons=0, clickCount=1)

    def requests(self) -> list[str]:
        """Every URL the page asked for (Network.requestWillBeSent)."""
        return [e["params"]["request"]["url"] for e in self.events if e["method"] == "Network.requestWillBeSent"]

    def console(self, levels=("error",)) -> list[str]:
        """Console messages and log entries of the given levels."""
        out = []
        for e in self.events:
            p = e.get("params", {})
            if e["method"] == "Runtime.consoleAPICalled" and p.get("type") in levels:
                out.append(" ".join(str(a.get("value", a.get("description", ""))) for a in p.get("args", [])))
            elif e["method"] == "Log.entryAdded" and p.get("entry", {}).get("level") in levels:
                out.append(p["entry"].get("text", ""))
            elif e["method"] == "Runtime.exceptionThrown" and "error" in levels:
                out.append(p.get("exceptionDetails", {}).get("text", "exception"))
        return out

    def close(self) -> None:
        try:
            self.ws.close()
        except Exception:
            pass
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            self.proc.wait()
        shutil.rmtree(self.profile, ignore_errors=True)

    def __enter__(self) -> "Browser":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# --- rerun's Viewer Control API in the web viewer -------------------------------------------
# The wasm viewer's handle (`window._handle`, set by rerun's index.html once the app started)
# answers the Viewer Control API of rerun 0.41 (`rerun/v1alpha1/viewer_control.proto`, package
# rerun.viewer_control.v1alpha1; the same operations as `rerun.experimental.ViewerClient`):
# `viewer_state()` returns an encoded GetStateResponse right away, `viewer_control(bytes)` takes
# an encoded ViewerControlRequest and resolves to the encoded ViewerControlResponse. The field
# numbers below are those of the descriptor compiled into rerun-sdk 0.41 (pyproject pins
# >=0.41,<0.42; the API has no compatibility guarantee across releases, so `ViewerControl`
# checks the viewer's version).
def _varint(n: int) -> bytes:
    out = bytearray()
    n &= (1 << 64) - 1
    while True:
        b = n & 0x7F
        n >>= 7
        out.append(b | (0x80 if n else 0))
        if not n:
            return bytes(out)


def pb_encode(fields: list[tuple[int, object]]) -> bytes:
    """Protobuf wire bytes of (field number, value) pairs: bool/int as varint, str/bytes and
    nested lists of pairs (sub-messages) length-delimited."""
    out = bytearray()
    for num, value in fields:
        if isinstance(value, (bool, int)):
            out += _varint(num << 3) + _varint(int(value))
        else:
            data = value.encode() if isinstance(value, str) else pb_encode(value) if isinstance(value, list) else bytes(value)
            out += _varint(num << 3 | 2) + _varint(len(data)) + data
    return bytes(out)


def _read_varint(data: bytes, p: int) -> tuple[int, int]:
    """The varint at `data[p:]` and the position after it."""
    v = s = 0
    while True:
        c = data[p]
        p += 1
        v |= (c & 0x7F) << s
        s += 7
        if c < 0x80:
            return v, p


def pb_fields(data: bytes) -> list[tuple[int, object]]:
    """The (field number, raw value) pairs of protobuf wire bytes (varints as int, fixed
    widths as bytes, length-delimited as bytes)."""
    out, p = [], 0
    while p < len(data):
        tag, p = _read_varint(data, p)
        num, wire = tag >> 3, tag & 7
        if wire == 0:
            v, p = _read_varint(data, p)
            out.append((num, v))
        elif wire == 2:
            n, p = _read_varint(data, p)
            out.append((num, data[p:p + n]))
            p += n
        elif wire in (1, 5):
            k = 8 if wire == 1 else 4
            out.append((num, data[p:p + k]))
            p += k
        else:
            raise ValueError(f"protobuf wire type {wire} not handled")
    return out


# message -> field number -> (name, kind): kind "str", "bool", "int", or a message name; every
# field is read as repeated (a list), the messages' unknown fields are skipped.
VIEWER_CONTROL_SCHEMA: dict[str, dict[int, tuple[str, str]]] = {
    "GetStateResponse": {1: ("location", "str"), 2: ("active_store_id", "str"), 3: ("recordings", "ViewerRecording"),
                         5: ("views", "ViewerView"), 6: ("viewer_version", "str"), 7: ("loading", "ViewerLoadingSource")},
    "ViewerRecording": {1: ("store_id", "str"), 2: ("timelines", "ViewerTimeline"), 3: ("current_time", "TimeCursor"),
                        4: ("location", "str"), 5: ("play_state", "int")},
    "TimeCursor": {1: ("timeline", "Timeline"), 3: ("time", "TimelineTime")},
    "TimelineTime": {1: ("time", "int")},
    "ViewerTimeline": {1: ("timeline", "Timeline"), 3: ("time_range", "TimeRange")},
    "Timeline": {1: ("name", "str")},
    "TimeRange": {1: ("start", "int"), 2: ("end", "int")},
    "ViewerView": {1: ("view_id", "str"), 2: ("class", "str"), 3: ("name", "str"), 4: ("origin", "str"),
                   5: ("visible", "bool"), 6: ("reports", "ViewerReport")},
    "ViewerReport": {1: ("severity", "str"), 2: ("summary", "str"), 3: ("details", "str")},
    "ViewerLoadingSource": {1: ("name", "str"), 2: ("status", "str")},
    "ViewerControlResponse": {2: ("get_logs", "GetLogsResponse"), 3: ("get_state", "GetStateResponse"),
                              12: ("get_blueprint", "GetBlueprintResponse"), 14: ("set_blueprint", "SetBlueprintResponse")},
    "GetLogsResponse": {1: ("entries", "ViewerLogEntry")},
    "ViewerLogEntry": {1: ("sequence", "int"), 2: ("level", "str"), 3: ("target", "str"), 4: ("message", "str")},
    "GetBlueprintResponse": {1: ("blueprint_id", "str"), 2: ("json", "str"), 3: ("store_id", "str")},
    "SetBlueprintResponse": {1: ("blueprint_id", "str"), 2: ("store_id", "str")},
}
# ViewerControlRequest's oneof `kind`, and the requests' fields used here.
REQUEST_FIELD = {"get_logs": 2, "get_state": 3, "get_blueprint": 12, "set_blueprint": 14}
GET_LOGS_AFTER, BLUEPRINT_RECORDING, BLUEPRINT_TARGET_STORE_ID, SET_BLUEPRINT_JSON = 1, 2, 1, 2
SET_BLUEPRINT_RECORDING = 3


def pb_decode(data: bytes, message: str) -> dict:
    """A message of VIEWER_CONTROL_SCHEMA as a dict of lists."""
    schema = VIEWER_CONTROL_SCHEMA[message]
    out: dict[str, list] = {name: [] for name, _ in schema.values()}
    for num, raw in pb_fields(data):
        if num not in schema:
            continue
        name, kind = schema[num]
        if kind == "str":
            out[name].append(raw.decode("utf-8", "replace"))
        elif kind == "bool":
            out[name].append(bool(raw))
        elif kind == "int":
            out[name].append(raw - (1 << 64) if raw >= 1 << 63 else raw)
        else:
            out[name].append(pb_decode(raw, kind))
    return out


def one(d: dict, key: str, default=None):
    """The single value of a decoded field (protobuf's default when absent)."""
    v = d.get(key) or []
    return v[0] if v else default


class ViewerControl:
    """rerun 0.41's Viewer Control API of the web viewer running in `browser`'s page."""

    def __init__(self, browser: Browser, timeout_s: float = 60.0):
        self.b = browser
        self.timeout_s = timeout_s  # each call's wait for the page (a busy page answers late)

    def ready(self) -> bool:
        """Whether the viewer app started (rerun's page sets window._handle then)."""
        try:
            return bool(self.b.evaluate("typeof window._handle === 'object' && window._handle !== null", self.timeout_s))
        except (RuntimeError, TimeoutError):
            return False

    def state(self) -> dict:
        """The decoded GetStateResponse (the active recording, open recordings with their
        timelines, the current blueprint's views with `visible` and their error reports, what
        is still loading)."""
        b64 = self.b.evaluate("(() => { const b = window._handle.viewer_state(); let s = '';"
                              " for (let i = 0; i < b.length; i++) s += String.fromCharCode(b[i]); return btoa(s); })()", self.timeout_s)
        return pb_decode(base64.b64decode(b64), "GetStateResponse")

    def request(self, op: str, fields: list[tuple[int, object]]) -> dict:
        """One ViewerControlRequest (`op` with its fields) answered by the viewer."""
        req = base64.b64encode(pb_encode([(REQUEST_FIELD[op], fields)])).decode()
        b64 = self.b.evaluate(
            "(async () => { const s = atob('" + req + "'); const a = new Uint8Array(s.length);"
            " for (let i = 0; i < s.length; i++) a[i] = s.charCodeAt(i);"
            " const b = await window._handle.viewer_control(a); let t = '';"
            " for (let i = 0; i < b.length; i++) t += String.fromCharCode(b[i]); return btoa(t); })()",
            self.timeout_s,
        )
        resp = pb_decode(base64.b64decode(b64), "ViewerControlResponse")
        got = one(resp, op)
        if got is None:
            raise RuntimeError(f"viewer control {op}: no {op} response")
        return got

    def logs(self, after: int | None = None) -> list[dict]:
        """The viewer's log entries (INFO and above), each {sequence, level, target, message}."""
        r = self.request("get_logs", [] if after is None else [(GET_LOGS_AFTER, after)])
        return [{k: one(e, k) for k in ("sequence", "level", "target", "message")} for e in r["entries"]]

    def blueprint(self, store_id: str) -> dict:
        """The active blueprint of recording `store_id` as JSON (entity path -> archetype -> field)."""
        r = self.request("get_blueprint", [(BLUEPRINT_RECORDING, [(BLUEPRINT_TARGET_STORE_ID, store_id)])])
        return json.loads(one(r, "json", "{}"))

    def set_blueprint(self, store_id: str, blueprint: dict) -> None:
        """Replace the active blueprint of recording `store_id` (the JSON form `blueprint` reads)."""
        self.request("set_blueprint", [(SET_BLUEPRINT_JSON, json.dumps(blueprint)),
                                       (SET_BLUEPRINT_RECORDING, [(BLUEPRINT_TARGET_STORE_ID, store_id)])])
