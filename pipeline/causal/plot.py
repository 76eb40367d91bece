"""The DAG as a PNG (matplotlib, headless): nodes in layers by depth, the outcome at the
bottom; arcs coloured by how they were oriented (blue: by hand, the `orient` param, as the
paper's blue edges; grey: background knowledge of the spec; purple: a deterministic child; black: the data)."""

from __future__ import annotations

from pathlib import Path

# The Agg canvas and a bare Figure: no pyplot (its import costs seconds and its global
# figure state is not needed to write one PNG), no GUI backend.
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

COLOURS = {"orient": "tab:blue", "knowledge": "0.45", "required": "tab:green", "deterministic": "tab:purple", "v-structure": "black", "meek": "black"}
LEGEND = {"orient": "directed by hand (orient)", "knowledge": "directed by task knowledge", "required": "required (params)", "deterministic": "a function of its parent", "v-structure": "directed by the data", "meek": "directed by the data"}


def _layers(nodes: list[str], edges: list[tuple[str, str]], outcome: str) -> dict[str, int]:
    depth = {n: 0 for n in nodes}
    for _ in nodes:
        for a, b in edges:
            depth[b] = max(depth[b], depth[a] + 1)
    bottom = max(depth.values()) + (0 if any(b == outcome for _, b in edges) else 1)
    depth[outcome] = max(bottom, 1)
    return depth


def write_dag_png(path: str | Path, nodes: list[str], edges: list[tuple[str, str]], origin: dict, outcome: str, title: str = "") -> None:
    """Draw the DAG to `path` (PNG)."""
    depth = _layers(nodes, edges, outcome)
    rows: dict[int, list[str]] = {}
    for n in nodes:
        rows.setdefault(depth[n], []).append(n)
    pos = {}
    for d, ns in rows.items():
        for i, n in enumerate(ns):
            pos[n] = ((i + 1) / (len(ns) + 1), 1.0 - d / (max(rows) + 1))
    fig = Figure(figsize=(8, 5), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    ax.set_axis_off()
    used = {}
    for a, b in edges:
        how = origin.get((a, b), "v-structure")
        colour = COLOURS.get(how, "black")
        used[LEGEND.get(how, how)] = colour
        ax.annotate("", xy=pos[b], xytext=pos[a], arrowprops=dict(arrowstyle="-|>", color=colour, lw=1.8, shrinkA=22, shrinkB=22))
    for n, (x, y) in pos.items():
        face = "#ffe9c6" if n == outcome else "#e8f0ff"
        ax.text(x, y, n, ha="center", va="center", fontsize=10, bbox=dict(boxstyle="round,pad=0.4", fc=face, ec="0.3"))
    for label, colour in used.items():
        ax.plot([], [], color=colour, lw=2, label=label)
    if used:
        ax.legend(loc="lower left", fontsize=8, frameon=False)
    ax.set_xlim(0, 1)
    ax.set_ylim(-0.05, 1.05)
    if title:
        ax.set_title(title)
    fig.savefig(path, format="png")
