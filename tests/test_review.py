"""Review in rerun: real pybullet trials, MCAP, Parquet and .rrd files read back."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

os.environ.setdefault("RERUN_ANALYTICS", "0")

from rerun.chunk import RrdReader  # noqa: E402

from pipeline import review as rv  # noqa: E402
from pipeline.causal.discretize import make_intervals  # noqa: E402
from pipeline.cli import main as whyfail  # noqa: E402
from pipeline.tasks import load_task  # noqa: E402
from rerun import escape_entity_path_part as rr_escape  # noqa: E402
from cdp import one, pb_encode, pb_fields  # noqa: E402 (tests/cdp.py)

CUBE = load_task("cube_stacking")
SPHERE = load_task("sphere_dropping")


# --- helpers ------------------------------------------------------------------------------
def read_rrd(path) -> dict[str, list[dict]]:
    """entity path -> every row logged to it (static and temporal), as dicts."""
    out: dict[str, list[dict]] = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "no footer": expected of a file a server is writing
        reader = RrdReader(str(path))
    try:
        chunks = reader.store().stream()
    except RuntimeError:  # a file still being written by a server has no footer yet
        chunks = reader.stream()
    for chunk in chunks:
        rows = chunk.to_record_batch().to_pylist()
        for r in rows:
            r["_static"] = chunk.is_static
        out.setdefault(chunk.entity_path, []).extend(rows)
    return out


def column(rows: list[dict], name: str) -> list:
    return [r[name] for r in rows if r.get(name) is not None]


def cube_intervals():
    """Intervals like a learned cube model's (metres)."""
    return {
        "xOff": make_intervals("xOff", np.array([-0.03, -0.018, -0.006, 0.006, 0.018, 0.03]), "x"),
        "yOff": make_intervals("yOff", np.array([-0.03, -0.018, -0.006, 0.006, 0.018, 0.03]), "y"),
        "dropOff": make_intervals("dropOff", np.linspace(0.004, 0.10, 8), "z"),
    }


def explanation_for(row: dict, intervals, found: bool = True) -> dict:
    """An explanation record (pipeline.explain.records fields) for a failed trial row: the
    closest solution moves dropOff one interval down, another minimal one moves xOff."""
    start = {v: intervals[v].labels[intervals[v].index(row[v])[0]] for v in intervals}
    start.update(colorUp=row["colorUp"], colorDown=row["colorDown"])
    z = intervals["dropOff"].labels.index(start["dropOff"])
    x = intervals["xOff"].labels.index(start["xOff"])
    z_sol = intervals["dropOff"].labels[max(z - 1, 0)]
    x_sol = intervals["xOff"].labels[2]
    sol = {**start, "dropOff": z_sol}
    other = {**start, "xOff": x_sol}
    tree = [
        {"id": 0, "parent": None, "intervals": start, "changed_var": None, "p": 0.31, "supported": True, "solution": False},
        {"id": 1, "parent": 0, "intervals": other, "changed_var": "xOff", "p": 0.84, "supported": True, "solution": found},
        {"id": 2, "parent": 0, "intervals": sol, "changed_var": "dropOff", "p": 0.93, "supported": True, "solution": found},
        {"id": 3, "parent": 0, "intervals": {**start, "yOff": "y1"}, "changed_var": "yOff", "p": 0.2, "supported": False, "solution": False},
        {"id": 4, "parent": 3, "intervals": {**start, "yOff": "y1", "xOff": "x1"}, "changed_var": "xOff", "p": 0.1, "supported": True, "solution": False},
    ]
    rec = {
        "trial_id": row["trial_id"], "task": CUBE.name, "source": row["source"], "robot": None,
        "values": {v: row[v] for v in ("xOff", "yOff", "dropOff", "colorUp", "colorDown")},
        "intervals": start, "outside_range": [], "p_now": 0.31, "found": found,
        "solution_intervals": sol if found else None, "p_solution": 0.93 if found else None,
        "changed": ["dropOff"] if found else [],
        "sentence": "The upper cube was stacked too high." if found else "No parametrization reaches epsilon = 0.8.",
        "other_solutions": [{"intervals": other, "p": 0.84, "changed": ["xOff"], "sentence": "The upper cube was stacked too far to the right of the lower cube."}] if found else [],
        "best_p": 0.93 if found else 0.31, "nodes_expanded": 4, "search_ms": 0.2, "tree": tree,
    }
    if x == 2:  # the failure already sits in x3: the other solution changes nothing there
        rec["other_solutions"] = []
    return rec


@pytest.fixture(scope="module")
def cube_data(tmp_path_factory):
    """300 real cube trials: simulated in pybullet, recorded to MCAP, tabulated to Parquet."""
    root = tmp_path_factory.mktemp("cube")
    assert whyfail(["simulate", "cube_stacking", "--trials", "300", "--out", str(root / "rec"),
                    "--workers", "1", "--chunk-size", "150", "--trajectories", "failures"]) == 0
    assert whyfail(["tabulate", str(root / "rec"), "--out", str(root / "data")]) == 0
    trials = pd.read_parquet(root / "data" / "trials.parquet")
    traj = pd.read_parquet(root / "data" / "trajectories.parquet")
    return root, trials, traj


@pytest.fixture(scope="module")
def cube_review(cube_data, tmp_path_factory):
    """The review of three failures and one success (which has no trajectory) saved to .rrd."""
    root, trials, traj = cube_data
    ivs = cube_intervals()
    failed = trials[~trials["onTop"]].to_dict("records")
    success = trials[trials["onTop"]].to_dict("records")
    assert len(failed) >= 3 and success, "the simulated sample needs failures and a success"
    records = [explanation_for(failed[0], ivs), explanation_for(failed[1], ivs, found=False), explanation_for(failed[2], ivs)]
    ids = rv.select_trials(records, failures=3) + [success[0]["trial_id"]]
    trajectories = rv.trajectories_from_frame(traj, CUBE.bodies)
    cpt = rv.OutcomeCPT("onTop", ("xOff", "dropOff"), (ivs["xOff"].labels, ivs["dropOff"].labels),
                        np.linspace(0, 1, 35).reshape(5, 7))
    review = rv.build_review(CUBE, ids, trials, trajectories, records, intervals=ivs, cpt=cpt)
    path = tmp_path_factory.mktemp("rrd") / "cube.rrd"
    rv.save_review(path, review)
    return path, review, records, trajectories, success[0]


# --- the .rrd read back -------------------------------------------------------------------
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
        root = "/" + rv.trial_root(t.trial_id)
        for sub in ("world/cube_down", "world/cube_up", "explanation"):
            assert f"{root}/{sub}" in ents, f"{root}/{sub} missing"
        assert column(ents[f"{root}/world/cube_up"], "Boxes3D:half_sizes")[0] == [[pytest.approx(0.025)] * 3]


def test_poses_per_trial_match_the_trajectory(cube_review):
    path, review, _, trajectories, success = cube_review
    ents = read_rrd(path)
    for t in review.trials:
        rows = [r for r in ents["/" + rv.trial_root(t.trial_id) + "/world/cube_up"] if not r["_static"]]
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
    rows = ents["/" + rv.trial_root(success["trial_id"]) + "/world/cube_up"]
    static = column(rows, "Transform3D:translation")
    assert len(static) == 1
    x, y, z = static[0][0]
    assert (x, y) == pytest.approx((success["xOff"], success["yOff"]), abs=1e-6)
    assert z == pytest.approx(0.05 + success["dropOff"] + 0.025, abs=1e-6)
    text = column(ents["/" + rv.trial_root(success["trial_id"]) + "/explanation"], "TextDocument:text")[0][0]
    assert "No recorded trajectory" in text and "succeeded" in text


def test_explanation_markdown(cube_review):
    path, review, records, *_ = cube_review
    ents = read_rrd(path)
    rec = records[0]
    text = column(ents["/" + rv.trial_root(rec["trial_id"]) + "/explanation"], "TextDocument:text")[0][0]
    assert column(ents["/" + rv.trial_root(rec["trial_id"]) + "/explanation"], "TextDocument:media_type")[0] == ["text/markdown"]
    assert text.startswith("# The upper cube was stacked too high.\n")  # the sentence first, as a heading
    assert "P(success) now: **0.310**" in text and "at the closest solution: **0.930**" in text
    assert "**P(success) 0.310 → 0.930** by moving **dropOff**" in text
    # Above the fold: the P values and other solutions come before the outcome and the table.
    assert text.index("P(success) now") < text.index("Other minimal solutions") < text.index("**Failed**") < text.index("| variable |")
    assert "the goal was onTop = True, i.e. *the upper cube stayed on top of the lower cube*" in text
    z_now, z_sol = rec["intervals"]["dropOff"], rec["solution_intervals"]["dropOff"]
    assert f"**{z_now} (" in text and f"**{z_sol} (" in text and "(changed)" in text
    assert f"{rec['values']['xOff'] * 100:.2f} cm" in text
    if rec["other_solutions"]:
        assert "**Other minimal solutions (1)**" in text and "too far to the right" in text
    nf = records[1]
    text_nf = column(ents["/" + rv.trial_root(nf["trial_id"]) + "/explanation"], "TextDocument:text")[0][0]
    assert text_nf.startswith("# No parametrization reaches epsilon = 0.8.") and "0.310" in text_nf


def _rgb(c: int) -> tuple[int, int, int]:
    return ((c >> 24) & 255, (c >> 16) & 255, (c >> 8) & 255)


def test_search_tree_drawing(cube_review):
    path, review, records, *_ = cube_review
    ents = read_rrd(path)
    base = "/" + rv.trial_root(records[0]["trial_id"]) + "/tree"
    nodes = ents[f"{base}/nodes"]
    labels = column(nodes, "Points2D:labels")[0]
    colors = [_rgb(c) for c in column(nodes, "Points2D:colors")[0]]
    xy = [tuple(p) for p in column(nodes, "Points2D:positions")[0]]
    rec = records[0]
    start, sol = rec["intervals"], rec["solution_intervals"]
    conf = " ".join(str(start[v]) for v in ("xOff", "yOff", "dropOff", "colorUp", "colorDown"))
    assert labels[0] == f"failure {conf} P=0.31"  # the full configuration and P, one line
    assert labels[2].startswith("fix ") and sol["dropOff"] in labels[2] and labels[2].endswith("P=0.93")
    # Tidy: leaves 1, 2, 4 side by side, 3 over its child 4, the root over its first and last child.
    dx, dy = rv.TREE_DX, rv.TREE_DY
    assert xy == [(dx, 0), (0, dy), (dx, dy), (2 * dx, dy), (2 * dx, 2 * dy)]
    c = rv.TREE_COLORS
    assert colors == [c["failure"], c["solution"], c["fix"], c["unsupported"], c["expanded"]]
    edges = column(ents[f"{base}/edges"], "LineStrips2D:strips")[0]
    assert len(edges) == 4
    # The path from the failure to the fix (node 2), drawn thick.
    assert [[tuple(p) for p in s] for s in column(ents[f"{base}/path"], "LineStrips2D:strips")[0]] == [[(dx, 0), (dx, dy)]]
    legend = column(ents[f"{base}/legend"], "Points2D:labels")[0]
    assert legend == [text for _, text in rv.TREE_LEGEND]


def test_tree_path_and_bounds():
    tree = [{"id": 0, "parent": None}, {"id": 1, "parent": 0}, {"id": 2, "parent": 1, "solution": True},
            {"id": 3, "parent": 0, "solution": True}]
    e = {"tree": tree, "found": True, "changed": ["x"], "solution_intervals": {"x": "a"}}
    assert rv.path_to(tree, "2") == ["0", "1", "2"]
    d = rv.tree_drawing(CUBE, e)
    assert d.path == ["0", "1", "2"]  # no solution node matches: the first in breadth-first order
    assert d.kinds == ["failure", "path", "fix", "solution"]
    xs = [p[0] for p in d.positions]
    ys = [p[1] for p in d.positions]
    assert d.x_range[0] < min(xs) and d.x_range[1] > max(xs)
    assert d.y_range[0] < min(ys) and d.y_range[1] > max(ys) + rv.TREE_DY  # room for the legend below


def test_ghost_at_the_solution_midpoint(cube_review):
    path, review, records, trajectories, _ = cube_review
    ents = read_rrd(path)
    rec = records[0]
    ivs = cube_intervals()
    z_mid = ivs["dropOff"].midpoint(ivs["dropOff"].labels.index(rec["solution_intervals"]["dropOff"]))
    root = "/" + rv.trial_root(rec["trial_id"])
    ghost = ents[f"{root}/world/ghost/cube_up"]
    x, y, z = column(ghost, "Transform3D:translation")[0][0]
    assert z == pytest.approx(0.05 + z_mid + 0.025, abs=1e-6)
    assert (x, y) == pytest.approx((rec["values"]["xOff"], rec["values"]["yOff"]), abs=1e-6)
    rgba = column(ghost, "Boxes3D:colors")[0][0]
    assert _rgb(rgba) == rv.GHOST_COLOR and (rgba & 255) < 255  # magenta, translucent
    assert column(ghost, "Boxes3D:fill_mode")[0] == [4]  # a transparent fill with its edges
    assert column(ghost, "Boxes3D:labels")[0] == [rv.fix_label(CUBE, rec)]
    assert rv.fix_label(CUBE, rec).startswith("fix: ") and rv.fix_label(CUBE, rec).endswith(", P = 0.93")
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
    assert not any(k.startswith("/" + rv.trial_root(records[1]["trial_id"]) + "/world/ghost") for k in ents)


def test_cpt_tensor_and_heatmap(cube_review):
    path = cube_review[0]
    ents = read_rrd(path)
    assert "/model/cpt_map/image" in ents and "/model/cpt_map/scale" in ents
    img = column(ents["/model/cpt_map/image"], "Image:format")[0][0]
    assert (img["width"], img["height"]) == (7 * rv.CPT_CELL, 5 * rv.CPT_CELL)
    axes = column(ents["/model/cpt_map/labels"], "Points2D:labels")[0]
    assert {"z1", "z7", "x1", "x5", "dropOff →", "1.0", "0.5", "0.0", "P(onTop)"} <= set(axes)
    data = column(ents["/model/cpt"], "Tensor:data")[0][0]
    assert data["shape"] == [5, 7]
    assert data["names"] == ["xOff", "dropOff"]
    legend = column(ents["/model/legend"], "TextDocument:text")[0][0]
    assert "**dropOff**: z1, z2, z3, z4, z5, z6, z7" in legend
    # Each trial's cell (white) and its fix's (green), in the trial's own entity.
    rec = cube_review[2][0]
    r, c = ("x1 x2 x3 x4 x5".split().index(rec["intervals"]["xOff"]), "z1 z2 z3 z4 z5 z6 z7".split().index(rec["intervals"]["dropOff"]))
    cells = ents["/model/cpt_map/cells/" + rr_escape(rec["trial_id"])]
    mins = column(cells, "Boxes2D:half_sizes")[0]
    centers = column(cells, "Boxes2D:centers")[0]
    k = rv.CPT_CELL
    assert tuple(centers[0]) == ((c + 0.5) * k, (r + 0.5) * k) and tuple(mins[0]) == (k / 2, k / 2)
    z_sol = "z1 z2 z3 z4 z5 z6 z7".split().index(rec["solution_intervals"]["dropOff"])
    assert tuple(centers[1]) == ((z_sol + 0.5) * k, (r + 0.5) * k)
    assert column(cells, "Boxes2D:labels")[0] == ["this trial, P 0.31", "fix, P 0.93"]


def test_send_columns_and_per_pose_logging_agree(cube_review, tmp_path):
    _, review, *_ = cube_review
    rv.save_review(tmp_path / "rows.rrd", review, per_pose=True)
    rv.save_review(tmp_path / "cols.rrd", review)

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
    rv.save_review(tmp_path / "a.rrd", review)
    rv.save_review(tmp_path / "b.rrd", review)

    def content(path):
        # Chunking depends on the batcher's timing: compare each entity's rows as a sorted set.
        return {
            k: sorted(repr(sorted((c, x) for c, x in r.items() if c != "rerun.controls.RowId")) for r in v)
            for k, v in read_rrd(path).items()
        }

    assert content(tmp_path / "a.rrd") == content(tmp_path / "b.rrd")


# --- sphere: the container mesh, a ghost container ----------------------------------------
def test_sphere_setup_mesh_and_ghost(tmp_path):
    from pipeline.tasks.sphere_dropping import scene as scene

    size = 2 * scene.BASE_DIMENSIONS["Glass"].rim_radius * 0.5
    values = {"xOff": 0.04, "yOff": 0.0, "contType": "Glass", "scalingFactor": 0.5, "contSize": size,
              "contHeight": 0.075, "contCurvature": "None", "contColor": "Red"}
    ivs = {"contSize": make_intervals("contSize", np.array([0.05, 0.1, 0.15, 0.2, 0.25, 0.3]), "s"),
           "xOff": make_intervals("xOff", np.array([-0.06, -0.036, -0.012, 0.012, 0.036, 0.06]), "x")}
    rec = {"trial_id": "real/glass 1", "values": values, "found": True, "changed": ["contSize"], "p_now": 0.1, "p_solution": 0.9,
           "solution_intervals": {"contSize": "s4"}, "intervals": {"contSize": "s2"}, "sentence": "The container was too small.", "tree": []}
    review = rv.build_review(SPHERE, ["real/glass 1"], pd.DataFrame(), {}, [rec], intervals=ivs)
    t = review.trials[0]
    assert t.solution_values["contSize"] == pytest.approx(0.225)
    assert "scalingFactor" not in t.solution_values  # re-derived from the new size
    rv.save_review(tmp_path / "s.rrd", review)
    ents = read_rrd(tmp_path / "s.rrd")
    root = "/" + rv.trial_root("real/glass 1")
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


# --- pure pieces, hand-checked --------------------------------------------------------------
def test_tree_layout_by_depth():
    tree = [{"id": 0, "parent": None}, {"id": 1, "parent": 0}, {"id": 2, "parent": 0}, {"id": 3, "parent": 1}]
    pos = rv.tree_layout(tree)
    dx, dy = rv.TREE_DX, rv.TREE_DY
    # Leaves 3 and 2 side by side (depth-first), 1 over its only child 3, 0 over 1 and 2.
    assert pos["3"] == (0.0, 2 * dy) and pos["1"] == (0.0, dy) and pos["2"] == (dx, dy)
    assert pos["0"] == (dx / 2, 0.0)


def test_prune_tree_keeps_the_paths_to_solutions():
    # 0 -> 1..4; 2 -> 5, 6; 6 -> 7 (a solution deep in the tree).
    parents = {0: None, 1: 0, 2: 0, 3: 0, 4: 0, 5: 2, 6: 2, 7: 6}
    tree = [{"id": i, "parent": p, "solution": i == 7} for i, p in parents.items()]
    assert [n["id"] for n in rv.prune_tree(tree, 3)] == [0, 1, 2, 6, 7]
    assert len(rv.prune_tree(tree, None)) == len(rv.prune_tree(tree, 8)) == 8


def test_outcome_cpt_from_a_model():
    class CPT:
        support = np.array([5, 0, 9])

    class Model:
        spec = CUBE

        def outcome_cpt(self):
            return ["xOff"], np.array([0.1, 0.8, 0.4])

        def states(self, var):
            return {"onTop": ["False", "True"], "xOff": ["x1", "x2", "x3"]}[var]

        def cpt(self, var):
            return CPT()

    cpt = rv.outcome_cpt(Model())
    assert cpt.parents == ("xOff",) and cpt.parent_states == (("x1", "x2", "x3"),)
    np.testing.assert_allclose(cpt.p_goal, [0.1, 0.8, 0.4])
    img = rv.cpt_heatmap(cpt, cell=2)
    assert img.shape == (2, 6, 3)
    # viridis: p 0.1 and 0.4 are anchors 1 and 4; x2 was never seen: grey.
    assert img[0, 0].tolist() == [72, 36, 117] and img[0, 4].tolist() == [42, 120, 142]
    assert img[0, 2].tolist() == list(rv.NEUTRAL)
    assert rv.viridis(np.array([0.025])).tolist() == [[69, 10, 92]]  # a quarter of the way from anchor 0 to 1


def test_downsample_keeps_the_last_pose():
    from pipeline.trajectory import Trajectory

    t = np.arange(0, 1.0001, 1 / 240)
    traj = Trajectory(("a",), t, np.zeros((1, len(t), 3)), np.tile([0, 0, 0, 1.0], (1, len(t), 1)))
    d = rv.downsample(traj, 30)
    assert len(d) == 31 and d.t[-1] == t[-1]
    assert np.allclose(np.diff(d.t), 1 / 30)


def test_select_trials():
    recs = [{"trial_id": "a", "source": "sim"}, {"trial_id": "b", "source": "real"}, {"trial_id": "c", "source": "sim"}]
    assert rv.select_trials(recs, failures=2) == ["a", "b"]
    assert rv.select_trials(recs, failures=5, sources=["sim"]) == ["a", "c"]
    assert rv.select_trials(recs, trial_ids=["c", "c", "z"]) == ["c", "z"]
    recs[2]["tree"] = [{"id": 0, "parent": None}]
    assert rv.select_trials(recs, failures=2) == ["c", "a"]  # a trial with a tree first


# --- bad input ------------------------------------------------------------------------------
def test_bad_explanations_file_names_the_line(tmp_path):
    p = tmp_path / "e.jsonl"
    p.write_text('{"trial_id": "a", "task": "cube_stacking"}\n{"trial_id": "b", \n')
    from pipeline.errors import TableError
    from pipeline.explain.records import read_explanations_jsonl

    with pytest.raises(TableError, match=r"e\.jsonl, line 2: not valid JSON"):
        read_explanations_jsonl(p, "cube_stacking")
    p.write_text('{"trial_id": "a", "task": "sphere_dropping"}\n')
    with pytest.raises(TableError, match=r"line 1: record of task 'sphere_dropping'"):
        read_explanations_jsonl(p, "cube_stacking")
    with pytest.raises(TableError, match="not found"):
        read_explanations_jsonl(tmp_path / "missing.jsonl")


def test_unknown_trial_is_named(cube_data):
    _, trials, _ = cube_data
    with pytest.raises(rv.ReviewError, match="'nope' is in neither"):
        rv.build_review(CUBE, ["nope"], trials, {}, [])


# --- serving ----------------------------------------------------------------------------------
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_serve_web_on_loopback(cube_review, tmp_path):
    """The viewer's files and the recording come from this process behind a CSP that allows only
    the page's origin; the page refuses other hosts before any request; no rerun process runs."""
    path = cube_review[0]
    web = _free_port()
    server = rv.serve_web(path, "127.0.0.1", web, tmp_path / "srv")
    try:
        rv.wait_listening(server, "127.0.0.1", timeout_s=30)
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
        assert all(blocked >> (int(s) - 1) & 1 for s in rv.STOP_SIGNALS)  # signals go to the main thread
    finally:
        rv.stop_server(server)
    assert not server.thread.is_alive()
    with pytest.raises(OSError):  # nothing listens any more
        socket.create_connection(("127.0.0.1", web), timeout=1).close()


def test_guard_page_and_csp_unit():
    page = rv.viewer_page(b'<html><head><link href="https://fonts.example/x.css" rel="stylesheet" />'
                          b'<link rel="icon" href="favicon.ico" /></head></html>')
    text = page.decode()
    assert "fonts.example" not in text and 'href="favicon.ico"' in text
    assert text.startswith("<html><head><script>") and "var ok=[location.origin];" in text
    csp = rv.content_security_policy()
    assert "connect-src 'self';" in csp and "default-src 'none';" in csp
    assert rv.viewer_url("0.0.0.0", 9090, "a b.rrd") == (
        "http://127.0.0.1:9090/?url=http%3A%2F%2F127.0.0.1%3A9090%2Fa%2520b.rrd&persist=0&notebook=0&hide_welcome_screen")


# --- the command, end to end: simulate, tabulate, learn, explain, review ------------------
@pytest.fixture(scope="module")
def cube_model(cube_data):
    """A model learned by the learn command from the simulated trials."""
    root, _, _ = cube_data
    models = root / "models" / "cube_stacking"
    assert whyfail(["learn", str(root / "data" / "trials.parquet"), "--out", str(models)]) == 0
    return models


def test_review_command_end_to_end(cube_data, cube_model, tmp_path, capsys):
    import yaml

    root, trials, _ = cube_data
    models = cube_model
    params = tmp_path / "params.yaml"
    params.write_text(yaml.safe_dump({
        "explain": {"epsilon": 0.5, "min_support": 1, "trees": "all"},
        "review": {"failures": 3, "rate_hz": 15, "replay_hz": None},
    }))
    expl = tmp_path / "explanations" / "cube_stacking.parquet"
    assert whyfail(["explain", str(models), "--trials", str(root / "data" / "trials.parquet"), "--out", str(expl),
                    "--no-closed-loop", "--params", str(params)]) == 0
    jsonl = expl.with_suffix(".jsonl")
    records = [json.loads(line) for line in jsonl.read_text().splitlines()]
    out = tmp_path / "review" / "cube.rrd"
    capsys.readouterr()
    assert whyfail(["review", str(models), "--data", str(root / "data"), "--explanations", str(jsonl),
                    "--save", str(out), "--params", str(params)]) == 0
    assert f"wrote {out} (3 trial(s))" in capsys.readouterr().out
    ents = read_rrd(out)
    for rec in records[:3]:
        base = "/" + rv.trial_root(rec["trial_id"])
        text = column(ents[f"{base}/explanation"], "TextDocument:text")[0][0]
        assert rec["sentence"] in text
        assert f"P(success) now: **{rec['p_now']:.3f}**" in text
        labels = column(ents[f"{base}/tree/nodes"], "Points2D:labels")[0]
        assert len(labels) == len(rec["tree"]) and labels[0].startswith("failure ")
        # 15 Hz: at most one pose per 1/15 s, plus the last one.
        rows = [r for r in ents[f"{base}/world/cube_up"] if not r["_static"]]
        t = [r["sim_time"].total_seconds() for r in rows]
        assert len(rows) >= 2 and len(t) <= int(t[-1] * 15) + 2
        if rec["found"]:
            assert any(k.startswith(f"{base}/world/ghost/") for k in ents)
    assert len([k for k in ents if k.endswith("/explanation")]) == 3
    from pipeline.causal.model import CausalModel

    m = CausalModel.load(models)
    parents = m.parents("onTop")
    data = column(ents["/model/cpt"], "Tensor:data")[0][0]
    assert data["shape"] == ([len(m.states(v)) for v in parents] or [1])
    assert data["names"] == (parents or ["onTop"])
    # A trial that does not exist is named, exit 2, nothing written.
    bad = tmp_path / "review" / "bad.rrd"
    assert whyfail(["review", str(models), "--data", str(root / "data"), "--explanations", str(jsonl),
                    "--trial", "no-such-trial", "--save", str(bad)]) == 2
    assert "no-such-trial" in capsys.readouterr().err and not bad.exists()
    assert whyfail(["review", str(models), "--failures", "-1", "--save", str(bad)]) == 2
    assert "--failures must be 0 or more" in capsys.readouterr().err and not bad.exists()
    # --serve: the command prints the loopback address, serves, and stops its server on SIGINT.
    web = _free_port()
    cmd = [str(Path(sys.executable).with_name("whyfail")), "review", str(models), "--data", str(root / "data"),
           "--explanations", str(jsonl), "--failures", "2", "--serve", "--web-port", str(web)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, start_new_session=True)
    try:
        line = proc.stdout.readline()
        assert line.strip() == (f"serving 2 trial(s) at http://127.0.0.1:{web}/"
                                f"?url=http%3A%2F%2F127.0.0.1%3A{web}%2Fcube_stacking.rrd&persist=0&notebook=0&hide_welcome_screen")
        with urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=10) as r:
            assert r.status == 200
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=30) == 0
        with pytest.raises(OSError):
            socket.create_connection(("127.0.0.1", web), timeout=1).close()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def test_connect_streams_to_a_running_server(cube_review, tmp_path):
    """--connect: the review streamed to a rerun gRPC server (here one that saves what it gets)."""
    _, review, records, *_ = cube_review
    grpc = _free_port()
    got = tmp_path / "got.rrd"
    proc = subprocess.Popen([rv.rerun_executable(), "--serve-grpc", "--bind", "127.0.0.1", "--port", str(grpc), "--save", str(got)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        rv._wait_port(proc, None, "127.0.0.1", grpc, timeout_s=30)
        rv.connect_review(f"rerun+http://127.0.0.1:{grpc}/proxy", review)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:  # the server writes what it received as it comes
            try:
                ents = read_rrd(got)
                if "/" + rv.trial_root(records[0]["trial_id"]) + "/explanation" in ents:
                    break
            except Exception:
                pass
            time.sleep(0.2)
    finally:
        rv._stop_process(proc)
    ents = read_rrd(got)
    text = column(ents["/" + rv.trial_root(records[0]["trial_id"]) + "/explanation"], "TextDocument:text")[0][0]
    assert records[0]["sentence"] in text
    assert sum(1 for k in ents if k.endswith("/tree/nodes")) == sum(1 for t in review.trials if (t.explanation or {}).get("tree"))


def test_real_trials_with_and_without_a_bag(cube_model, tmp_path, capsys):
    """Real trials (the shipped operator sheet, ingested with its ROS 2 bags): a trial with a bag
    replays its recorded trajectory, one without shows its setup."""
    sheet = Path(__file__).resolve().parents[1] / "recordings" / "real" / "cube_stacking" / "tiago-2026-11-30.csv"
    if not sheet.exists():
        pytest.skip("no shipped real cube sheet")
    assert whyfail(["ingest", str(sheet), "--out", str(tmp_path / "rec")]) == 0
    assert whyfail(["tabulate", str(tmp_path / "rec"), "--out", str(tmp_path / "data")]) == 0
    trials = pd.read_parquet(tmp_path / "data" / "trials.parquet")
    traj = pd.read_parquet(tmp_path / "data" / "trajectories.parquet")
    with_bag = trials[trials["has_trajectory"]].iloc[0]
    without = trials[~trials["has_trajectory"]].iloc[0]
    empty = tmp_path / "none.jsonl"
    empty.write_text("")
    out = tmp_path / "real.rrd"
    assert whyfail(["review", str(cube_model), "--data", str(tmp_path / "data"), "--explanations", str(empty),
                    "--trial", with_bag["trial_id"], "--trial", without["trial_id"], "--save", str(out)]) == 0
    ents = read_rrd(out)
    bag = "/" + rv.trial_root(with_bag["trial_id"])
    rows = [r for r in ents[f"{bag}/world/cube_up"] if not r["_static"]]
    n = int(((traj["trial_id"] == with_bag["trial_id"]) & (traj["body"] == "cube_up")).sum())
    assert len(rows) == n > 1
    text = column(ents[f"{bag}/explanation"], "TextDocument:text")[0][0]
    assert f"(real, robot {with_bag['robot']})" in text and "No recorded trajectory" not in text
    setup = "/" + rv.trial_root(without["trial_id"])
    assert [r for r in ents[f"{setup}/world/cube_up"] if not r["_static"]] == []
    assert column(ents[f"{setup}/world/cube_up"], "Transform3D:translation")[0][0][0] == pytest.approx(without["xOff"], abs=1e-6)


# --- replay, model files, Parquet records, signals, the browser -----------------------------
@pytest.fixture(scope="module")
def cube_explained(cube_data, cube_model, tmp_path_factory):
    """The explain command's records (Parquet and JSON lines) of the simulated failures."""
    import yaml

    root, _, _ = cube_data
    out = tmp_path_factory.mktemp("expl")
    params = out / "params.yaml"
    params.write_text(yaml.safe_dump({"explain": {"epsilon": 0.5, "min_support": 1, "trees": "all"}}))
    expl = out / "cube_stacking.parquet"
    assert whyfail(["explain", str(cube_model), "--trials", str(root / "data" / "trials.parquet"), "--out", str(expl),
                    "--no-closed-loop", "--params", str(params)]) == 0
    return expl, expl.with_suffix(".jsonl")


def test_model_files_read_without_pgmpy_match_the_model(cube_model):
    from pipeline.causal.model import CausalModel
    from pipeline.cli.review import read_review_model

    spec, intervals, cpt = read_review_model(cube_model)
    m = CausalModel.load(cube_model)
    want = rv.outcome_cpt(m)
    assert spec.name == "cube_stacking" and cpt.parents == want.parents and cpt.parent_states == want.parent_states
    np.testing.assert_array_equal(cpt.p_goal, want.p_goal)  # the XMLBIF table in the right order
    np.testing.assert_array_equal(cpt.support, want.support)
    assert {v: iv.edges for v, iv in intervals.items()} == {v: iv.edges for v, iv in m.intervals.items()}


def test_parquet_records_equal_the_json_lines(cube_explained):
    from pipeline.cli.review import read_records

    parquet, jsonl = cube_explained
    lines = {r["trial_id"]: r for r in (json.loads(x) for x in jsonl.read_text().splitlines())}
    sel = read_records(parquet, "cube_stacking", select_only=True)
    assert [r["trial_id"] for r in sel] == list(lines)
    assert [r["tree"] for r in sel] == [len(r["tree"]) for r in lines.values()]
    ids = rv.select_trials(sel, None, 4)
    assert ids == rv.select_trials(list(lines.values()), None, 4)
    got = read_records(parquet, "cube_stacking", ids)
    assert sorted(r["trial_id"] for r in got) == sorted(ids)
    for r in got:
        assert {k: v for k, v in r.items() if k != "search_ms"} == {k: v for k, v in lines[r["trial_id"]].items() if k != "search_ms"}


def test_replay_to_rest_reproduces_the_recording(cube_data, cube_explained):
    """The re-simulation at 240 Hz passes exactly through the recorded 30 Hz poses, has the
    recorded outcome, runs past the moment it was decided to rest, and is deterministic; the
    fix is re-simulated with the same release."""
    from pipeline.cli.review import read_records, read_review_model

    root, trials, traj = cube_data
    parquet, _ = cube_explained
    spec, intervals, cpt = read_review_model(root / "models" / "cube_stacking")
    ids = rv.select_trials(read_records(parquet, spec.name, select_only=True), None, 3)
    records = read_records(parquet, spec.name, ids)
    recorded = rv.trajectories_from_frame(traj[traj["trial_id"].isin(ids)], spec.bodies)
    review = rv.build_review(spec, ids, trials[trials["trial_id"].isin(ids)], recorded, records, intervals=intervals, cpt=cpt)
    a = rv.with_replays(review, 240.0)
    b = rv.with_replays(review, 240.0)
    rows = trials.set_index("trial_id")
    for ta, tb in zip(a.trials, b.trials):
        r, rec = ta.replay, recorded[ta.trial_id]
        assert r.matches is True and r.outcome == bool(rows.loc[ta.trial_id, "onTop"])
        np.testing.assert_array_equal(r.trajectory.positions, tb.replay.trajectory.positions)  # deterministic
        assert np.allclose(np.diff(r.trajectory.t[:-1]), 1 / 240)
        k = np.rint(rec.t * 240).astype(int)
        np.testing.assert_array_equal(r.trajectory.positions[:, k], rec.positions)  # bit for bit
        assert r.trajectory.duration > r.decided_s == pytest.approx(rows.loc[ta.trial_id, "sim_seconds"])
        if ta.explanation["found"]:
            assert ta.fix is not None and ta.fix.trajectory.duration > 0
            xy = ta.fix.trajectory.positions[ta.fix.trajectory.bodies.index("cube_up"), 0, :2]
            moved = [v for v in ("xOff", "yOff") if v in ta.explanation["changed"]]
            for i, v in enumerate(("xOff", "yOff")):
                want = intervals[v].midpoint(intervals[v].labels.index(ta.explanation["solution_intervals"][v])) if v in moved else ta.values[v]
                assert xy[i] == pytest.approx(want, abs=1e-9)
    text = rv.explanation_markdown(spec, a.trials[0], intervals)
    assert "the same outcome as recorded" in text and f"decided it {a.trials[0].replay.decided_s:.2f} s after release" in text


def test_review_command_replays_and_reads_parquet(cube_data, cube_model, cube_explained, tmp_path, capsys):
    root, trials, _ = cube_data
    parquet, _ = cube_explained
    out = tmp_path / "r.rrd"
    assert whyfail(["review", str(cube_model), "--data", str(root / "data"), "--explanations", str(parquet),
                    "--failures", "2", "--save", str(out)]) == 0
    ents = read_rrd(out)
    picked = rv.select_trials([json.loads(x) for x in parquet.with_suffix(".jsonl").read_text().splitlines()], None, 2)
    for tid in picked:
        base = "/" + rv.trial_root(tid)
        t = sorted(r["sim_time"].total_seconds() for r in ents[f"{base}/world/cube_up"] if not r["_static"])
        assert t[1] - t[0] == pytest.approx(1 / 240, abs=1e-6)  # the replay at 240 Hz
        assert t[-1] > float(trials.set_index("trial_id").loc[tid, "sim_seconds"])  # to rest
        h = [r for r in ents[f"{base}/series/height/actual"] if not r["_static"]]
        assert len(h) == len(t)
        assert any(k == f"{base}/series/outcome/failed" for k in ents)
    # The index links each trial; tabs are short.
    index = column(ents["/index"], "TextDocument:text")[0][0]
    assert f"[#{rv.short_id(picked[0])}](recording://{rv.trial_root(picked[0])})" in index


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
    web = _free_port()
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


# --- the review in a real browser ---------------------------------------------------------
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
    expl, tree, cpt = right[int(0.08 * h):int(0.42 * h)], right[int(0.47 * h):int(0.74 * h)], right[int(0.77 * h):int(0.98 * h)]
    r, g, b = left[..., 0], left[..., 1], left[..., 2]
    table = int(((r - b > 25) & (r > 120) & (g > 100) & (b < 200) & (r < 240)).sum())
    ghost = int(((r > 110) & (b > 110) & (g < 90)).sum())
    med = np.median(expl.reshape(-1, 3), axis=0)
    text = int((np.abs(expl - med).max(axis=-1) > 80).sum())
    viridis = sum(_near(cpt, c, 18) for c in rv.VIRIDIS.astype(int))
    return {
        "3D view: table": table, "3D view: ghost": ghost, "explanation: text": text,
        "tree: failure node": _near(tree, rv.TREE_COLORS["failure"]), "tree: fix node": _near(tree, rv.TREE_COLORS["fix"]),
        "CPT: viridis cells": viridis,
    }


_MINIMA = {"3D view: table": 2000, "3D view: ghost": 30, "explanation: text": 400, "tree: failure node": 20,
           "tree: fix node": 20, "CPT: viridis cells": 300}


def _views_by_trial(state: dict, ids: list[str]) -> dict[str, dict[str, list[dict]]]:
    """trial id -> view class -> the views of that trial's tab (by origin under the trial's
    entity, the 3D view by its name: the trial's short number)."""
    out: dict[str, dict[str, list[dict]]] = {i: {} for i in ids}
    for v in state["views"]:
        origin, name, cls = one(v, "origin", ""), one(v, "name", ""), one(v, "class", "")
        for i in ids:
            if origin.startswith("/" + rv.trial_root(i) + "/") or (cls == "3D" and name.startswith(f"#{rv.short_id(i)} ")):
                out[i].setdefault(cls, []).append(v)
    return out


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
    root, _, _ = cube_data
    parquet, _ = cube_explained
    n = 3
    ids = rv.select_trials(read_records(parquet, CUBE.name, select_only=True), None, n, ["sim", "real"])
    assert len(ids) == n
    store = f"Recording:{rv.RERUN_APP_ID}:{rv.RERUN_APP_ID}-review-{CUBE.name}"
    web = _free_port()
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
            assert [one(one(t, "timeline"), "name") for t in rec["timelines"]] == [rv.RERUN_TIMELINE]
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
                mine = [i for i in ids if "/" + rv.trial_root(i) + "/explanation" in _tab_of(bp, c, origins)]
                if mine:
                    tab_of[mine[0]] = c
            assert sorted(tab_of) == sorted(ids) and tabs["active_tab"] == tab_of[ids[0]]  # opens on the first trial
            for i, c in tab_of.items():  # the 3D view (origin /), series, explanation, tree and CPT
                base = "/" + rv.trial_root(i)
                assert _tab_of(bp, c, origins) == {"/", f"{base}/series/height", f"{base}/series/outcome",
                                                   f"{base}/explanation", f"{base}/tree", "/model/cpt_map"}, (i, _tab_of(bp, c, origins))

            def explanation(a: np.ndarray) -> np.ndarray:
                h, w, _ = a.shape
                return a[int(0.08 * h):int(0.42 * h), int(0.61 * w):int(0.99 * w)]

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
                        new = all((np.abs(explanation(now) - e).max(axis=-1) > 60).mean() > 0.01 for e in shown)
                    except Exception as e:  # the websocket's timeout on a busy page
                        counts, new = {"screenshot": repr(e)}, False
                    done = new and all(counts.get(key, 0) >= m for key, m in _MINIMA.items())
                    if done or left() <= 0:
                        break
                print(path, flush=True)
                assert done, f"trial {i}'s tab after {time.monotonic() - t0:.0f} s: {counts} ({path})"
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

