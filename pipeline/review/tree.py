"""The search tree as the review draws it: which nodes, where (a tidy top-down layout), which
is the fix and the path to it, their labels and colours (pipeline.review.log logs it)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

from pipeline.review.text import _fmt_p, _relevant, configuration
from pipeline.tasks import TaskSpec


# Okabe-Ito colours (told apart with every common colour-vision deficiency).
TREE_COLORS = {
    "failure": (213, 94, 0),
    "path": (230, 159, 0),
    "fix": (0, 158, 115),
    "solution": (86, 180, 233),
    "expanded": (0, 114, 178),
    "unsupported": (160, 160, 160),
}
TREE_LEGEND = (
    ("failure", "the failure (root)"),
    ("path", "on the path to the fix"),
    ("fix", "closest solution (the fix)"),
    ("solution", "other solution"),
    ("expanded", "expanded"),
    ("unsupported", "too little training data"),
)
# Tree drawing units: horizontal distance of neighbouring leaves, vertical of depths.
TREE_DX, TREE_DY = 170.0, 80.0


def tree_layout(tree: Sequence[Mapping[str, Any]]) -> dict[str, tuple[float, float]]:
    """A tidy top-down layout: depth on y (down, TREE_DY a level); leaves side by side
    TREE_DX apart in depth-first order; a parent centred over its first and last child, so
    children sit under their parent and no edges cross."""
    ids = [str(n["id"]) for n in tree]
    known = set(ids)
    children: dict[str, list[str]] = {i: [] for i in ids}
    roots = []
    for n in tree:
        p = None if n.get("parent") is None else str(n["parent"])
        if p is None or p not in known or p == str(n["id"]):
            roots.append(str(n["id"]))
        else:
            children[p].append(str(n["id"]))
    pos: dict[str, tuple[float, float]] = {}
    next_leaf = 0

    def place(i: str, depth: int) -> float:
        nonlocal next_leaf
        kids = [c for c in children[i] if c not in pos]
        pos[i] = (0.0, depth * TREE_DY)  # claimed: guards against cycles
        if not kids:
            x = next_leaf * TREE_DX
            next_leaf += 1
        else:
            xs = [place(c, depth + 1) for c in kids]
            x = (xs[0] + xs[-1]) / 2
        pos[i] = (x, depth * TREE_DY)
        return x

    for r in roots:
        place(r, 0)
    for i in ids:  # unreachable nodes (a cycle without a root): a row of their own
        if i not in pos:
            place(i, 0)
    return {i: pos[i] for i in ids}


def closest_solution_node(explanation: Mapping[str, Any]) -> str | None:
    """Id of the tree node that is the explanation's closest solution: the solution node whose
    states match the solution intervals, else the first solution node in breadth-first order."""
    tree = list(explanation.get("tree") or [])
    sol = explanation.get("solution_intervals") or {}
    changed = list(explanation.get("changed") or [])
    for n in tree:
        states = n.get("intervals") or {}
        if n.get("solution") and changed and all(str(states.get(v)) == str(sol.get(v)) for v in changed):
            return str(n["id"])
    return next((str(n["id"]) for n in tree if n.get("solution")), None)


def path_to(tree: Sequence[Mapping[str, Any]], node: str | None) -> list[str]:
    """Ids from the root to `node` (empty if it is not in the tree)."""
    by_id = {str(n["id"]): n for n in tree}
    path: list[str] = []
    cur = by_id.get(str(node)) if node is not None else None
    while cur is not None and str(cur["id"]) not in path:
        path.append(str(cur["id"]))
        p = cur.get("parent")
        cur = by_id.get(str(p)) if p is not None else None
    return path[::-1]


def prune_tree(tree: Sequence[Mapping[str, Any]], max_nodes: int | None) -> list[Mapping[str, Any]]:
    """At most `max_nodes` nodes of a search tree for drawing: the first ones in breadth-first
    (id) order, plus every solution node and its ancestors, so the path to each solution stays."""
    tree = list(tree)
    if max_nodes is None or len(tree) <= max_nodes:
        return tree
    by_id = {str(n["id"]): n for n in tree}
    keep = {str(n["id"]) for n in tree[:max_nodes]}
    for n in tree:
        if not n.get("solution"):
            continue
        cur: Mapping[str, Any] | None = n
        # A parent's id is below its children's (breadth-first), so a kept node's path is kept.
        while cur is not None and str(cur["id"]) not in keep:
            keep.add(str(cur["id"]))
            parent = cur.get("parent")
            cur = by_id.get(str(parent)) if parent is not None else None
    return [n for n in tree if str(n["id"]) in keep]


# What a label takes on screen: the viewer draws a point's label centred under it, at a fixed
# size (pixels, measured on its screenshots), whatever the zoom.
LABEL_CHAR_PX, LABEL_PAD_PX, LABEL_H_PX = 6.6, 12.0, 20.0
NODE_R_PX = 12.0  # the largest node's radius
# The tree's pane in the default layout of a 1600 x 1000 page (pixels, less its title bar; the
# right column's rows share 3 : 4 : 3, log.RIGHT_SHARES).
TREE_PANE_PX = (620.0, 325.0)
LEGEND_ROWS = -(-len(TREE_LEGEND) // 2)  # two columns


def label_px(label: str) -> float:
    """The width (pixels) a label takes on screen."""
    return len(label) * LABEL_CHAR_PX + LABEL_PAD_PX


@dataclass(frozen=True)
class TreeDrawing:
    """A search tree ready to draw in 2D: nodes, edges, the path to the fix, bounds, the
    legend's points, and the nodes' full configurations (for the side table)."""

    ids: list[str]
    positions: list[tuple[float, float]]
    labels: list[str]
    kinds: list[str]  # keys of TREE_COLORS
    edges: list[tuple[str, str]]
    path: list[str]  # root .. closest solution
    x_range: tuple[float, float]
    y_range: tuple[float, float]
    legend_positions: list[tuple[float, float]] = field(default_factory=list)
    configurations: list[str] = field(default_factory=list)
    hidden: int = 0  # nodes folded into "+k more" (and "(+k)") labels


def collapse_tree(tree: Sequence[Mapping[str, Any]], path: Sequence[str], keep: int) -> list[dict[str, Any]]:
    """The tree with siblings off the path folded: each node on the path keeps its child on the
    path and its `keep` best other children (solutions first, then by P); the rest become one
    node `{"id": "more:<parent>", "more": k}` (k: those nodes and everything under them). A kept
    node off the path shows none of its children: it gets `"folded": k`."""
    nodes = [dict(n) for n in tree]
    by_id = {str(n["id"]): n for n in nodes}
    kids: dict[str, list[str]] = {i: [] for i in by_id}
    for n in nodes:
        par = None if n.get("parent") is None else str(n["parent"])
        if par in kids and par != str(n["id"]):
            kids[par].append(str(n["id"]))

    def size(i: str, seen=None) -> int:
        seen = seen if seen is not None else set()
        if i in seen:
            return 0
        seen.add(i)
        return 1 + sum(size(c, seen) for c in kids[i])

    on_path = [str(i) for i in path if str(i) in by_id] or ([str(nodes[0]["id"])] if nodes else [])
    out: list[dict[str, Any]] = [by_id[on_path[0]]]
    for k, i in enumerate(on_path):
        nxt = on_path[k + 1] if k + 1 < len(on_path) else None
        others = sorted((c for c in kids[i] if c != nxt),
                        key=lambda c: (not by_id[c].get("solution"), -float(by_id[c].get("p") or 0.0)))
        shown = [c for c in kids[i] if c == nxt or c in set(others[:keep])]  # in the search's order
        for c in shown:
            out.append(by_id[c])
            if c != nxt and kids[c]:
                by_id[c]["folded"] = size(c) - 1
        rest = others[keep:]
        if rest:
            out.append({"id": f"more:{i}", "parent": by_id[i]["id"], "more": sum(size(c) for c in rest)})
    if on_path and kids[on_path[-1]] and len(on_path) > 1:
        by_id[on_path[-1]]["folded"] = size(on_path[-1]) - 1
    return out


def _move(n: Mapping[str, Any], parent: Mapping[str, Any] | None, names: Sequence[str]) -> str:
    """A node's move from its parent: `height→z4` (its changed variable and interval there)."""
    states = n.get("intervals") or {}
    var = n.get("changed_var")
    if var is None and parent is not None:
        before = parent.get("intervals") or {}
        var = next((k for k in names if str(states.get(k)) != str(before.get(k))), None)
    return f"{var}→{states.get(var)}" if var is not None else configuration(states, names)


MAX_PX_PER_UNIT = 1.5  # a small tree is not blown up past this (TREE_DX: 255 px)


def _bounds(pos: Mapping[str, tuple[float, float]], labels: Mapping[str, str], pane: tuple[float, float]):
    """(px per unit, x_range, y_range, legend points) that fit the tree, its labels and the
    legend in `pane`, or None when the labels of one row cannot all be side by side there."""
    rows: dict[float, list[str]] = {}
    for i, (x, y) in pos.items():
        rows.setdefault(y, []).append(i)
    need = (LABEL_H_PX + NODE_R_PX + 4.0) / TREE_DY  # rows apart: a label between them
    for ids in rows.values():
        ids.sort(key=lambda i: pos[i][0])
        for a, b in zip(ids, ids[1:]):
            gap = pos[b][0] - pos[a][0]
            need = max(need, (label_px(labels[a]) + label_px(labels[b])) / 2 / max(gap, 1e-9))
    ys = [p[1] for p in pos.values()]
    widest = max(label_px(t) for t in labels.values())
    legend_col = max(label_px(text) for _, text in TREE_LEGEND) + NODE_R_PX
    legend_h = LEGEND_ROWS * LABEL_H_PX * 1.4
    span_y = max(ys) - min(ys)

    def width(scale: float) -> float:  # the labels' extent across, pixels
        return (max(x * scale + label_px(labels[i]) / 2 for i, (x, _) in pos.items())
                - min(x * scale - label_px(labels[i]) / 2 for i, (x, _) in pos.items()))

    fit_y = (pane[1] - legend_h - LABEL_H_PX - 3 * NODE_R_PX) / span_y if span_y > 0 else float("inf")
    s = min(fit_y, max(need, MAX_PX_PER_UNIT))
    if s < need or width(need) > pane[0] or widest > pane[0] or pane[0] < 2 * legend_col:
        return None
    lo_s = need  # the largest scale in [need, s] whose labels fit across (width grows with it)
    for _ in range(40):
        if width(s) <= pane[0]:
            break
        mid = (lo_s + s) / 2
        lo_s, s = (mid, s) if width(mid) <= pane[0] else (lo_s, mid)
    else:
        s = lo_s
    if width(s) > pane[0]:
        s = lo_s
    left = min(x * s - label_px(labels[i]) / 2 for i, (x, _) in pos.items())
    right = max(x * s + label_px(labels[i]) / 2 for i, (x, _) in pos.items())
    w, h = pane[0] / s, pane[1] / s
    cx = (left + right) / 2 / s
    x_range = (cx - w / 2, cx + w / 2)
    top = min(ys) - (NODE_R_PX + 2.0) / s
    y_range = (top, top + h)
    y0 = max(ys) + (NODE_R_PX + LABEL_H_PX + 10.0) / s
    legend = [(x_range[0] + (legend_col / 2 + (k // LEGEND_ROWS) * legend_col) / s,
               y0 + (k % LEGEND_ROWS) * LABEL_H_PX * 1.4 / s) for k in range(len(TREE_LEGEND))]
    return s, x_range, y_range, legend


def tree_drawing(spec: TaskSpec, explanation: Mapping[str, Any], max_nodes: int | None = None,
                 pane: tuple[float, float] = TREE_PANE_PX) -> TreeDrawing | None:
    """The tree of a record laid out (`tree_layout`) so that every label can be read in `pane`
    (pixels): the whole tree if its labels fit side by side, else with the siblings off the
    path to the fix folded into "+k more" nodes (`collapse_tree`, fewer kept each try). The
    root is labelled with its configuration and P, every other node with its move from its
    parent (`height→z4 P=0.93`); coloured by kind; the full configurations kept for a side
    table. None without a tree."""
    tree = prune_tree(explanation.get("tree") or [], max_nodes)
    if not tree:
        return None
    fix = closest_solution_node(explanation)
    names = _relevant(spec, explanation)
    full_path = path_to(tree, fix)
    by_id = {str(n["id"]): n for n in tree}
    tries = [None, 3, 2, 1, 0]
    for keep in tries:
        nodes = list(tree) if keep is None else collapse_tree(tree, full_path or [str(tree[0]["id"])], keep)
        ids = [str(n["id"]) for n in nodes]
        known = set(ids)
        pos = tree_layout(nodes)
        labels, kinds, confs = {}, {}, {}
        on_path = set(full_path)
        for n in nodes:
            i = str(n["id"])
            par = None if n.get("parent") is None else str(n["parent"])
            root = par is None or par not in known
            if n.get("more") is not None:
                labels[i], kinds[i], confs[i] = f"+{n['more']} more", "expanded", ""
                continue
            p = f"P={_fmt_p(n.get('p'))[:4]}"
            conf = configuration(n.get("intervals") or {}, names)
            if root:
                label = f"failure {conf} {p}"
            else:
                label = f"{'fix ' if i == fix else ''}{_move(n, by_id.get(par), names)} {p}"
            if n.get("folded"):
                label += f" (+{n['folded']})"
            labels[i], confs[i] = label, conf
            if root:
                kinds[i] = "failure"
            elif i == fix:
                kinds[i] = "fix"
            elif i in on_path:
                kinds[i] = "path"
            elif n.get("solution"):
                kinds[i] = "solution"
            elif n.get("supported") is False:
                kinds[i] = "unsupported"
            else:
                kinds[i] = "expanded"
        fitted = _bounds(pos, labels, pane)
        if fitted is not None or keep == tries[-1]:
            break
    if fitted is None:  # even folded the labels do not fit: the old bounds, the tree as it is
        xs, ys = [p[0] for p in pos.values()], [p[1] for p in pos.values()]
        x_range = (min(xs) - 0.75 * TREE_DX, max(max(xs), min(xs) + 3.0 * TREE_DX) + 0.75 * TREE_DX)
        y_range = (min(ys) - 0.6 * TREE_DY, max(ys) + (0.9 + 0.45 * LEGEND_ROWS) * TREE_DY)
        x0, y0 = x_range[0] + 0.8 * TREE_DX, max(ys) + 0.9 * TREE_DY
        legend = [(x0 + (k // LEGEND_ROWS) * 1.6 * TREE_DX, y0 + (k % LEGEND_ROWS) * 0.45 * TREE_DY) for k in range(len(TREE_LEGEND))]
    else:
        _, x_range, y_range, legend = fitted
    path = [i for i in full_path if i in set(ids)]
    edges = [(str(n["parent"]), str(n["id"])) for n in nodes if n.get("parent") is not None and str(n["parent"]) in known]
    hidden = len(tree) - sum(1 for n in nodes if n.get("more") is None)
    return TreeDrawing(ids, [pos[i] for i in ids], [labels[i] for i in ids], [kinds[i] for i in ids], edges, path,
                       x_range, y_range, legend, [confs[i] for i in ids], hidden)


def label_boxes(drawing: TreeDrawing, pane: tuple[float, float] = TREE_PANE_PX) -> list[tuple[float, float, float, float]]:
    """Where each node's and legend item's label lands on screen (x0, y0, x1, y1 pixels in the
    pane) when the view shows the drawing's bounds fitted to `pane`: centred under its point."""
    (x0, x1), (y0, y1) = drawing.x_range, drawing.y_range
    s = min(pane[0] / (x1 - x0), pane[1] / (y1 - y0))
    ox, oy = (pane[0] - (x1 - x0) * s) / 2, (pane[1] - (y1 - y0) * s) / 2
    out = []
    for (x, y), text in [*zip(drawing.positions, drawing.labels), *zip(drawing.legend_positions, [t for _, t in TREE_LEGEND])]:
        cx, cy = ox + (x - x0) * s, oy + (y - y0) * s
        w = label_px(text)
        out.append((cx - w / 2, cy + NODE_R_PX / 2, cx + w / 2, cy + NODE_R_PX / 2 + LABEL_H_PX))
    return out


def tree_table(drawing: TreeDrawing) -> str:
    """Markdown: every drawn node's label and full configuration (the side table of the tree)."""
    lines = ["", "**Search tree** (as drawn" + (f"; {drawing.hidden} node(s) folded into \"+k more\"" if drawing.hidden else "")
             + "):", "", "| node | configuration |", "|---|---|"]
    for label, conf in zip(drawing.labels, drawing.configurations):
        lines.append(f"| {label} | {conf or '–'} |")
    return "\n".join(lines) + "\n"
