"""The review served to a browser (pipeline.review.viewer) and streamed to a server: loopback only, a CSP, signals stop it cleanly."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

os.environ.setdefault("RERUN_ANALYTICS", "0")

from review_helpers import column, free_port, read_rrd  # noqa: E402 (tests/review/review_helpers.py)

from pipeline.review.log import connect_review, trial_root  # noqa: E402
from pipeline.review.viewer import (  # noqa: E402
    STOP_SIGNALS,
    _stop_process,
    _wait_port,
    content_security_policy,
    cursor_script,
    rerun_executable,
    set_cursor_request,
    serve_web,
    stop_server,
    viewer_page,
    viewer_url,
    wait_listening,
)


def _children(pid: int) -> list[int]:
    out = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:  # a thread may end between the listing and the read
            out += [int(c) for c in (task / "children").read_text().split()]
        except FileNotFoundError:
            continue
    return out


def _alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except FileNotFoundError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def _tgkill(pid: int, tid: int, sig: int) -> None:
    """Send `sig` to one thread `tid` of process `pid` (Linux tgkill), not to the process."""
    import ctypes

    libc = ctypes.CDLL(None, use_errno=True)
    if libc.syscall(234, pid, tid, int(sig)) != 0:  # SYS_tgkill on x86-64
        raise OSError(ctypes.get_errno(), "tgkill")


def _threads_taking(pid: int, sig: int) -> list[int]:
    """The threads of `pid` other than its main thread that do not block `sig` (where the
    kernel may deliver a signal sent to the process)."""
    out = []
    for t in Path(f"/proc/{pid}/task").iterdir():
        try:  # a thread may end between the listing and the read (seen in CI)
            status = (t / "status").read_text()
        except FileNotFoundError:
            continue
        blocked = next(int(line.split()[1], 16) for line in status.splitlines() if line.startswith("SigBlk:"))
        if int(t.name) != pid and not blocked >> (int(sig) - 1) & 1:
            out.append(int(t.name))
    return out


def test_serve_web_on_loopback(cube_review, tmp_path):
    """The viewer's files and the recording come from this process behind a CSP that allows only
    the page's origin; the page refuses other hosts before any request; no rerun process runs."""
    path = cube_review[0]
    web = free_port()
    server = serve_web(path, "127.0.0.1", web, tmp_path / "srv")
    try:
        wait_listening(server, "127.0.0.1", timeout_s=30)
        assert server.url == (f"http://127.0.0.1:{web}/?url=http%3A%2F%2F127.0.0.1%3A{web}%2Fcube.rrd"
                              "&persist=0&notebook=0&hide_welcome_screen")
        with urllib.request.urlopen(f"http://127.0.0.1:{web}/?url=x", timeout=10) as r:
            page = r.read().decode()
            csp = r.headers["Content-Security-Policy"]
        assert "default-src 'none'" in csp and "connect-src 'self';" in csp
        assert "http" not in csp and "*" not in csp
        assert page.index("whyfail review: not sent (offline)") < page.index("re_viewer.js")  # the guard runs first
        assert "fonts.googleapis.com" not in page and "<link" in page  # external links gone, local ones kept
        with urllib.request.urlopen(f"http://127.0.0.1:{web}/re_viewer_bg.wasm", timeout=30) as r:
            assert r.headers["Content-Type"] == "application/wasm" and r.read(4) == b"\0asm"
        with urllib.request.urlopen(f"http://127.0.0.1:{web}/cube.rrd", timeout=30) as r:
            assert r.read() == Path(path).read_bytes() and "connect-src 'self';" in r.headers["Content-Security-Policy"]
        with pytest.raises(urllib.error.HTTPError, match="404"):
            urllib.request.urlopen(f"http://127.0.0.1:{web}/sw.js", timeout=10)
        assert _children(os.getpid()) == [] or all(b"rerun" not in Path(f"/proc/{k}/cmdline").read_bytes()
                                                    for k in _children(os.getpid()))
        cfg = json.loads((tmp_path / "srv" / "viewer" / "config" / "rerun" / "analytics.json").read_text())
        assert cfg["analytics_enabled"] is False  # the brief helper that copied the viewer's files
        blocked = next(int(line.split()[1], 16) for line in
                       Path(f"/proc/self/task/{server.thread.native_id}/status").read_text().splitlines() if line.startswith("SigBlk:"))
        assert all(blocked >> (int(s) - 1) & 1 for s in STOP_SIGNALS)  # signals go to the main thread
    finally:
        stop_server(server)
    assert not server.thread.is_alive()
    with pytest.raises(OSError):  # nothing listens any more
        socket.create_connection(("127.0.0.1", web), timeout=1).close()


def test_guard_page_and_csp_unit():
    page = viewer_page(b'<html><head><link href="https://fonts.example/x.css" rel="stylesheet" />'
                          b'<link rel="icon" href="favicon.ico" /></head></html>')
    text = page.decode()
    assert "fonts.example" not in text and 'href="favicon.ico"' in text
    assert text.startswith("<html><head><script>") and "var ok=[location.origin];" in text
    csp = content_security_policy()
    assert "connect-src 'self';" in csp and "default-src 'none';" in csp
    assert viewer_url("0.0.0.0", 9090, "a b.rrd") == (
        "http://127.0.0.1:9090/?url=http%3A%2F%2F127.0.0.1%3A9090%2Fa%2520b.rrd&persist=0&notebook=0&hide_welcome_screen")


def test_cursor_request_is_rerun_041_set_time_cursor():
    # ViewerControlRequest.set_time_cursor (6) = SetTimeCursorRequest {timeline (2) {name (1)},
    # time (3) {time (1)}, play_state (5) = PAUSED (1)}, the field numbers of the descriptor
    # compiled into rerun-sdk 0.41, decoded field by field (tests/review/cdp.py).
    from cdp import pb_fields

    (kind, body), = pb_fields(set_cursor_request("since_failure", 1_500_000_000))
    assert kind == 6
    fields = pb_fields(body)
    assert [n for n, _ in fields] == [2, 3, 5]
    assert pb_fields(fields[0][1]) == [(1, b"since_failure")]
    assert pb_fields(fields[1][1]) == [(1, 1_500_000_000)]
    assert fields[2][1] == 1
    assert pb_fields(pb_fields(set_cursor_request())[0][1])[1] == (3, bytes([0x08, 0x00]))  # 0 ns, on since_failure
    page = viewer_page(b"<html><head></head></html>").decode()
    script = cursor_script()
    assert script in page and page.index("var ok=[location.origin];") < page.index(script)
    assert "new Uint8Array([" + ",".join(map(str, set_cursor_request())) + "])" in script
    assert cursor_script() not in viewer_page(b"<html><head></head></html>", cursor=False).decode()


def test_connect_streams_to_a_running_server(cube_review, tmp_path):
    """--connect: the review streamed to a rerun gRPC server (here one that saves what it gets)."""
    _, review, records, *_ = cube_review
    grpc = free_port()
    got = tmp_path / "got.rrd"
    proc = subprocess.Popen([rerun_executable(), "--serve-grpc", "--bind", "127.0.0.1", "--port", str(grpc), "--save", str(got)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        _wait_port(proc, None, "127.0.0.1", grpc, timeout_s=30)
        connect_review(f"rerun+http://127.0.0.1:{grpc}/proxy", review)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:  # the server writes what it received as it comes
            try:
                ents = read_rrd(got)
                if "/" + trial_root(records[0]["trial_id"]) + "/explanation" in ents:
                    break
            except Exception:
                pass
            time.sleep(0.2)
    finally:
        _stop_process(proc)
    ents = read_rrd(got)
    text = column(ents["/" + trial_root(records[0]["trial_id"]) + "/explanation"], "TextDocument:text")[0][0]
    assert records[0]["sentence"] in text
    assert sum(1 for k in ents if k.endswith("/tree/nodes")) == sum(1 for t in review.trials if (t.explanation or {}).get("tree"))


# Each signal several times (an intermittent hang would show), and once sent to another thread
# than the main one (rerun's SDK keeps threads that do not block signals): the cause of the hang
# this test caught was a main thread blocked in waitpid() while the kernel delivered the signal
# to one of those threads, so the main thread was never interrupted to run Python's handler.
@pytest.mark.parametrize("sig,run,to_thread", [
    *((signal.SIGTERM, k, False) for k in range(3)), *((signal.SIGHUP, k, False) for k in range(3)),
    (signal.SIGTERM, 0, True), (signal.SIGHUP, 0, True),
])
def test_serve_stops_on_signals(cube_data, cube_model, cube_explained, sig, run, to_thread, tmp_path):
    """A real signal to `whyfail review --serve`: the server stops, its port closes, no child
    process is left (the viewer-files helper included), its temporary folder is removed, exit 0."""
    root, _, _ = cube_data
    parquet, _ = cube_explained
    web = free_port()
    env = {**os.environ, "TMPDIR": str(tmp_path)}
    cmd = [str(Path(sys.executable).with_name("whyfail")), "review", str(cube_model), "--data", str(root / "data"),
           "--explanations", str(parquet), "--failures", "1", "--serve", "--web-port", str(web)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=env, start_new_session=True)
    try:
        line = proc.stdout.readline()
        assert line.startswith(f"serving 1 trial(s) at http://127.0.0.1:{web}/"), line
        folders = list(tmp_path.glob("whyfail-review-*"))
        assert len(folders) == 1 and (folders[0] / "server" / "viewer" / "re_viewer_bg.wasm").exists()
        assert _children(proc.pid) == []  # the viewer-files helper has stopped; nothing else runs
        with urllib.request.urlopen(f"http://127.0.0.1:{web}/cube_stacking.rrd", timeout=10) as r:
            assert r.read(4) == b"RRF2"  # the recording is served by the same port
        if to_thread:
            others = _threads_taking(proc.pid, sig)
            assert others, "no thread but the main one takes the signal"
            _tgkill(proc.pid, others[0], sig)
        else:
            proc.send_signal(sig)
        assert proc.wait(timeout=30) == 0
        with pytest.raises(OSError):
            socket.create_connection(("127.0.0.1", web), timeout=1).close()
        assert not folders[0].exists()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
