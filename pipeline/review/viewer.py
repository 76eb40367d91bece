"""The review served to a browser: rerun's web viewer files (copied out of the rerun CLI)
and the recording, from a thread of this process, behind a Content-Security-Policy that lets
the page reach only its own origin; the rerun processes it starts end with it."""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence
from urllib.parse import quote

from pipeline.errors import ReviewError
from pipeline.review.series import FAILURE_TIMELINE
from pipeline.workers import die_with_parent_preexec

# The files of rerun's web viewer (embedded in the rerun CLI of the rerun-sdk wheel) that the
# page loads: path -> (file name, content type).
VIEWER_FILES = {
    "/": ("index.html", "text/html; charset=utf-8"),
    "/index.html": ("index.html", "text/html; charset=utf-8"),
    "/re_viewer.js": ("re_viewer.js", "text/javascript"),
    "/re_viewer_bg.wasm": ("re_viewer_bg.wasm", "application/wasm"),
    "/favicon.ico": ("favicon.ico", "image/x-icon"),
}


def viewer_url(bind: str, web_port: int, rrd_name: str = "review.rrd") -> str:
    """The address a browser opens to see a review served by `serve_web`: the viewer's page
    with the recording's URL on the same origin."""
    host = "127.0.0.1" if bind in ("0.0.0.0", "::", "") else bind
    host = f"[{host}]" if ":" in host else host
    rrd = quote(f"http://{host}:{web_port}/{quote(rrd_name)}", safe="")
    # persist=0: no viewer state kept in the browser; hide_welcome_screen: no examples list
    # (which the viewer would fetch from rerun's site).
    return f"http://{host}:{web_port}/?url={rrd}&persist=0&notebook=0&hide_welcome_screen"


def _analytics_off_env(config_home: Path) -> dict[str, str]:
    """The environment of a rerun process whose analytics are off, whatever the user's rerun
    config says: a config folder of its own holding rerun/analytics.json disabled."""
    cfg = config_home / "rerun" / "analytics.json"
    cfg.parent.mkdir(parents=True, exist_ok=True)
    cfg.write_text(
        json.dumps(
            {
                "analytics_enabled": False,
                "analytics_id": "0" * 32,
                "metadata": {},
                "config_file_path": str(cfg),
                "data_dir_path": str(config_home / "rerun-data"),
            }
        )
    )
    env = dict(os.environ)
    env["XDG_CONFIG_HOME"] = str(config_home)
    env["RERUN_ANALYTICS"] = "0"
    env.pop("FORCE_RERUN_ANALYTICS", None)
    return env


def rerun_executable() -> str:
    """The rerun CLI binary shipped in the rerun-sdk wheel (run directly, not through its Python
    wrapper, so that stopping it stops the server)."""
    import rerun_cli

    exe = Path(rerun_cli.__file__).with_name("rerun.exe" if os.name == "nt" else "rerun")
    if not exe.exists():
        raise ReviewError(f"the rerun CLI is not installed at {exe} (reinstall rerun-sdk)")
    return str(exe)


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port nothing listens on now."""
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def _start_rerun(args: Sequence[str], workdir: Path, log_name: str) -> tuple[subprocess.Popen, Path]:
    """The rerun CLI with `args`, analytics off, logging to workdir/log_name, in a process group
    of its own and (Linux) told to stop when whyfail dies."""
    workdir.mkdir(parents=True, exist_ok=True)
    log_path = workdir / log_name
    with open(log_path, "w") as log:
        proc = subprocess.Popen(
            [rerun_executable(), *args],
            env=_analytics_off_env(workdir / "config"),
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
            # SIGTERM when whyfail dies, even by SIGKILL
            preexec_fn=die_with_parent_preexec(signal.SIGTERM),
        )
    return proc, log_path


def _stop_process(proc: subprocess.Popen, timeout_s: float = 5.0) -> None:
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, signal.SIGTERM)
        except ProcessLookupError:
            pass
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def fetch_viewer_assets(dest, timeout_s: float = 30.0) -> Path:
    """Copy rerun's web viewer files (VIEWER_FILES) into the folder `dest`: the rerun CLI embeds
    them, so it is run once, briefly, serving them on a free loopback port; nothing else is
    contacted. Returns `dest`."""
    import urllib.request

    dest = Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    web, grpc = free_port(), free_port()
    proc, log_path = _start_rerun(
        ["--serve-web", "--bind", "127.0.0.1", "--port", str(grpc), "--web-viewer-port", str(web)], dest, "assets.log"
    )
    try:
        _wait_port(proc, log_path, "127.0.0.1", web, timeout_s)
        for name in sorted({f for f, _ in VIEWER_FILES.values()}):
            with urllib.request.urlopen(f"http://127.0.0.1:{web}/{name}", timeout=timeout_s) as r:
                (dest / name).write_bytes(r.read())
    finally:
        _stop_process(proc)
    return dest


def guard_script() -> str:
    """JavaScript run before the viewer: answers any fetch to another origin than the page's
    with a local 403 response (the network is never touched), and refuses such XMLHttpRequests,
    beacons and WebSockets. The web viewer's analytics (tel.rerun.io), update check
    (api.github.com) and examples list (app.rerun.io) have no switch in the web build; this
    stops them before they are sent."""
    return (
        "<script>(function(){"
        "var ok=[location.origin];"
        "function allowed(u){try{return ok.indexOf(new URL(String(u),location.href).origin)>=0}catch(e){return false}}"
        "function refuse(u){return new TypeError('whyfail review: request to '+u+' refused: the review stays on this machine')}"
        "var f=window.fetch.bind(window);"
        "window.fetch=function(i,o){var u=(i&&i.url)?i.url:String(i);if(allowed(u))return f(i,o);"
        "console.info('whyfail review: not sent (offline): '+u);"
        "return Promise.resolve(new Response('',{status:403,statusText:'offline review'}))};"
        "var op=XMLHttpRequest.prototype.open;"
        "XMLHttpRequest.prototype.open=function(m,u){if(!allowed(u))throw refuse(u);return op.apply(this,arguments)};"
        "if(navigator.sendBeacon){navigator.sendBeacon=function(u){return false}}"
        "var WS=window.WebSocket;if(WS){window.WebSocket=function(u,p){throw refuse(u)}}"
        "})();</script>"
    )


def _pb(fields: Sequence[tuple[int, object]]) -> bytes:
    """Protobuf wire bytes of (field number, value) pairs: int as varint, str and nested
    lists of pairs (sub-messages) length-delimited."""

    def varint(n: int) -> bytes:
        out = bytearray()
        while True:
            out.append((n & 0x7F) | (0x80 if n > 0x7F else 0))
            n >>= 7
            if not n:
                return bytes(out)

    out = bytearray()
    for num, value in fields:
        if isinstance(value, int):
            out += varint(num << 3) + varint(value)
        else:
            data = value.encode() if isinstance(value, str) else _pb(value)  # type: ignore[arg-type]
            out += varint(num << 3 | 2) + varint(len(data)) + data
    return bytes(out)


def set_cursor_request(timeline: str = FAILURE_TIMELINE, time_ns: int = 0) -> bytes:
    """rerun 0.41's Viewer Control request (`rerun.viewer_control.v1alpha1.ViewerControlRequest`,
    its `set_time_cursor`, field 6) that pauses the active recording at `time_ns` on `timeline`:
    SetTimeCursorRequest {timeline (2): Timeline {name (1)}, time (3): TimelineTime {time (1)},
    play_state (5): PLAY_STATE_PAUSED (1)}."""
    return _pb([(6, [(2, [(1, timeline)]), (3, [(1, time_ns)]), (5, 1)])])


def cursor_script(timeline: str = FAILURE_TIMELINE, time_ns: int = 0) -> str:
    """JavaScript that puts the viewer's time cursor at `time_ns` on `timeline`, paused, once the
    recording has loaded: rerun 0.41's blueprint has no cursor position, so the page asks the
    viewer itself, through the Viewer Control API of its handle (`window._handle`:
    `viewer_state()` answers a GetStateResponse, `viewer_control(bytes)` takes a request). It
    polls every 0.25 s until nothing is loading and a recording has `timeline`; then it opens
    the first trial's tab (the blueprint opens on the index tab, which the viewer draws several
    times faster than a trial's while the recording loads: the Tabs container's `active_tab`
    moved from its first tab to its second, through GetBlueprint and SetBlueprint), sends
    `set_cursor_request`, and stops once the state has reported the cursor there four times in a
    row (or after 20 requests), so that it never fights the reviewer's own scrubbing."""
    req = ",".join(str(b) for b in set_cursor_request(timeline, time_ns))
    return (
        "<script>(function(){"
        f"var REQ=new Uint8Array([{req}]),TL={json.dumps(timeline)},T={int(time_ns)},sent=0,ok=0;"
        # protobuf wire fields of bytes b: [[number, value]] (varints as numbers, length-delimited as bytes)
        "function vi(b,q){var v=0,s=1,c;do{c=b[q.p++];v+=(c&127)*s;s*=128}while(c>=128);return v}"
        "function pf(b){var o=[],q={p:0};while(q.p<b.length){var t=vi(b,q),w=t%8,v=null;"
        "if(w==0)v=vi(b,q);else if(w==2){var l=vi(b,q);v=b.slice(q.p,q.p+l);q.p+=l}"
        "else if(w==1)q.p+=8;else if(w==5)q.p+=4;else break;o.push([Math.floor(t/8),v])}return o}"
        "function get(f,n){return f.filter(function(x){return x[0]==n}).map(function(x){return x[1]})}"
        "var td=new TextDecoder();"
        "function name(tl){var n=get(pf(tl),1);return n.length?td.decode(n[0]):''}"
        # protobuf encoding: a varint, a length-delimited field, a string field
        "var te=new TextEncoder(),tab=0;"
        "function en(n){var o=[];do{var b=n%128;n=Math.floor(n/128);o.push(n?b|128:b)}while(n);return o}"
        "function ld(n,b){return en(n*8+2).concat(en(b.length),Array.from(b))}"
        "function sf(n,x){return ld(n,te.encode(x))}"
        # The blueprint opens on the index tab (cheap to draw while loading); once loaded, the first
        # trial's tab: GetBlueprint (12) {recording (2) {store_id (1)}} -> GetBlueprintResponse
        # {json (2)}; the Tabs container's active_tab moved from its first tab to its second;
        # SetBlueprint (14) {json (2), recording (3) {store_id (1)}}.
        "function first(h,store){tab=1;"
        "h.viewer_control(new Uint8Array(ld(12,ld(2,sf(1,store))))).then(function(r){"
        "var g=get(pf(new Uint8Array(r)),12),j=get(pf(g[0]),2),bp=JSON.parse(td.decode(j[0]));"
        "for(var k in bp){var c=bp[k]&&bp[k].ContainerBlueprint;"
        "if(c&&c.container_kind=='Tabs'&&c.contents&&c.contents.length>1&&c.active_tab==c.contents[0]){c.active_tab=c.contents[1];"
        "return h.viewer_control(new Uint8Array(ld(14,sf(2,JSON.stringify(bp)).concat(ld(3,sf(1,store))))))}}"
        "}).then(function(){tab=2},function(){tab=2})}"
        "function tick(){var h=window._handle;try{if(h){var s=pf(new Uint8Array(h.viewer_state()));"
        # GetStateResponse: recordings (3), loading (7); ViewerRecording: timelines (2) ->
        # ViewerTimeline: timeline (1), current_time (3) -> TimeCursor: timeline (1), time (3) -> time (1)
        "var recs=get(s,3).map(pf);"
        "var has=recs.some(function(r){return get(r,2).some(function(t){return get(pf(t),1).some(function(x){return name(x)==TL})})});"
        "if(!get(s,7).length&&has&&tab==0){var sid=get(s,2);first(h,sid.length?td.decode(sid[0]):'')}"
        "else if(!get(s,7).length&&has&&tab==2){"
        "var at=recs.some(function(r){return get(r,3).some(function(c){c=pf(c);"
        "var tt=get(c,3).map(function(x){var v=get(pf(x),1);return v.length?v[0]:0});"
        "return get(c,1).some(function(x){return name(x)==TL})&&tt.length&&tt[0]==T})});"
        "if(at){if(++ok>=4)return}else{ok=0;sent++;h.viewer_control(REQ)}}}}catch(e){}"
        "if(sent<20)setTimeout(tick,250)}"
        "tick()})();</script>"
    )


def viewer_page(index_html: bytes, cursor: bool = True) -> bytes:
    """rerun's index.html for an offline review: links to other hosts (web fonts) removed,
    `guard_script` first in the head and, with `cursor`, `cursor_script` (the time cursor at
    every trial's failure) after it."""
    html = index_html.decode("utf-8")
    html = re.sub(r"<link\b[^>]*\bhref=\"https?://[^\"]*\"[^>]*>", "", html, flags=re.S)
    i = html.find("<head>")
    at = i + len("<head>") if i >= 0 else 0
    return (html[:at] + guard_script() + (cursor_script() if cursor else "") + html[at:]).encode("utf-8")


def content_security_policy() -> str:
    """The page's CSP: scripts, styles, images, workers and connections (the recording) only
    from the page's own origin."""
    return (
        "default-src 'none'; "
        "script-src 'self' 'unsafe-inline' 'wasm-unsafe-eval'; "
        "style-src 'self' 'unsafe-inline'; "
        "img-src 'self' data: blob:; font-src 'self' data:; media-src 'self' blob:; "
        "worker-src 'self' blob:; "
        "connect-src 'self'; "
        "base-uri 'none'; form-action 'none'; frame-ancestors 'self'"
    )


# Signals that stop `whyfail review --serve`: blocked in the server's threads, so that the
# kernel delivers them to the main thread, where Python runs its handlers.
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


def viewer_http_server(assets_dir, bind: str, web_port: int, rrd_path=None):
    """An HTTP server (not started) serving the viewer's files from `assets_dir` at
    VIEWER_FILES' paths and the recording `rrd_path` at /<its name>, every response with
    `content_security_policy`; 404 otherwise."""
    from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

    assets_dir = Path(assets_dir)
    files: dict[str, tuple[bytes, str]] = {}
    for path, (name, ctype) in VIEWER_FILES.items():
        data = (assets_dir / name).read_bytes()
        files[path] = (viewer_page(data) if name == "index.html" else data, ctype)
    if rrd_path is not None:
        files["/" + quote(Path(rrd_path).name)] = (Path(rrd_path).read_bytes(), "application/octet-stream")
    csp = content_security_policy()

    class Handler(BaseHTTPRequestHandler):
        server_version = "whyfail-review"
        sys_version = ""

        def _send(self, body: bool) -> None:
            path = self.path.split("?", 1)[0].split("#", 1)[0]
            entry = files.get(path)
            if entry is None:
                self.send_response(404)
                payload, ctype = b"not found\n", "text/plain"
            else:
                self.send_response(200)
                payload, ctype = entry
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(payload)))
            self.send_header("rerun-final-length", str(len(payload)))  # the viewer's progress bar
            self.send_header("Content-Security-Policy", csp)
            self.send_header("X-Content-Type-Options", "nosniff")
            self.send_header("Referrer-Policy", "no-referrer")
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            if body:
                try:
                    self.wfile.write(payload)
                except (BrokenPipeError, ConnectionResetError):
                    pass

        def do_GET(self):  # noqa: N802 (http.server's names)
            self._send(True)

        def do_HEAD(self):  # noqa: N802
            self._send(False)

        def log_message(self, *args):  # quiet
            pass

    family = socket.AF_INET6 if ":" in bind else socket.AF_INET

    class Server(ThreadingHTTPServer):
        address_family = family
        daemon_threads = True
        block_on_close = False

    return Server((bind, web_port), Handler)


@dataclass
class WebServer:
    """A running review server: the HTTP server of the viewer's files and the recording (a
    thread of this process, stop signals blocked in it) and the page's URL."""

    url: str
    http: Any = None
    thread: Any = None


def _serve_without_stop_signals(http) -> None:
    # Threads started from here (one per request) inherit this mask.
    signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
    http.serve_forever(poll_interval=0.2)


def serve_web(rrd_path, bind: str, web_port: int, workdir) -> WebServer:
    """Serve the recording `rrd_path` to a browser: this process serves rerun's web viewer
    files (copied out of the rerun CLI by `fetch_viewer_assets` into `workdir`) and the
    recording on bind:web_port, behind a Content-Security-Policy that lets the page reach only
    its own origin. No rerun process keeps running. Stop it with `stop_server`."""
    import threading

    workdir = Path(workdir)
    assets = fetch_viewer_assets(workdir / "viewer")
    try:
        http = viewer_http_server(assets, bind, web_port, rrd_path)
    except OSError as e:
        raise ReviewError(f"cannot serve the web viewer on {bind}:{web_port}: {e}") from None
    server = WebServer(viewer_url(bind, web_port, Path(rrd_path).name), http)
    server.thread = threading.Thread(target=_serve_without_stop_signals, args=(http,), name="whyfail-review-http", daemon=True)
    server.thread.start()
    return server


def stop_server(server: WebServer, timeout_s: float = 5.0) -> None:
    """Stop a server started by `serve_web`: the HTTP server's loop ended, its socket closed."""
    if server.http is not None:
        server.http.shutdown()
        server.http.server_close()
        server.http = None
    if server.thread is not None:
        server.thread.join(timeout_s)


def _wait_port(proc, log_path: Path | None, host: str, port: int, timeout_s: float) -> None:
    """Return once host:port accepts TCP connections; ReviewError if `proc` (when given)
    exits first or nothing listens within `timeout_s`."""
    deadline = time.monotonic() + timeout_s
    while True:
        if proc is not None and proc.poll() is not None:
            err = log_path.read_text(errors="replace")[-500:] if log_path and log_path.exists() else ""
            raise ReviewError(f"the rerun process exited ({proc.returncode}): {err.strip()}")
        try:
            with socket.create_connection((host, port), timeout=0.5):
                return
        except OSError:
            if time.monotonic() > deadline:
                raise ReviewError(f"nothing listens on {host}:{port} within {timeout_s:g} s") from None
            time.sleep(0.1)


def wait_listening(server: WebServer, bind: str, timeout_s: float = 20.0) -> None:
    """Return once the server accepts connections; ReviewError (the server stopped) if it
    does not within `timeout_s`."""
    host = "127.0.0.1" if bind in ("0.0.0.0", "::", "") else bind
    try:
        _wait_port(None, None, host, server.http.server_address[1], timeout_s)
    except ReviewError:
        stop_server(server)
        raise
