"""The search tree (pipeline.review.tree): layout, pruning, the path to the fix, the drawing in the .rrd."""

from __future__ import annotations

import os

os.environ.setdefault("RERUN_ANALYTICS", "0")

from review_helpers import CUBE, column, read_rrd, rgb  # noqa: E402 (tests/review/review_helpers.py)

from pipeline.review.log import trial_root  # noqa: E402
from pipeline.review.tree import (  # noqa: E402
    TREE_COLORS,
    TREE_DX,
    TREE_DY,
    TREE_LEGEND,
    path_to,
    prune_tree,
    tree_drawing,
    tree_layout,
)


def test_search_tree_drawing(cube_review):
    path, review, records, *_ = cube_review
    ents = read_rrd(path)
    base = "/" + trial_root(records[0]["trial_id"]) + "/tree"
    nodes = ents[f"{base}/nodes"]
    labels = column(nodes, "Points2D:labels")[0]
    colors = [rgb(c) for c in column(nodes, "Points2D:colors")[0]]
    xy = [tuple(p) for p in column(nodes, "Points2D:positions")[0]]
    rec = records[0]
    start, sol = rec["intervals"], rec["solution_intervals"]
    conf = " ".join(str(start[v]) for v in ("xOff", "yOff", "dropOff", "colorUp", "colorDown"))
    assert labels[0] == f"failure {conf} P=0.31"  # the full configuration and P, one line
    assert labels[2].startswith("fix ") and sol["dropOff"] in labels[2] and labels[2].endswith("P=0.93")
    # Tidy: leaves 1, 2, 4 side by side, 3 over its child 4, the root over its first and last child.
    dx, dy = TREE_DX, TREE_DY
    assert xy == [(dx, 0), (0, dy), (dx, dy), (2 * dx, dy), (2 * dx, 2 * dy)]
    c = TREE_COLORS
    assert colors == [c["failure"], c["solution"], c["fix"], c["unsupported"], c["expanded"]]
    edges = column(ents[f"{base}/edges"], "LineStrips2D:strips")[0]
    assert len(edges) == 4
    # The path from the failure to the fix (node 2), drawn thick.
    assert [[tuple(p) for p in s] for s in column(ents[f"{base}/path"], "LineStrips2D:strips")[0]] == [[(dx, 0), (dx, dy)]]
    legend = column(ents[f"{base}/legend"], "Points2D:labels")[0]
    assert legend == [text for _, text in TREE_LEGEND]


def test_tree_path_and_bounds():
    tree = [{"id": 0, "parent": None}, {"id": 1, "parent": 0}, {"id": 2, "parent": 1, "solution": True},
            {"id": 3, "parent": 0, "solution": True}]
    e = {"tree": tree, "found": True, "changed": ["x"], "solution_intervals": {"x": "a"}}
    assert path_to(tree, "2") == ["0", "1", "2"]
    d = tree_drawing(CUBE, e)
    assert d.path == ["0", "1", "2"]  # no solution node matches: the first in breadth-first order
    assert d.kinds == ["failure", "path", "fix", "solution"]
    xs = [p[0] for p in d.positions]
    ys = [p[1] for p in d.positions]
    assert d.x_range[0] < min(xs) and d.x_range[1] > max(xs)
    assert d.y_range[0] < min(ys) and d.y_range[1] > max(ys) + TREE_DY  # room for the legend below


def test_tree_layout_by_depth():
    tree = [{"id": 0, "parent": None}, {"id": 1, "parent": 0}, {"id": 2, "parent": 0}, {"id": 3, "parent": 1}]
    pos = tree_layout(tree)
    dx, dy = TREE_DX, TREE_DY
    # Leaves 3 and 2 side by side (depth-first), 1 over its only child 3, 0 over 1 and 2.
    assert pos["3"] == (0.0, 2 * dy) and pos["1"] == (0.0, dy) and pos["2"] == (dx, dy)
    assert pos["0"] == (dx / 2, 0.0)


def test_prune_tree_keeps_the_paths_to_solutions():
    # 0 -> 1..4; 2 -> 5, 6; 6 -> 7 (a solution deep in the tree).
    parents = {0: None, 1: 0, 2: 0, 3: 0, 4: 0, 5: 2, 6: 2, 7: 6}
    tree = [{"id": i, "parent": p, "solution": i == 7} for i, p in parents.items()]
    assert [n["id"] for n in prune_tree(tree, 3)] == [0, 1, 2, 6, 7]
    assert len(prune_tree(tree, None)) == len(prune_tree(tree, 8)) == 8
