"""sim2real accuracy: how well the simulation-learned model predicts the real robot.

Paper section V-B. Real trials are grouped by evaluation point (trials whose point
variables have identical values); at each point P_real = successes / trials and P_model is
the model's P(outcome in X_goal) given the intervals of the values the point specifies (the
other variables marginalized). Then

    sim2real accuracy = 1 - mean over points |P_model - P_real|
    correspondence(A, B) = 1 - mean over the points both robots ran |P_A - P_B|

Each figure gets a seeded percentile bootstrap interval that resamples trials within each
point (with replacement): for a point with k successes in n trials that is a draw of
Binomial(n, k / n), done for every point and every resample at once.

Everything here is a pure function over DataFrames and arrays; the model is any object with
the CausalModel query API (`to_states`, `p_goal`, `intervals`).
"""

from __future__ import annotations

import logging
import math
import zlib
from dataclasses import dataclass
from typing import Any, Iterable, Sequence

import numpy as np
import pandas as pd

from pipeline.errors import TableError
from pipeline.tasks import TaskSpec

log = logging.getLogger(__name__)

DEFINITION = (
    "sim2real accuracy = 1 - mean over evaluation points of |P_model - P_real|, where an "
    "evaluation point is a set of real trials with identical values of the point variables, "
    "P_real = successes / trials at the point and P_model = P(outcome in goal | the intervals "
    "of the point's values), other variables marginalized. correspondence(A, B) = 1 - mean "
    "over the points both robots ran of |P_A - P_B|. Intervals: percentile bootstrap that "
    "resamples trials within each point."
)

# Columns of the per-point table besides the point variables and their intervals.
POINT_COLUMNS = ["task", "robot", "point", "trials", "successes", "p_real", "p_real_low", "p_real_high"]
# Values are compared at this resolution when trials are grouped into points (metres: 1 nm).
KEY_DECIMALS = 9


@dataclass(frozen=True)
class Figure:
    """One agreement figure with its bootstrap interval."""

    # 1 - mean |P_a - P_b| over `points` points.
    value: float
    low: float
    high: float
    points: int
    # Trials behind the figure (both sides for a correspondence).
    trials: int

    def as_dict(self) -> dict[str, float | int]:
        return {
            "value": round(self.value, 6),
            "ci_low": round(self.low, 6),
            "ci_high": round(self.high, 6),
            "points": self.points,
            "trials": self.trials,
        }


# --- the numbers ---------------------------------------------------------------------------


def agreement(p_a: Sequence[float], p_b: Sequence[float]) -> float:
    """1 - mean |p_a - p_b| over paired points (NaN if there are none)."""
    a, b = np.asarray(p_a, float), np.asarray(p_b, float)
    if a.shape != b.shape:
        raise ValueError(f"agreement: {a.shape} probabilities against {b.shape}")
    if a.size == 0:
        return math.nan
    return float(1.0 - np.mean(np.abs(a - b)))


def sim2real_accuracy(p_model: Sequence[float], p_real: Sequence[float]) -> float:
    """The paper's sim2real accuracy: 1 - mean over points |P_model - P_real|."""
    return agreement(p_model, p_real)


def correspondence(p_a: Sequence[float], p_b: Sequence[float]) -> float:
    """Correspondence of two robots on shared points: 1 - mean |P_A - P_B|."""
    return agreement(p_a, p_b)


def stream_rng(seed: int, *key: str) -> np.random.Generator:
    """A generator that depends on `seed` and the names in `key` alone (not on call order)."""
    words = tuple(zlib.crc32(k.encode()) for k in key)
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=words))


def _resample_rates(rng: np.random.Generator, successes, trials, resamples: int) -> np.ndarray:
    """(resamples, points) success rates, trials resampled with replacement within each point."""
    k = np.asarray(successes, np.int64)
    n = np.asarray(trials, np.int64)
    if np.any(n <= 0) or np.any(k < 0) or np.any(k > n):
        raise ValueError("bootstrap: every point needs 0 <= successes <= trials and trials > 0")
    return rng.binomial(n, k / n, size=(resamples, n.size)) / n


def bootstrap_agreement(
    rng: np.random.Generator,
    a: tuple[Sequence[int], Sequence[int]] | Sequence[float],
    b: tuple[Sequence[int], Sequence[int]],
    resamples: int = 2000,
    level: float = 0.95,
) -> Figure:
    """Agreement of `a` and `b` with a percentile bootstrap interval.

    `b` is observed counts (successes, trials) per point; `a` is either fixed probabilities
    (the model's, for sim2real accuracy) or counts too (another robot, for correspondence),
    in which case both sides are resampled independently.
    """
    kb, nb = (np.asarray(x, np.int64) for x in b)
    p_b = kb / nb
    if isinstance(a, tuple):
        ka, na = (np.asarray(x, np.int64) for x in a)
        p_a = ka / na
        trials = int(na.sum() + nb.sum())
    else:
        p_a = np.asarray(a, float)
        ka = na = None
        trials = int(nb.sum())
    value = agreement(p_a, p_b)
    if p_b.size == 0:
        return Figure(math.nan, math.nan, math.nan, 0, 0)
    rates_b = _resample_rates(rng, kb, nb, resamples)
    rates_a = _resample_rates(rng, ka, na, resamples) if ka is not None else p_a[None, :]
    boots = 1.0 - np.mean(np.abs(rates_a - rates_b), axis=1)
    tail = (1.0 - level) / 2.0
    low, high = np.quantile(boots, [tail, 1.0 - tail])
    return Figure(value, float(low), float(high), int(p_b.size), trials)


def wilson_interval(successes, trials, level: float = 0.95) -> tuple[np.ndarray, np.ndarray]:
    """Wilson score interval of a binomial rate, per point (wide for few trials)."""
    from scipy.stats import norm

    k = np.asarray(successes, float)
    n = np.asarray(trials, float)
    z = float(norm.ppf(0.5 + level / 2.0))
    p = k / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return np.clip(centre - half, 0.0, 1.0), np.clip(centre + half, 0.0, 1.0)


# --- evaluation points -----------------------------------------------------------------------


def success_of(outcome: pd.Series, spec: TaskSpec) -> np.ndarray:
    """True where the outcome is one of the task's goal values (X_goal)."""
    return outcome.isin(list(spec.outcome.goal)).to_numpy(bool)


def default_point_variables(spec: TaskSpec, real: pd.DataFrame) -> list[str]:
    """The model variables the real trials record (a column with at least one value)."""
    return [v.name for v in spec.model_variables if v.name in real and real[v.name].notna().any()]


def _key_value(value: Any) -> Any:
    if value is None or (isinstance(value, float) and math.isnan(value)) or value is pd.NA:
        return None
    if isinstance(value, (float, np.floating)):
        return round(float(value), KEY_DECIMALS)
    return str(value)


def _sort_key(key: tuple) -> tuple:
    # None sorts last; numbers before strings within a column never mix (one column, one type).
    return tuple((v is None, v if v is not None else 0) for v in key)


def evaluation_points(
    trials: pd.DataFrame, spec: TaskSpec, point_vars: Sequence[str], level: float = 0.95
) -> pd.DataFrame:
    """One row per (robot, evaluation point) of the real trials in `trials`.

    A point is a set of real trials of one robot with identical values of `point_vars`
    (compared at 1e-9; a missing value is part of the key and leaves that variable
    unspecified). Point ids (p01, p02, ...) are shared across robots, so the same physical
    point has the same id for every robot. Columns: task, robot, point, the point variables,
    trials, successes, p_real and its Wilson interval.
    """
    missing = [v for v in [*point_vars, spec.outcome.name, "source", "robot"] if v not in trials]
    if missing:
        raise TableError(f"trials table of {spec.name!r} lacks columns {missing}")
    real = trials[trials["source"] == "real"]
    if real.empty:
        return pd.DataFrame(columns=[*POINT_COLUMNS[:3], *point_vars, *POINT_COLUMNS[3:]])
    robots = real["robot"].astype(object).where(real["robot"].notna(), "unknown").astype(str)
    keys = [tuple(_key_value(row[v]) for v in point_vars) for _, row in real[list(point_vars)].astype(object).iterrows()]
    ok = success_of(real[spec.outcome.name], spec)
    ids = {k: f"p{i + 1:02d}" for i, k in enumerate(sorted(set(keys), key=_sort_key))}
    counts: dict[tuple[str, tuple], list[int]] = {}
    for robot, key, s in zip(robots, keys, ok):
        c = counts.setdefault((robot, key), [0, 0])
        c[0] += 1
        c[1] += int(s)
    rows = []
    for (robot, key), (n, k) in sorted(counts.items(), key=lambda it: (it[0][0], ids[it[0][1]])):
        row = {"task": spec.name, "robot": robot, "point": ids[key]}
        row.update(dict(zip(point_vars, key)))
        row.update({"trials": n, "successes": k, "p_real": k / n})
        rows.append(row)
    out = pd.DataFrame(rows)
    lo, hi = wilson_interval(out["successes"], out["trials"], level)
    out["p_real_low"], out["p_real_high"] = lo, hi
    return out


def _point_values(row: pd.Series, point_vars: Sequence[str]) -> dict[str, Any]:
    return {v: row[v] for v in point_vars if _key_value(row[v]) is not None}


def predict_points(model, points: pd.DataFrame, point_vars: Sequence[str]) -> pd.DataFrame:
    """Add the model's view of each point: `<var>_interval` (state), p_model and `outside`.

    `outside` lists (';'-joined) the variables whose value lies outside the model's trained
    range: such a point is still computed, in the end interval, and flagged.
    """
    out = points.copy()
    states_col: dict[str, list] = {v: [] for v in point_vars}
    p_model, outside = [], []
    cache: dict[tuple, tuple[dict, list, float]] = {}
    for _, row in points.iterrows():
        values = _point_values(row, point_vars)
        key = tuple(sorted((k, _key_value(v)) for k, v in values.items()))
        if key not in cache:
            states, out_vars = model.to_states(values)
            cache[key] = (states, list(out_vars), float(model.p_goal(dict(states))))
        states, out_vars, p = cache[key]
        for v in point_vars:
            states_col[v].append(states.get(v))
        p_model.append(p)
        outside.append(";".join(out_vars))
    for v in point_vars:
        out[f"{v}_interval"] = states_col[v]
    out["p_model"] = p_model
    out["difference"] = out["p_model"] - out["p_real"]
    out["abs_difference"] = out["difference"].abs()
    out["outside"] = outside
    return out


def shared_points(points: pd.DataFrame, robot_a: str, robot_b: str) -> pd.DataFrame:
    """Points both robots ran: point, trials/successes/p_real of each (suffixes _a, _b)."""
    cols = ["point", "trials", "successes", "p_real"]
    a = points.loc[points["robot"] == robot_a, cols]
    b = points.loc[points["robot"] == robot_b, cols]
    return a.merge(b, on="point", suffixes=("_a", "_b")).sort_values("point", ignore_index=True)


def warnings_for(points: pd.DataFrame) -> list[str]:
    """Human-readable warnings: points outside the model's range, points with one trial."""
    out = []
    for _, r in points.iterrows():
        where = f"{r['task']} / {r['robot']} / {r['point']}"
        if r.get("outside"):
            out.append(f"{where}: value of {r['outside'].replace(';', ', ')} outside the model's trained range (computed in the end interval)")
        if r["trials"] == 1:
            out.append(
                f"{where}: a single trial; its success rate is 0 or 1 and its interval is wide "
                f"(Wilson {r['p_real_low']:.2f}-{r['p_real_high']:.2f}); the bootstrap cannot resample it"
            )
    return out


def summarize(
    points: pd.DataFrame,
    seed: int,
    resamples: int,
    level: float,
    reference: pd.DataFrame | None = None,
) -> dict[str, Any]:
    """The figures of one task: accuracy per robot, correspondence per robot pair, and (if
    `reference`, a per-point table with sim_trials / sim_successes) the model's accuracy
    against those simulated trials at the same points, and the simulation's against reality."""
    task = str(points["task"].iloc[0])
    robots = sorted(points["robot"].unique())
    res: dict[str, Any] = {"robots": {}, "correspondence": {}}
    for robot in robots:
        p = points[points["robot"] == robot]
        fig = bootstrap_agreement(
            stream_rng(seed, task, robot), p["p_model"].to_numpy(), (p["successes"], p["trials"]), resamples, level
        )
        entry = fig.as_dict()
        entry["outside_points"] = int((p["outside"] != "").sum())
        entry["single_trial_points"] = int((p["trials"] == 1).sum())
        res["robots"][robot] = entry
    for i, ra in enumerate(robots):
        for rb in robots[i + 1 :]:
            sp = shared_points(points, ra, rb)
            fig = bootstrap_agreement(
                stream_rng(seed, task, ra, rb),
                (sp["successes_a"], sp["trials_a"]),
                (sp["successes_b"], sp["trials_b"]),
                resamples,
                level,
            )
            res["correspondence"][f"{ra}-{rb}"] = fig.as_dict()
    if reference is not None and len(reference):
        ref = reference[reference["sim_trials"] > 0]
        model_fig = bootstrap_agreement(
            stream_rng(seed, task, "sim"), ref["p_model"].to_numpy(), (ref["sim_successes"], ref["sim_trials"]), resamples, level
        )
        res["model_vs_sim"] = model_fig.as_dict()
        res["sim_vs_real"] = {}
        merged = points.merge(ref[["point", "sim_successes", "sim_trials"]], on="point")
        for robot in robots:
            m = merged[merged["robot"] == robot]
            fig = bootstrap_agreement(
                stream_rng(seed, task, robot, "sim"),
                (m["sim_successes"], m["sim_trials"]),
                (m["successes"], m["trials"]),
                resamples,
                level,
            )
            res["sim_vs_real"][robot] = fig.as_dict()
    return res


def unique_points(points: pd.DataFrame, point_vars: Iterable[str]) -> pd.DataFrame:
    """One row per point id with its values, intervals, p_model and outside flag."""
    keep = ["point", *point_vars, *[f"{v}_interval" for v in point_vars], "p_model", "outside"]
    keep = [c for c in keep if c in points]
    return points[keep].drop_duplicates("point").sort_values("point", ignore_index=True)
