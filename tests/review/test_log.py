"""The review logged to rerun (pipeline.review.log): entities, poses, the setup, the ghost, a sphere's mesh, read back from real .rrd files."""

from __future__ import annotations

import os
import subprocess
import sys
import warnings

import numpy as np
import pandas as pd
import pytest

os.environ.setdefault("RERUN_ANALYTICS", "0")

from rerun.chunk import RrdReader  # noqa: E402
from review_helpers import CUBE, SPHERE, column, cube_intervals, read_rrd, rgb  # noqa: E402 (tests/review/review_helpers.py)

from pipeline.causal.discretize import make_intervals  # noqa: E402
from pipeline.review.content import build_review  # noqa: E402
from pipeline.review.log import GHOST_COLOR, save_review, trial_root  # noqa: E402
from pipeline.review.text import fix_label  # noqa: E402


def test_rrd_verifies_and_holds_a_blueprint(cube_review):
    path = cube_review[0]
    out = subprocess.run([sys.executable, "-m", "rerun_cli", "rrd", "verify", str(path)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "no footer": expected of a file a server is writing
        reader = RrdReader(str(path))
    assert [r.application_id for r in reader.recordings()] == ["whyfail"]
    assert len(reader.blueprints()) == 1


def test_entities_per_trial(cube_review):
    path, review, *_ = cube_review
    ents = read_rrd(path)
    assert "/world/table" in ents and "/model/cpt" in ents and "/index" in ents
    for t in review.trials:
        root = "/" + trial_root(t.trial_id)
        for sub in ("world/cube_down", "world/cube_up", "explanation"):
            assert f"{root}/{sub}" in ents, f"{root}/{sub} missing"
        assert column(ents[f"{root}/world/cube_up"], "Boxes3D:half_sizes")[0] == [[pytest.approx(0.025)] * 3]


def test_poses_per_trial_match_the_trajectory(cube_review):
    path, review, _, trajectories, success = cube_review
    ents = read_rrd(path)
    for t in review.trials:
        rows = [r for r in ents["/" + trial_root(t.trial_id) + "/world/cube_up"] if not r["_static"]]
        rows.sort(key=lambda r: r["sim_time"])
        if t.trajectory is None:
            assert rows == []
            continue
        traj = trajectories[t.trial_id]
        assert len(rows) == len(traj) > 2
        got = np.array([r["Transform3D:translation"][0] for r in rows])
        b = traj.bodies.index("cube_up")
        np.testing.assert_allclose(got, traj.positions[b], atol=1e-6)  # stored as float32
        times = np.array([r["sim_time"].total_seconds() for r in rows])
        np.testing.assert_allclose(times, traj.t, atol=1e-6)


def test_trial_without_trajectory_shows_its_setup(cube_review):
    path, review, _, _, success = cube_review
    ents = read_rrd(path)
    rows = ents["/" + trial_root(success["trial_id"]) + "/world/cube_up"]
    static = column(rows, "Transform3D:translation")
    assert len(static) == 1
    x, y, z = static[0][0]
    assert (x, y) == pytest.approx((success["xOff"], success["yOff"]), abs=1e-6)
    assert z == pytest.approx(0.05 + success["dropOff"] + 0.025, abs=1e-6)
    text = column(ents["/" + trial_root(success["trial_id"]) + "/explanation"], "TextDocument:text")[0][0]
    assert "No recorded trajectory" in text and "succeeded" in text


def test_ghost_at_the_solution_midpoint(cube_review):
    path, review, records, trajectories, _ = cube_review
    ents = read_rrd(path)
    rec = records[0]
    ivs = cube_intervals()
    z_mid = ivs["dropOff"].midpoint(ivs["dropOff"].labels.index(rec["solution_intervals"]["dropOff"]))
    root = "/" + trial_root(rec["trial_id"])
    ghost = ents[f"{root}/world/ghost/cube_up"]
    x, y, z = column(ghost, "Transform3D:translation")[0][0]
    assert z == pytest.approx(0.05 + z_mid + 0.025, abs=1e-6)
    assert (x, y) == pytest.approx((rec["values"]["xOff"], rec["values"]["yOff"]), abs=1e-6)
    rgba = column(ghost, "Boxes3D:colors")[0][0]
    assert rgb(rgba) == GHOST_COLOR and (rgba & 255) < 255  # magenta, translucent
    assert column(ghost, "Boxes3D:fill_mode")[0] == [4]  # a transparent fill with its edges
    assert column(ghost, "Boxes3D:labels")[0] == [fix_label(CUBE, rec)]
    assert fix_label(CUBE, rec).startswith("fix: ") and fix_label(CUBE, rec).endswith(", P = 0.93")
    # The arrow from the actual release pose (the trajectory's first) to the corrected one.
    traj = trajectories[rec["trial_id"]]
    a0 = traj.positions[traj.bodies.index("cube_up"), 0]
    arrow = ents[f"{root}/world/fix_arrow"]
    o = column(arrow, "Arrows3D:origins")[0][0]
    v = column(arrow, "Arrows3D:vectors")[0][0]
    np.testing.assert_allclose(o, a0, atol=1e-6)
    np.testing.assert_allclose(np.add(o, v), (x, y, z), atol=1e-6)
    # Nothing else moves, so cube_down has no ghost; no solution, no ghost.
    assert f"{root}/world/ghost/cube_down" not in ents
    assert not any(k.startswith("/" + trial_root(records[1]["trial_id"]) + "/world/ghost") for k in ents)


def test_send_columns_and_per_pose_logging_agree(cube_review, tmp_path):
    _, review, *_ = cube_review
    save_review(tmp_path / "rows.rrd", review, per_pose=True)
    save_review(tmp_path / "cols.rrd", review)

    def poses(path):
        ents = read_rrd(path)
        return {
            k: sorted((r["sim_time"].total_seconds(), tuple(r["Transform3D:translation"][0])) for r in v if not r["_static"] and r.get("Transform3D:translation"))
            for k, v in ents.items()
        }

    a, b = poses(tmp_path / "rows.rrd"), poses(tmp_path / "cols.rrd")
    assert a == b and sum(len(v) for v in a.values()) > 20


def test_same_review_same_data(cube_review, tmp_path):
    """Two saves of one review hold the same entities and values (row ids aside)."""
    _, review, *_ = cube_review
    save_review(tmp_path / "a.rrd", review)
    save_review(tmp_path / "b.rrd", review)

    def content(path):
        # Chunking depends on the batcher's timing: compare each entity's rows as a sorted set.
        return {
            k: sorted(repr(sorted((c, x) for c, x in r.items() if c != "rerun.controls.RowId")) for r in v)
            for k, v in read_rrd(path).items()
        }

    assert content(tmp_path / "a.rrd") == content(tmp_path / "b.rrd")


def test_sphere_setup_mesh_and_ghost(tmp_path):
    from pipeline.tasks.sphere_dropping import scene as scene

    size = 2 * scene.BASE_DIMENSIONS["Glass"].rim_radius * 0.5
    values = {"xOff": 0.04, "yOff": 0.0, "contType": "Glass", "scalingFactor": 0.5, "contSize": size,
              "contHeight": 0.075, "contCurvature": "None", "contColor": "Red"}
    ivs = {"contSize": make_intervals("contSize", np.array([0.05, 0.1, 0.15, 0.2, 0.25, 0.3]), "s"),
           "xOff": make_intervals("xOff", np.array([-0.06, -0.036, -0.012, 0.012, 0.036, 0.06]), "x")}
    rec = {"trial_id": "real/glass 1", "values": values, "found": True, "changed": ["contSize"], "p_now": 0.1, "p_solution": 0.9,
           "solution_intervals": {"contSize": "s4"}, "intervals": {"contSize": "s2"}, "sentence": "The container was too small.", "tree": []}
    review = build_review(SPHERE, ["real/glass 1"], pd.DataFrame(), {}, [rec], intervals=ivs)
    t = review.trials[0]
    assert t.solution_values["contSize"] == pytest.approx(0.225)
    assert "scalingFactor" not in t.solution_values  # re-derived from the new size
    save_review(tmp_path / "s.rrd", review)
    ents = read_rrd(tmp_path / "s.rrd")
    root = "/" + trial_root("real/glass 1")
    assert root == "/trials/real\\/glass\\ 1"
    assert column(ents[f"{root}/world/sphere"], "Ellipsoids3D:half_sizes")[0] == [[pytest.approx(0.033)] * 3]
    verts = np.array(column(ents[f"{root}/world/container"], "Mesh3D:vertex_positions")[0])
    assert 2 * np.hypot(verts[:, 0], verts[:, 1]).max() == pytest.approx(size, rel=1e-5)
    normals = np.array(column(ents[f"{root}/world/container"], "Mesh3D:vertex_normals")[0])
    assert normals.shape == verts.shape and np.allclose(np.linalg.norm(normals, axis=1), 1, atol=1e-5)
    # The ghost container: a wireframe whose rim circle has the solution's contSize.
    strips = column(ents[f"{root}/world/ghost/container"], "LineStrips3D:strips")[0]
    rim = np.array(strips[0])
    assert np.hypot(rim[:, 0], rim[:, 1]) * 2 == pytest.approx(np.full(len(rim), 0.225), rel=1e-5)
    assert f"{root}/world/ghost/sphere" not in ents  # the sphere's release did not change
    sphere_z = column(ents[f"{root}/world/sphere"], "Transform3D:translation")[0][0][2]
    assert sphere_z == pytest.approx(scene.DROP_HEIGHT + scene.RADIUS)


def _views(item) -> list:
    """Every view under a blueprint container (recursively)."""
    if hasattr(item, "origin"):
        return [item]
    return [v for c in getattr(item, "contents", None) or [] for v in _views(c)]


def test_a_tab_without_a_tree_says_why(tmp_path):
    """A record whose search tree was not kept: the tab's tree pane is a text saying why (and
    how to keep the trees), not an empty 2D view; a tab with a tree keeps its 2D view."""
    from pipeline.review.log import TREE_NOTE, review_blueprint

    values = {"xOff": 0.01, "yOff": 0.0, "dropOff": 0.05, "colorUp": "Red", "colorDown": "Blue"}
    base = {"values": values, "found": False, "changed": [], "p_now": 0.2, "intervals": {}, "sentence": "", "nodes_expanded": 17}
    recs = [{"trial_id": "no-tree", **base, "tree": []},
            {"trial_id": "tree", **base, "tree": [{"id": 0, "parent": None, "intervals": {"xOff": "x3"}, "p": 0.2}]}]
    review = build_review(CUBE, ["no-tree", "tree"], pd.DataFrame(), {}, recs)
    save_review(tmp_path / "t.rrd", review)
    ents = read_rrd(tmp_path / "t.rrd")
    bare, full = "/" + trial_root("no-tree"), "/" + trial_root("tree")
    note = column(ents[f"{bare}/{TREE_NOTE}"], "TextDocument:text")[0][0]
    assert "No search tree kept for this trial" in note and "explain.trees" in note and "17 node(s)" in note
    assert f"{bare}/tree/nodes" not in ents and f"{full}/tree/nodes" in ents and f"{full}/{TREE_NOTE}" not in ents
    views = {(type(v).__name__, str(v.origin)) for v in _views(review_blueprint(review).root_container)}
    assert ("TextDocumentView", f"{bare}/{TREE_NOTE}") in views and ("Spatial2DView", f"{bare}/tree") not in views
    assert ("Spatial2DView", f"{full}/tree") in views


def _ns(td) -> int:
    return int(pd.Timedelta(td).value)


def test_since_failure_timeline_is_sim_time_minus_the_failure(cube_review):
    # Every temporal row of a trial (poses, the ghost's, series, events) is on both timelines,
    # since_failure = sim_time - the moment the trial failed (its marker's sim_time), so that
    # one cursor at 0 shows every trial at its failure; a trial that did not fail: at rest.
    path, review, *_ = cube_review
    ents = read_rrd(path)
    failed_seen = 0
    for t in review.trials:
        root = "/" + trial_root(t.trial_id) + "/"
        rows = [r for k, rs in ents.items() if k.startswith(root) for r in rs if not r["_static"]]
        if not rows:  # no trajectory: the setup, static
            assert t.trajectory is None and t.replay is None, t.trial_id
            continue
        marker = [r for r in ents.get(root + "series/height/failed", []) if not r["_static"]]
        if marker:
            failed_seen += 1
            shift = _ns(marker[0]["sim_time"])
            assert _ns(marker[0]["since_failure"]) == 0
        else:  # at rest: the last pose
            shift = max(_ns(r["sim_time"]) for r in ents[root + "world/cube_up"] if not r["_static"])
        for r in rows:
            assert r.get("since_failure") is not None, (t.trial_id, r)
            assert abs(_ns(r["since_failure"]) - (_ns(r["sim_time"]) - shift)) <= 2, (t.trial_id, r)
        if t.trajectory is not None:
            poses = [_ns(r["since_failure"]) for r in ents[root + "world/cube_up"] if not r["_static"]]
            assert min(poses) < 0 <= max(poses) or max(poses) == 0
    assert failed_seen >= 2


def test_blueprint_opens_on_the_index_and_since_failure_paused(cube_review):
    # The index tab first (the served page opens the first trial's once loaded); the time
    # panel on since_failure, paused, so that the page's cursor at 0 stays there.
    from pipeline.review.log import review_blueprint
    from pipeline.review.series import FAILURE_TIMELINE

    _, review, *_ = cube_review
    bp = review_blueprint(review)
    tabs = bp.root_container
    assert tabs.active_tab == 0 and tabs.contents[0].name == "Index" and len(tabs.contents) == len(review.trials) + 1
    assert (bp.time_panel.timeline, bp.time_panel.play_state) == (FAILURE_TIMELINE, "paused")
