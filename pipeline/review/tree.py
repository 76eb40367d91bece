"""The search tree as the review draws it: which nodes, where (a tidy top-down layout), which
is the fix and the path to it, their labels and colours (pipeline.review.log logs it)."""

from __future__ import annotations

from dataclasses import dataclass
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


@dataclass(frozen=True)
class TreeDrawing:
    """A search tree ready to draw in 2D: nodes, edges, the path to the fix, bounds."""

    ids: list[str]
    positions: list[tuple[float, float]]
    labels: list[str]
    kinds: list[str]  # keys of TREE_COLORS
    edges: list[tuple[str, str]]
    path: list[str]  # root .. closest solution
    x_range: tuple[float, float]
    y_range: tuple[float, float]


def tree_drawing(spec: TaskSpec, explanation: Mapping[str, Any], max_nodes: int | None = None) -> TreeDrawing | None:
    """The tree of a record laid out (`tree_layout`), each node labelled with its full
    configuration and P, coloured by its kind, with the path from the failure to the closest
    solution; bounds that fit the tree and its legend. None without a tree."""
    tree = prune_tree(explanation.get("tree") or [], max_nodes)
    if not tree:
        return None
    ids = [str(n["id"]) for n in tree]
    known = set(ids)
    fix = closest_solution_node(explanation)
    path = path_to(tree, fix)
    on_path = set(path)
    names = _relevant(spec, explanation)
    pos = tree_layout(tree)
    labels, kinds = [], []
    for n in tree:
        i = str(n["id"])
        root = n.get("parent") is None or str(n.get("parent")) not in known
        conf = configuration(n.get("intervals") or {}, names)
        labels.append(f"{'failure ' if root else ('fix ' if i == fix else '')}{conf} P={_fmt_p(n.get('p'))[:4]}")
        if root:
            kinds.append("failure")
        elif i == fix:
            kinds.append("fix")
        elif i in on_path:
            kinds.append("path")
        elif n.get("solution"):
            kinds.append("solution")
        elif n.get("supported") is False:
            kinds.append("unsupported")
        else:
            kinds.append("expanded")
    edges = [(str(n["parent"]), str(n["id"])) for n in tree if n.get("parent") is not None and str(n["parent"]) in known]
    xs = [p[0] for p in pos.values()]
    ys = [p[1] for p in pos.values()]
    # The legend: two columns under the tree (labels are drawn at a fixed size on screen).
    rows = -(-len(TREE_LEGEND) // 2)
    x_range = (min(xs) - 0.75 * TREE_DX, max(max(xs), min(xs) + 3.0 * TREE_DX) + 0.75 * TREE_DX)
    y_range = (min(ys) - 0.6 * TREE_DY, max(ys) + (0.9 + 0.45 * rows) * TREE_DY)
    return TreeDrawing(ids, [pos[i] for i in ids], labels, kinds, edges, path, x_range, y_range)
