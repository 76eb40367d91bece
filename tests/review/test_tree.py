"""The search tree (pipeline.review.tree): layout, pruning, the path to the fix, the drawing in the .rrd."""

from __future__ import annotations

import dataclasses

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


def _big_tree() -> dict:
    """A record whose search tree has 51 nodes: the failure, 10 children (one moving each of
    five variables up or down), 4 under each; the fix two moves deep, under child 3."""
    start = {"xOff": "x3", "yOff": "y3", "dropOff": "z5", "colorUp": "Red", "colorDown": "Blue"}
    tree = [{"id": 0, "parent": None, "intervals": start, "p": 0.31}]
    moves = [(v, lab) for v in ("xOff", "yOff", "dropOff") for lab in ("1", "2", "4")] + [("colorUp", "Green")]
    for k, (v, lab) in enumerate(moves, 1):
        states = {**start, v: (v[0] if v != "dropOff" else "z") + lab if v != "colorUp" else lab}
        tree.append({"id": k, "parent": 0, "intervals": states, "changed_var": v, "p": 0.3 + k / 100, "supported": True})
    nid = len(tree)
    for k in range(1, 11):
        for j, v in enumerate(("xOff", "yOff", "dropOff", "colorDown")):
            states = {**tree[k]["intervals"], v: {"xOff": "x2", "yOff": "y2", "dropOff": "z4", "colorDown": "Red"}[v]}
            tree.append({"id": nid, "parent": k, "intervals": states, "changed_var": v, "p": 0.5 + j / 10,
                         "solution": k == 3 and v == "dropOff", "supported": True})
            nid += 1
    fix = next(n for n in tree if n.get("solution"))
    return {"tree": tree, "found": True, "changed": ["xOff", "dropOff"], "solution_intervals": fix["intervals"], "p_solution": 0.7}


def _overlap(a, b) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def test_a_big_tree_is_folded_until_every_label_is_legible():
    """51 nodes: the labels' boxes on screen (the layout's text boxes in the 1600 x 1000 tab's
    tree pane) overlap nowhere and stay inside the pane; the path to the fix is whole; every node
    not drawn is counted in a "+k more" or "(+k)" label; the side table has each drawn node."""
    from pipeline.review.tree import TREE_PANE_PX, collapse_tree, label_boxes, tree_table

    e = _big_tree()
    d = tree_drawing(CUBE, e)
    boxes = label_boxes(d)
    assert len(boxes) == len(d.labels) + len(TREE_LEGEND)
    clash = [(d.labels + [t for _, t in TREE_LEGEND])[k] for k, a in enumerate(boxes) for b in boxes[k + 1:] if _overlap(a, b)]
    assert clash == []
    w, h = TREE_PANE_PX
    assert all(0 <= b[0] and b[2] <= w and 0 <= b[1] and b[3] <= h for b in boxes), boxes
    fix = str(next(n["id"] for n in e["tree"] if n.get("solution")))
    assert d.path == ["0", "3", fix] and d.kinds[d.ids.index(fix)] == "fix"
    assert d.labels[d.ids.index(fix)] == "fix dropOff→z4 P=0.70"  # the move from its parent
    assert d.labels[0] == "failure x3 y3 z5 Red Blue P=0.31"
    counted = sum(int(lab.split()[0][1:]) for lab in d.labels if lab.endswith(" more"))
    counted += sum(int(lab.rsplit("(+", 1)[1][:-1]) for lab in d.labels if lab.endswith(")"))
    drawn = sum(1 for lab in d.labels if not lab.endswith(" more"))
    assert drawn + counted == len(e["tree"]) == 51 and d.hidden == counted > 0
    table = tree_table(d)
    assert all(f"| {lab} |" in table for lab in d.labels) and "x3 y3 z5 Red Blue" in table
    # The fold itself, hand-checked: keep 1 sibling of each path node (the best by P).
    nodes = collapse_tree(e["tree"], ["0", "3", fix], 1)
    assert [str(n["id"]) for n in nodes][:4] == ["0", "3", "10", "more:0"]
    assert next(n for n in nodes if n["id"] == "more:0")["more"] == 8 * 5  # 8 children with their 4 each
    assert next(n for n in nodes if str(n["id"]) == "10")["folded"] == 4


def test_the_old_layout_of_the_big_tree_overlapped():
    """The same tree drawn whole at the tidy layout's spacing: its labels pile up (what the
    fold prevents)."""
    from pipeline.review.tree import label_boxes

    e = _big_tree()
    whole = tree_drawing(CUBE, e, pane=(1e5, 1e5))  # a pane so large that nothing is folded
    assert len(whole.ids) == 51
    squeezed = dataclasses.replace(whole, x_range=(min(p[0] for p in whole.positions) - 100, max(p[0] for p in whole.positions) + 100))
    boxes = label_boxes(squeezed)
    assert any(_overlap(a, b) for k, a in enumerate(boxes) for b in boxes[k + 1:])
