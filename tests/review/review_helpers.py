"""Helpers of the review tests: .rrd files read back, intervals and explanation records like a learned cube model's."""

from __future__ import annotations

import os
import socket
import warnings

import numpy as np

os.environ.setdefault("RERUN_ANALYTICS", "0")

from rerun.chunk import RrdReader  # noqa: E402

from pipeline.causal.discretize import make_intervals  # noqa: E402
from pipeline.tasks import load_task  # noqa: E402

CUBE = load_task("cube_stacking")


SPHERE = load_task("sphere_dropping")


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


def rgb(c: int) -> tuple[int, int, int]:
    return ((c >> 24) & 255, (c >> 16) & 255, (c >> 8) & 255)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
