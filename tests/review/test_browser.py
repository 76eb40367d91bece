"""The review in headless Chromium over the DevTools protocol."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("RERUN_ANALYTICS", "0")

from cdp import one, pb_encode, pb_fields  # noqa: E402 (tests/review/cdp.py)
from review_helpers import CUBE, free_port  # noqa: E402 (tests/review/review_helpers.py)

from pipeline.review.content import scene_bodies, select_trials  # noqa: E402
from pipeline.review.cpt import VIRIDIS  # noqa: E402
from pipeline.review.log import trial_root  # noqa: E402
from pipeline.review.text import short_id  # noqa: E402
from pipeline.review.series import FAILURE_TIMELINE  # noqa: E402
from pipeline.review.tree import TREE_COLORS  # noqa: E402
from pipeline.schema import RERUN_APP_ID, RERUN_TIMELINE  # noqa: E402


def _png(path) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(path).convert("RGB")).astype(int)


def _near(img: np.ndarray, rgb, tol: int = 28) -> int:
    return int((np.abs(img - np.asarray(rgb)).max(axis=-1) <= tol).sum())


def _regions_of_a_trial_tab(img: np.ndarray) -> dict[str, int]:
    """Pixel counts that show each pane of a trial's tab drew its content (1600 x 1000 page:
    the 3D view and the series on the left three fifths, explanation, tree and CPT on the right)."""
    h, w, _ = img.shape
    left, right = img[int(0.08 * h):int(0.7 * h), int(0.02 * w):int(0.58 * w)], img[:, int(0.61 * w):int(0.99 * w)]
    # The right column's rows share 3 : 4 : 3 (pipeline.review.log.RIGHT_SHARES).
    expl, tree, cpt = right[int(0.09 * h):int(0.31 * h)], right[int(0.39 * h):int(0.67 * h)], right[int(0.75 * h):int(0.97 * h)]
    r, g, b = left[..., 0], left[..., 1], left[..., 2]
    table = int(((r - b > 25) & (r > 120) & (g > 100) & (b < 200) & (r < 240)).sum())
    ghost = int(((r > 110) & (b > 110) & (g < 90)).sum())
    med = np.median(expl.reshape(-1, 3), axis=0)
    text = int((np.abs(expl - med).max(axis=-1) > 80).sum())
    viridis = sum(_near(cpt, c, 18) for c in VIRIDIS.astype(int))
    return {
        "3D view: table": table, "3D view: ghost": ghost, "explanation: text": text,
        "tree: failure node": _near(tree, TREE_COLORS["failure"]), "tree: fix node": _near(tree, TREE_COLORS["fix"]),
        "CPT: viridis cells": viridis,
    }


def _body_pixels(img: np.ndarray, rgb) -> int:
    """Pixels of the 3D view (the left three fifths, under the tab bar) of the hue of `rgb`,
    whatever the shading: the colour's direction within 1 degree or so, not dark."""
    h, w, _ = img.shape
    left = img[int(0.08 * h):int(0.7 * h), int(0.02 * w):int(0.58 * w)].astype(float)
    c = np.asarray(rgb, dtype=float) / np.linalg.norm(rgb)
    norm = np.linalg.norm(left, axis=-1)
    return int(((left @ c) / np.maximum(norm, 1e-9) > 0.995)[norm > 60].sum())


_MINIMA = {"3D view: table": 2000, "3D view: ghost": 30, "explanation: text": 400, "tree: failure node": 20,
           "tree: fix node": 20, "CPT: viridis cells": 300, "3D view: the failing body": 2500}


def _views_by_trial(state: dict, ids: list[str]) -> dict[str, dict[str, list[dict]]]:
    """trial id -> view class -> the views of that trial's tab (by origin under the trial's
    entity, the 3D view by its name: the trial's short number)."""
    out: dict[str, dict[str, list[dict]]] = {i: {} for i in ids}
    for v in state["views"]:
        origin, name, cls = one(v, "origin", ""), one(v, "name", ""), one(v, "class", "")
        for i in ids:
            if origin.startswith("/" + trial_root(i) + "/") or (cls == "3D" and name.startswith(f"#{short_id(i)} ")):
                out[i].setdefault(cls, []).append(v)
    return out


PAUSED = 1  # rerun.viewer_control.v1alpha1.PlayState.PLAY_STATE_PAUSED


def cursor_of(state: dict, store: str) -> tuple[str | None, int | None, int | None]:
    """The recording's time cursor from a decoded GetStateResponse: (timeline, time in ns, play
    state), the time 0 when the viewer leaves it out (protobuf's default)."""
    for r in state.get("recordings", []):
        if one(r, "store_id") == store:
            cur = one(r, "current_time")
            if cur is None:
                return None, None, one(r, "play_state")
            tt = one(cur, "time")
            return one(one(cur, "timeline", {}), "name"), None if tt is None else one(tt, "time", 0), one(r, "play_state")
    return None, None, None


def _tab_of(blueprint: dict, container: str, view_origins: dict[str, str]) -> set[str]:
    """The origins of every view under a blueprint container (recursively)."""
    entry = blueprint.get("/" + container, {})
    if container.startswith("view/"):
        return {view_origins.get(container.split("/", 1)[1], "")}
    return set().union(*(_tab_of(blueprint, c, view_origins) for c in entry.get("ContainerBlueprint", {}).get("contents", [])))


@pytest.mark.slow
def test_review_in_headless_chromium(cube_data, cube_model, cube_explained, tmp_path):
    """`whyfail review --serve` of 3 failures opened in headless Chromium over the DevTools
    protocol: the viewer reports (its Viewer Control API) the review's recording loaded and
    every trial's six views without an error report, no viewer log error or blueprint warning;
    each trial's tab, made active through the viewer's blueprint, draws its 3D view (table and
    ghost), explanation, tree and CPT (pixels of a screenshot); no console error, and every
    request of the page went to the loopback host. Screenshots are kept (paths printed)."""
    from urllib.parse import urlsplit

    from cdp import SOFTWARE_WEBGPU_ARGS, Browser, ViewerControl, find_chromium

    from pipeline.cli.review import read_records

    binary = find_chromium()
    if binary is None:
        pytest.skip("no Chromium or Chrome on this machine (Debian: apt-get install -y chromium; or set WHYFAIL_CHROMIUM)")
    pytest.importorskip("websocket", reason="websocket-client (the test extra) is not installed")
    root, trials, _ = cube_data
    parquet, _ = cube_explained
    n = 3
    ids = select_trials(read_records(parquet, CUBE.name, select_only=True), None, n, ["sim", "real"])
    assert len(ids) == n
    store = f"Recording:{RERUN_APP_ID}:{RERUN_APP_ID}-review-{CUBE.name}"
    web = free_port()
    cmd = [str(Path(sys.executable).with_name("whyfail")), "review", str(cube_model), "--data", str(root / "data"),
           "--explanations", str(parquet), "--failures", str(n), "--serve", "--web-port", str(web)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, start_new_session=True)
    shots = Path(os.environ.get("WHYFAIL_SCREENSHOTS") or tmp_path / "screenshots")
    shots.mkdir(parents=True, exist_ok=True)
    print(f"\nscreenshots: {shots}", flush=True)
    timeout_s = float(os.environ.get("WHYFAIL_BROWSER_TIMEOUT", "240"))
    gl = () if os.environ.get("WHYFAIL_BROWSER_GL") == "webgl" else SOFTWARE_WEBGPU_ARGS
    try:
        line = proc.stdout.readline()
        assert line.startswith("serving"), line
        url = line.split(" at ", 1)[1].strip()
        with Browser(binary, extra_args=list(gl)) as b:
            vc = ViewerControl(b)
            t0 = time.monotonic()
            deadline = t0 + timeout_s

            def left() -> float:
                vc.timeout_s = max(5.0, deadline - time.monotonic())
                return deadline - time.monotonic()

            b.call("Page.navigate", url=url)
            while not vc.ready():  # the wasm app started
                assert left() > 0, f"the viewer did not start within {timeout_s:g} s"
                b.pump(0.5)
            state, views = {}, {}
            while True:  # the review's recording loaded, with every trial's views
                try:
                    state = vc.state()
                    views = _views_by_trial(state, ids)
                    loaded = (one(state, "active_store_id") == store and not state["loading"]
                              and all(len(v.get("TimeSeries", [])) == 2 for v in views.values()))
                except Exception as e:  # a busy page answers late: ask again
                    loaded, state = False, {"error": repr(e)}
                if loaded:
                    break
                assert left() > 0, f"the recording did not load within {timeout_s:g} s: {state}"
                b.pump(1)
            t_loaded = time.monotonic() - t0
            assert one(state, "viewer_version", "").startswith("0.41"), state.get("viewer_version")
            rec = next(r for r in state["recordings"] if one(r, "store_id") == store)
            assert sorted(one(one(t, "timeline"), "name") for t in rec["timelines"]) == sorted([RERUN_TIMELINE, FAILURE_TIMELINE])
            # The time cursor: the page puts it at 0 on since_failure (every trial's failure), paused.
            while cursor_of(vc.state(), store) != (FAILURE_TIMELINE, 0, PAUSED):
                assert left() > 0, f"the cursor is not at the failure: {cursor_of(vc.state(), store)}"
                b.pump(0.5)
            for i, v in views.items():  # each trial's own views (and a CPT view per tab, below)
                assert sorted((c, len(vs)) for c, vs in v.items()) == [("2D", 1), ("3D", 1), ("TextDocument", 1), ("TimeSeries", 2)], (i, v)
            assert sum(one(v, "origin") == "/model/cpt_map" for v in state["views"]) == n + 1
            reports = [(one(v, "name"), v["reports"]) for v in state["views"] if v["reports"]]
            assert reports == [], reports

            # Tabs: the blueprint's root Tabs container, each tab's views found by their origins.
            bp = vc.blueprint(store)
            origins = {one(v, "view_id"): one(v, "origin") for v in state["views"]}
            tabs_key = next(k for k, v in bp.items() if v.get("ContainerBlueprint", {}).get("container_kind") == "Tabs")
            tabs = bp[tabs_key]["ContainerBlueprint"]
            tab_of = {}
            for c in tabs["contents"]:
                mine = [i for i in ids if "/" + trial_root(i) + "/explanation" in _tab_of(bp, c, origins)]
                if mine:
                    tab_of[mine[0]] = c
            assert sorted(tab_of) == sorted(ids) and tabs["active_tab"] == tab_of[ids[0]]  # opens on the first trial
            for i, c in tab_of.items():  # the 3D view (origin /), series, explanation, tree and CPT
                base = "/" + trial_root(i)
                assert _tab_of(bp, c, origins) == {"/", f"{base}/series/height", f"{base}/series/outcome",
                                                   f"{base}/explanation", f"{base}/tree", "/model/cpt_map"}, (i, _tab_of(bp, c, origins))

            def explanation(a: np.ndarray) -> np.ndarray:
                h, w, _ = a.shape
                return a[int(0.09 * h):int(0.31 * h), int(0.61 * w):int(0.99 * w)]

            # The failing body (the upper cube) in the colour of its row, seen by the fitted camera.
            rows = trials.set_index("trial_id").loc[ids].to_dict("index")
            body_color = {i: next(b.color for b in scene_bodies(CUBE, rows[i]) if b.name == "cube_up") for i in ids}
            shown = []
            for k, i in enumerate(ids):
                if k:  # make the trial's tab active, as a click on its title would
                    tabs["active_tab"] = tab_of[i]
                    vc.set_blueprint(store, bp)
                counts, path, now = {}, None, None
                while True:  # poll screenshots until the tab has drawn every pane
                    b.pump(2)
                    try:
                        path = b.screenshot(shots / f"trial-{k + 1}.png", timeout_s=max(5.0, left()))
                        now = _png(path)
                        counts = _regions_of_a_trial_tab(now)
                        counts["3D view: the failing body"] = _body_pixels(now, body_color[i])
                        new = all((np.abs(explanation(now) - e).max(axis=-1) > 60).mean() > 0.01 for e in shown)
                    except Exception as e:  # the websocket's timeout on a busy page
                        counts, new = {"screenshot": repr(e)}, False
                    done = new and all(counts.get(key, 0) >= m for key, m in _MINIMA.items())
                    if done or left() <= 0:
                        break
                print(path, flush=True)
                assert done, f"trial {i}'s tab after {time.monotonic() - t0:.0f} s: {counts} ({path})"
                # still at the failure in this tab (the viewer's cursor, read from the page)
                assert cursor_of(vc.state(), store) == (FAILURE_TIMELINE, 0, PAUSED), cursor_of(vc.state(), store)
                shown.append(explanation(now))
            print(f"loaded in {t_loaded:.0f} s, {n} tabs checked in {time.monotonic() - t0:.0f} s", flush=True)

            logs = vc.logs()
            bad = [e for e in logs if e["level"] == "ERROR" or (e["level"] == "WARN" and "blueprint" in (e["message"] or "").lower())]
            assert bad == [], bad
            b.pump(1)
            hosts = {urlsplit(u).hostname for u in b.requests() if urlsplit(u).scheme in ("http", "https", "ws", "wss")}
            assert hosts == {"127.0.0.1"}, f"requests left the machine: {sorted(hosts)}"
            errors = b.console(("error",))
            assert errors == [], errors[:5]
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()


def test_devtools_client_protobuf_round_trip():
    # The browser test's Viewer Control messages: multi-byte varints (300 = 0xAC 0x02), a
    # string, a nested message, a long field, read back field for field.
    long = "x" * 200
    wire = pb_encode([(1, 300), (2, "hi"), (3, [(1, True), (2, "tab")]), (15, long)])
    assert wire[:3] == bytes([0x08, 0xAC, 0x02])
    got = pb_fields(wire)
    assert got == [(1, 300), (2, b"hi"), (3, pb_encode([(1, True), (2, "tab")])), (15, long.encode())]
    assert pb_fields(got[2][1]) == [(1, 1), (2, b"tab")]
