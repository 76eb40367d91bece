"""The DAG as a PNG, headless: nodes in layers by depth, the outcome at the bottom; arcs
coloured by how they were oriented (blue: by hand, the `orient` param, as the paper's blue
edges; grey: background knowledge of the spec; purple: a deterministic child; green:
required by params; black: the data).

Drawn with Pillow (boxes, lines, arrow heads and text on an 800 x 500 image): importing
matplotlib and rendering this one figure through it cost more than the rest of `whyfail
learn` on 800,000 rows; Pillow draws it in milliseconds. The paper's figures (heat maps,
colour bars) stay in matplotlib (`pipeline.plots`).
"""

from __future__ import annotations

import math
from pathlib import Path

from PIL import Image, ImageDraw, ImageFont

# matplotlib's tab10 colours, as before.
COLOURS = {"orient": "#1f77b4", "knowledge": "#737373", "required": "#2ca02c", "deterministic": "#9467bd", "v-structure": "#000000", "meek": "#000000"}
LEGEND = {"orient": "directed by hand (orient)", "knowledge": "directed by task knowledge", "required": "required (params)", "deterministic": "a function of its parent", "v-structure": "directed by the data", "meek": "directed by the data"}
NODE_FACE = "#e8f0ff"
OUTCOME_FACE = "#ffe9c6"
WIDTH, HEIGHT = 800, 500
SCALE = 2  # drawn at twice the size and reduced: smooth lines and text


def _layers(nodes: list[str], edges: list[tuple[str, str]], outcome: str) -> dict[str, int]:
    depth = {n: 0 for n in nodes}
    for _ in nodes:
        for a, b in edges:
            depth[b] = max(depth[b], depth[a] + 1)
    bottom = max(depth.values()) + (0 if any(b == outcome for _, b in edges) else 1)
    depth[outcome] = max(bottom, 1)
    return depth


def _positions(nodes: list[str], edges: list[tuple[str, str]], outcome: str) -> dict[str, tuple[float, float]]:
    """Node centres in [0, 1] x [0, 1] (y up), one row per depth."""
    depth = _layers(nodes, edges, outcome)
    rows: dict[int, list[str]] = {}
    for n in nodes:
        rows.setdefault(depth[n], []).append(n)
    pos = {}
    for d, ns in rows.items():
        for i, n in enumerate(ns):
            pos[n] = ((i + 1) / (len(ns) + 1), 1.0 - d / (max(rows) + 1))
    return pos


def _font(size: int) -> ImageFont.ImageFont:
    try:
        return ImageFont.load_default(size=size)
    except (TypeError, OSError):  # Pillow without FreeType: the fixed bitmap font
        return ImageFont.load_default()


def _box_exit(cx: float, cy: float, hw: float, hh: float, dx: float, dy: float) -> tuple[float, float]:
    """Where the ray from a box's centre in direction (dx, dy) leaves the box."""
    t = min(hw / abs(dx) if dx else math.inf, hh / abs(dy) if dy else math.inf)
    return cx + dx * t, cy + dy * t


def write_dag_png(path: str | Path, nodes: list[str], edges: list[tuple[str, str]], origin: dict, outcome: str, title: str = "") -> None:
    """Draw the DAG to `path` (PNG)."""
    s = SCALE
    img = Image.new("RGB", (WIDTH * s, HEIGHT * s), "white")
    draw = ImageDraw.Draw(img)
    font, small, big = _font(13 * s), _font(11 * s), _font(15 * s)
    pos = _positions(nodes, edges, outcome)
    kinds = {LEGEND.get(origin.get(e, "v-structure"), "") for e in edges}
    top, bottom, left, right = 60 * s, (40 + 16 * len(kinds)) * s, 20 * s, 20 * s
    y_lo = min(p[1] for p in pos.values())
    span = (1.0 - y_lo) or 1.0

    def xy(p: tuple[float, float]) -> tuple[float, float]:
        return left + p[0] * (WIDTH * s - left - right), top + (1.0 - p[1]) / span * (HEIGHT * s - top - bottom)

    centres = {n: xy(p) for n, p in pos.items()}
    pad = 8 * s
    half = {}
    for n in nodes:
        x0, y0, x1, y1 = draw.textbbox((0, 0), n, font=font)
        half[n] = ((x1 - x0) / 2 + pad, (y1 - y0) / 2 + pad)
    used: dict[str, str] = {}
    for a, b in edges:
        how = origin.get((a, b), "v-structure")
        colour = COLOURS.get(how, "#000000")
        used.setdefault(LEGEND.get(how, how), colour)
        (ax, ay), (bx, by) = centres[a], centres[b]
        length = math.hypot(bx - ax, by - ay) or 1.0
        dx, dy = (bx - ax) / length, (by - ay) / length
        start = _box_exit(ax, ay, *half[a], dx, dy)
        end = _box_exit(bx, by, *half[b], -dx, -dy)
        head, wing = 14 * s, 5 * s
        base = (end[0] - dx * head, end[1] - dy * head)
        draw.line([start, base], fill=colour, width=2 * s)
        draw.polygon([end, (base[0] - dy * wing, base[1] + dx * wing), (base[0] + dy * wing, base[1] - dx * wing)], fill=colour)
    for n, (cx, cy) in centres.items():
        hw, hh = half[n]
        face = OUTCOME_FACE if n == outcome else NODE_FACE
        draw.rounded_rectangle([cx - hw, cy - hh, cx + hw, cy + hh], radius=6 * s, fill=face, outline="#4d4d4d", width=s)
        draw.text((cx, cy), n, fill="black", font=font, anchor="mm")
    y = HEIGHT * s - 12 * s - 16 * s * len(used)
    for label, colour in used.items():
        draw.line([(left, y), (left + 28 * s, y)], fill=colour, width=3 * s)
        draw.text((left + 36 * s, y), label, fill="black", font=small, anchor="lm")
        y += 16 * s
    if title:
        draw.text((WIDTH * s / 2, 18 * s), title, fill="black", font=big, anchor="mm")
    img.resize((WIDTH, HEIGHT), Image.LANCZOS).save(path, format="PNG")
