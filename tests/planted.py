"""Planted-truth trials: tables sampled from known networks shaped like the paper's tasks.

Continuous values are drawn uniformly inside nominal bins whose marginal shares are equal,
so the learned equal-frequency intervals match the nominal bins and the planted network holds
between the discretized variables.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pyarrow as pa

from pipeline import schema
from pipeline.tasks import TaskSpec, load_task

SPHERE_TRUTH = {
    ("xOff", "inCont"), ("yOff", "inCont"), ("contSize", "inCont"), ("contHeight", "inCont"),
    ("contType", "contSize"), ("contType", "contHeight"), ("contType", "contCurvature"),
}
CUBE_TRUTH = {("xOff", "onTop"), ("yOff", "onTop"), ("dropOff", "onTop")}


def _in_bins(rng, bins: np.ndarray, lo: float, hi: float, k: int) -> np.ndarray:
    w = (hi - lo) / k
    return lo + (bins + rng.uniform(0.0, 1.0, len(bins))) * w


def _choice(rng, probs: np.ndarray, given: np.ndarray) -> np.ndarray:
    """One draw per row from probs[given[row]] (rows of probs sum to 1)."""
    cum = np.cumsum(probs, axis=1)[given]
    u = rng.uniform(0.0, 1.0, len(given))[:, None]
    return np.minimum((u > cum).sum(axis=1), probs.shape[1] - 1)


def _frame(spec: TaskSpec, n: int, values: dict, rng) -> pd.DataFrame:
    # Every base column of the schema (None where a planted trial has no value).
    cols = {name: None for name, _ in schema.TRIAL_BASE_COLUMNS}
    cols.update({
        "trial_id": [f"t{i:07d}" for i in range(n)],
        "task": spec.name,
        "source": "sim",
        "seed": np.arange(n, dtype=np.int64),
        "profile": "planted",
        "steps": np.zeros(n, dtype=np.int64),
        "sim_seconds": np.zeros(n),
        "capped": False,
        "has_trajectory": False,
    })
    for v in spec.variables:
        cols[v.name] = values[v.name] if v.name in values else rng.uniform(0.4, 1.0, n)
    cols[spec.outcome.name] = values[spec.outcome.name]
    cols["recording"] = "planted.mcap"
    return pd.DataFrame(cols)


def sphere_frame(n: int, seed: int = 0) -> pd.DataFrame:
    """Trials of the paper's sphere graph (contColor isolated)."""
    spec = load_task("sphere_dropping")
    rng = np.random.default_rng(seed)
    xi, yi = rng.integers(0, 5, n), rng.integers(0, 5, n)
    ti = rng.integers(0, 3, n)  # Glass, Plate, Bowl
    size_p = np.array([[.4, .3, .2, .1, 0], [0, .1, .2, .3, .4], [.2, .2, .2, .2, .2]])
    height_p = np.array([[0, .1, .2, .3, .4], [.4, .3, .2, .1, 0], [.2, .2, .2, .2, .2]])
    curv_p = np.array([[.8, .1, .1], [.1, .8, .1], [.1, .1, .8]])
    si, hi = _choice(rng, size_p, ti), _choice(rng, height_p, ti)
    ci = _choice(rng, curv_p, ti)
    p = 0.92 - 0.2 * np.abs(xi - 2) - 0.2 * np.abs(yi - 2) + 0.06 * (si - 2) - 0.05 * (hi - 2)
    p = np.clip(p, 0.03, 0.97)
    out = rng.uniform(0, 1, n) < p
    values = {
        "xOff": _in_bins(rng, xi, -0.06, 0.06, 5),
        "yOff": _in_bins(rng, yi, -0.06, 0.06, 5),
        "contType": np.array(["Glass", "Plate", "Bowl"])[ti],
        "contSize": _in_bins(rng, si, 0.063, 0.30, 5),
        "contHeight": _in_bins(rng, hi, 0.015, 0.19, 5),
        "contCurvature": np.array(["None", "Low", "High"])[ci],
        "contColor": np.array(["Red", "Blue", "Green", "Orange"])[rng.integers(0, 4, n)],
        "inCont": out,
    }
    return _frame(spec, n, values, rng)


def cube_frame(n: int, seed: int = 0) -> pd.DataFrame:
    """Trials of the paper's cube graph (colours isolated)."""
    spec = load_task("cube_stacking")
    rng = np.random.default_rng(seed)
    xi, yi, zi = rng.integers(0, 5, n), rng.integers(0, 5, n), rng.integers(0, 7, n)
    p = np.clip(0.97 - 0.22 * np.abs(xi - 2) - 0.22 * np.abs(yi - 2) - 0.05 * zi, 0.02, 0.98)
    colours = np.array(["Red", "Blue", "Green", "Orange"])
    values = {
        "xOff": _in_bins(rng, xi, -0.03, 0.03, 5),
        "yOff": _in_bins(rng, yi, -0.03, 0.03, 5),
        "dropOff": _in_bins(rng, zi, 0.004, 0.10, 7),
        "colorUp": colours[rng.integers(0, 4, n)],
        "colorDown": colours[rng.integers(0, 4, n)],
        "onTop": rng.uniform(0, 1, n) < p,
    }
    return _frame(spec, n, values, rng)


def to_arrow(df: pd.DataFrame, spec: TaskSpec) -> pa.Table:
    """The frame as a table of trials_schema(spec) (dictionary-encoded categories)."""
    return pa.Table.from_pandas(df, schema=schema.trials_schema(spec), preserve_index=False)


def write_trials(path, df: pd.DataFrame, spec: TaskSpec) -> None:
    """Write planted rows as a trials table of `spec`'s schema (the columns tabulate writes)."""
    import pyarrow.parquet as pq

    sch = schema.trials_schema(spec)
    pq.write_table(pa.Table.from_pandas(df[[f.name for f in sch]], schema=sch, preserve_index=False), path)
