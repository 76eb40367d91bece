"""sim2real accuracy: how well the simulation-learned model predicts the real robot.

Paper section V-B. Real trials are grouped by evaluation point (trials whose point
variables have identical values); at each point P_real = successes / trials and P_model is
the model's P(outcome in X_goal) given the intervals of the values the point specifies (the
other variables marginalized). Then

    sim2real accuracy = 1 - mean over points |P_model - P_real|
    correspondence(A, B) = 1 - mean over the points both robots ran |P_A - P_B|

Each figure gets a seeded bootstrap interval that resamples trials within each point (with
replacement): for a point with k successes in n trials that is a draw of Binomial(n, k / n),
done for every point and every resample at once; the interval is the figure plus or minus
z times the spread of the resampled figures (see `bootstrap_agreement` for why not
percentiles).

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

from pipeline.errors import QueryError, TableError
from pipeline.explain.query import p_model_at
from pipeline.sim2real_actions import ACTION, SUCCESS
from pipeline.tasks import TaskSpec

log = logging.getLogger(__name__)

# The definitions (module docstring), short, for the metrics file (`dvc metrics show`
# prints every string in full).
DEFINITIONS = {
    "sim2real_accuracy": "1 - mean over points |P_model - P_real|",
    "correspondence": "1 - mean over shared points |P_A - P_B|",
    "interval": "bootstrap of trials within points: value +- z sd",
}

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
    """Agreement of `a` and `b` with a seeded bootstrap interval.

    `b` is observed counts (successes, trials) per point; `a` is either fixed probabilities
    (the model's, for sim2real accuracy) or counts too (another robot, for correspondence),
    in which case both sides are resampled independently. Trials are resampled with
    replacement within each point; the interval is value ± z * sd of the resampled figures
    (clipped to [0, 1]). It covers the figure's expected value for the same experiment (same
    points, same trials per point); read the noise ceiling for what a perfect model scores.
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
    from scipy.stats import norm

    rates_b = _resample_rates(rng, kb, nb, resamples)
    rates_a = _resample_rates(rng, ka, na, resamples) if ka is not None else p_a[None, :]
    boots = 1.0 - np.mean(np.abs(rates_a - rates_b), axis=1)
    # Normal interval from the bootstrap spread. Percentiles would not do: resampling adds
    # binomial noise to |P_a - P_b| a second time, so the resampled figures sit below the
    # observed one (often the whole percentile interval does, at 5 trials a point).
    half = float(norm.ppf(0.5 + level / 2.0)) * float(np.std(boots, ddof=1))
    low, high = max(0.0, value - half), min(1.0, value + half)
    return Figure(value, low, high, int(p_b.size), trials)


def noise_ceiling(p_model: Sequence[float], trials: Sequence[int]) -> float:
    """The sim2real accuracy a perfect model would be expected to score at these points:
    1 - mean_i E|P_i - K_i / n_i| with K_i ~ Binomial(n_i, P_i), P_i = the model's value.

    With few trials per point the observed rate is noisy, so even an exact model loses
    accuracy (P = 0.5 at 5 trials: E|0.5 - K/5| = 0.1875); read the figure against this.
    """
    from scipy.stats import binom

    p = np.asarray(p_model, float)
    n = np.asarray(trials, np.int64)
    if p.size == 0:
        return math.nan
    losses = []
    for pi, ni in zip(p, n):
        k = np.arange(ni + 1)
        losses.append(float(np.sum(binom.pmf(k, ni, pi) * np.abs(pi - k / ni))))
    return float(1.0 - np.mean(losses))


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


def point_keys(trials: pd.DataFrame, point_vars: Sequence[str]) -> list[tuple]:
    """The point key (values of `point_vars`, None where missing) of every row."""
    frame = trials[list(point_vars)].astype(object)
    return [tuple(_key_value(v) for v in row) for row in frame.itertuples(index=False)]


def point_ids(keys: Iterable[tuple]) -> dict[tuple, str]:
    """Ids p01, p02, ... of the distinct keys, in sorted key order."""
    return {k: f"p{i + 1:02d}" for i, k in enumerate(sorted(set(keys), key=_sort_key))}


def point_settings(trials: pd.DataFrame, spec: TaskSpec, point_vars: Sequence[str]) -> dict[str, dict[str, Any]]:
    """Per point id, the variables' values every real trial at the point recorded alike.

    These are what a re-simulation at the point can set: sampled variables directly (the
    point's own values, and others such as a constant knob), measured ones through the scene
    knob they derive from (see `measured_knobs`).
    Variables left out are drawn from the task's sampling.
    """
    real = trials[trials["source"] == "real"]
    keys = point_keys(real, point_vars)
    ids = point_ids(keys)
    by_point: dict[str, list[int]] = {}
    for row, key in enumerate(keys):
        by_point.setdefault(ids[key], []).append(row)
    out: dict[str, dict[str, Any]] = {}
    for pid, rows in sorted(by_point.items()):
        settings: dict[str, Any] = {}
        for v in spec.variables:
            if v.name not in real:
                continue
            vals = {_key_value(x) for x in real[v.name].astype(object).iloc[rows]}
            if len(vals) == 1 and None not in vals:
                val = real[v.name].iloc[rows[0]]
                settings[v.name] = float(val) if v.is_continuous else str(val)
        out[pid] = settings
    return out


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
    keys = point_keys(real, point_vars)
    # Scored rows of a sequence task (pipeline/sim2real_actions.py) carry the success of
    # the action they score; else the task's outcome.
    ok = real[SUCCESS].to_numpy(bool) if SUCCESS in real else success_of(real[spec.outcome.name], spec)
    ids = point_ids(keys)
    counts: dict[tuple[str, tuple], list[int]] = {}
    for robot, key, s in zip(robots, keys, ok):
        c = counts.setdefault((robot, key), [0, 0])
        c[0] += 1
        c[1] += int(s)
    rows = []
    for (robot, key), (n, k) in sorted(counts.items(), key=lambda it: (it[0][0], ids[it[0][1]])):
        row = {"task": spec.name, "robot": robot, "point": ids[key]}
        row.update(dict(zip(point_vars, key)))
        if ACTION in real:
            row[ACTION] = _action_of_key(spec, point_vars, key)
        row.update({"trials": n, "successes": k, "p_real": k / n})
        rows.append(row)
    out = pd.DataFrame(rows)
    lo, hi = wilson_interval(out["successes"], out["trials"], level)
    out["p_real_low"], out["p_real_high"] = lo, hi
    return out


def _action_of_key(spec: TaskSpec, point_vars: Sequence[str], key: tuple) -> int:
    """The action a scored point is about: the latest action among its given values."""
    acts = [spec.variable(v).action or 0 for v, x in zip(point_vars, key) if x is not None]
    return max(acts) if acts else 0


def _point_values(row: pd.Series, point_vars: Sequence[str]) -> dict[str, Any]:
    return {v: row[v] for v in point_vars if _key_value(row[v]) is not None}


def predict_points(model, points: pd.DataFrame, point_vars: Sequence[str], rate=None) -> pd.DataFrame:
    """Add the model's view of each point: `<var>_interval` (state), p_model, `outside` and
    `query` ("evidence", or "do" when the point's states have probability 0, see p_model_at).
    `rate(point_row, states) -> (p, how)` replaces p_model_at (a sequence task's action).

    `outside` lists (';'-joined) the variables whose value lies outside the model's trained
    range: such a point is still computed, in the end interval, and flagged.
    """
    out = points.copy()
    states_col: dict[str, list] = {v: [] for v in point_vars}
    p_model, outside, query, beyond = [], [], [], []
    cache: dict[tuple, tuple[dict, list, float, str]] = {}
    for _, row in points.iterrows():
        values = _point_values(row, point_vars)
        key = tuple(sorted((k, _key_value(v)) for k, v in values.items())) + ((row.get(ACTION),) if rate else ())
        if key not in cache:
            states, out_vars = model.to_states(values)
            cache[key] = (states, list(out_vars), *(rate(row, states) if rate else p_model_at(model, states)))
        states, out_vars, p, how = cache[key]
        query.append(how)
        beyond.append(", ".join(_beyond(model, v, values[v]) for v in out_vars))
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
    out["query"] = query
    out["outside_by"] = beyond
    return out


def _beyond(model, var: str, value: float) -> str:
    """How far `value` lies outside the trained range of `var`, in the printed unit."""
    iv = model.intervals[var]
    factor, unit = display_factor(model, var)
    gap = max(iv.edges[0] - float(value), float(value) - iv.edges[-1], 0.0)
    return f"{var} {gap * factor:.2g} {unit}"


def shared_points(points: pd.DataFrame, robot_a: str, robot_b: str) -> pd.DataFrame:
    """Points both robots ran: point, trials/successes/p_real of each (suffixes _a, _b)."""
    cols = ["point", "trials", "successes", "p_real"]
    a = points.loc[points["robot"] == robot_a, cols]
    b = points.loc[points["robot"] == robot_b, cols]
    return a.merge(b, on="point", suffixes=("_a", "_b")).sort_values("point", ignore_index=True)


def warnings_for(points: pd.DataFrame) -> list[str]:
    """Human-readable warnings: points outside the model's range (one line per robot),
    points with a single trial (one line each)."""
    out = []
    for (task, robot), g in points.groupby(["task", "robot"], sort=True):
        off = g[g["outside"] != ""]
        if len(off):
            listed = ", ".join(f"{r.point} ({r.outside.replace(';', ', ')})" for r in off.itertuples())
            out.append(f"{task} / {robot}: {len(off)} point(s) with a value outside the model's trained range, "
                       f"computed in the end interval and flagged: {listed}")
        for r in g[g["trials"] == 1].itertuples():
            out.append(
                f"{task} / {robot} / {r.point}: a single trial; its success rate is 0 or 1 and its interval is "
                f"wide (Wilson {r.p_real_low:.2f}-{r.p_real_high:.2f}); the bootstrap cannot resample it"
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
    res: dict[str, Any] = {"accuracy": {}, "correspondence": {}}
    for robot in robots:
        p = points[points["robot"] == robot]
        fig = bootstrap_agreement(
            stream_rng(seed, task, robot), p["p_model"].to_numpy(), (p["successes"], p["trials"]), resamples, level
        )
        entry = fig.as_dict()
        entry["noise_ceiling"] = round(noise_ceiling(p["p_model"], p["trials"]), 6)
        entry["outside_points"] = int((p["outside"] != "").sum())
        entry["single_trial_points"] = int((p["trials"] == 1).sum())
        res["accuracy"][robot] = entry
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
    keep = ["point", ACTION, *point_vars, *[f"{v}_interval" for v in point_vars], "p_model", "outside", "query"]
    keep = [c for c in keep if c in points]
    return points[keep].drop_duplicates("point").sort_values("point", ignore_index=True)


# --- what the figures show -------------------------------------------------------------------


def display_factor(model, var: str) -> tuple[float, str]:
    """(factor, unit) turning a continuous variable's SI values into the printed unit (cm)."""
    iv = model.intervals[var]
    unit = iv.printed_unit
    return (100.0 if unit == "cm" and iv.unit == "m" else 1.0), unit


def axis_label(model, var: str) -> str:
    """`<name> (cm)` for a continuous variable, the name alone otherwise."""
    if var in model.intervals:
        return f"{var} ({display_factor(model, var)[1]})"
    return var


def state_title(model, var: str, state: str) -> str:
    """A state as a panel title: `<name> z2: (1.8, 3.2] cm`, or `<name> = Bowl`."""
    if var not in model.intervals or state not in model.intervals[var].labels:  # a category, or na
        return f"{var} = {state}"
    iv = model.intervals[var]
    i = iv.labels.index(state)
    factor, unit = display_factor(model, var)
    lo, hi = iv.bounds(i)
    opening = "[" if i == 0 else "("
    return f"{var} {state}: {opening}{lo * factor:.1f}, {hi * factor:.1f}] {unit}"


def cpt_grid(model, x_var: str, y_var: str, evidence: dict[str, str]) -> np.ndarray:
    """P(goal | x interval i, y interval j, evidence) as grid[j, i]; NaN where the model has
    no data behind the cell (an unsupported configuration of the outcome's parents)."""
    # The axes' intervals only (a not-attempted action's na state has no cell on an axis).
    xs, ys = (list(model.intervals[v].labels) if v in model.intervals else model.states(v) for v in (x_var, y_var))
    parents = set(model.parents(model.outcome))
    grid = np.empty((len(ys), len(xs)))
    for j, ys_ in enumerate(ys):
        for i, xs_ in enumerate(xs):
            ev = {**evidence, x_var: xs_, y_var: ys_}
            if not model.supported(None, {v: s for v, s in ev.items() if v in parents}):
                grid[j, i] = math.nan
                continue
            try:
                grid[j, i] = model.p_goal(ev)
            except QueryError:  # evidence of probability 0 under the model
                grid[j, i] = math.nan
    return grid


def cpt_panel_variables(model, axes: Sequence[str], panels: Sequence[str] | None = None) -> list[str]:
    """The variables that get one panel per state: the given ones, or the outcome's parents
    other than the two axes (at most two: further parents are marginalized)."""
    if panels is not None:
        return list(panels)
    rest = [p for p in model.parents(model.outcome) if p not in axes]
    if len(rest) > 2:
        log.warning("CPT figure: %d further parents of %s; panels for %s, %s marginalized",
                    len(rest), model.outcome, rest[:2], rest[2:])
    return rest[:2]


def cpt_panels(model, axes: Sequence[str], panel_vars: Sequence[str]) -> list[tuple[str, np.ndarray]]:
    """(title, grid) for every combination of the panel variables' states (first varies slowest)."""
    x_var, y_var = axes
    combos: list[dict[str, str]] = [{}]
    for v in panel_vars:
        combos = [{**c, v: s} for c in combos for s in model.states(v)]
    out = []
    for ev in combos:
        title = "\n".join(state_title(model, v, s) for v, s in ev.items()) or f"P({model.outcome})"
        out.append((title, cpt_grid(model, x_var, y_var, ev)))
    return out


def point_panels(points: pd.DataFrame, point_vars: Sequence[str], axes: Sequence[str]) -> list[pd.DataFrame]:
    """The points of one robot split by the values of the point variables other than the axes
    (e.g. one panel per drop height, or per container), in point order."""
    others = [v for v in point_vars if v not in axes]
    if ACTION in points:  # a sequence task: one panel per action (and further values)
        others = [ACTION, *others]
    if not others:
        return [points]
    keys = points[others].astype(object).apply(lambda r: tuple(_key_value(v) for v in r), axis=1)
    order = sorted(set(keys), key=_sort_key)
    return [points[keys == k] for k in order]


def panel_title(model, panel: pd.DataFrame, point_vars: Sequence[str], axes: Sequence[str]) -> str:
    """`<name> = 2.0 cm (z2)` / `<name> = Bowl, <name> = 14.2 cm (s3), ...`."""
    parts = []
    first = panel.iloc[0]
    for v in point_vars:
        if v in axes or _key_value(first[v]) is None:
            continue
        if v in model.intervals:
            factor, unit = display_factor(model, v)
            parts.append(f"{v} = {float(first[v]) * factor:.1f} {unit} ({first[f'{v}_interval']})")
        else:
            parts.append(f"{v} = {first[v]}")
    return ", ".join(parts) or "all points"


# --- the simulated reference at the same points ------------------------------------------------

REFERENCE_COLUMNS = ["point", "sim_trials", "sim_successes", "sim_discarded", "p_sim"]


def _point_interval_states(point: pd.Series, point_vars: Sequence[str]) -> dict[str, str]:
    return {v: point[f"{v}_interval"] for v in point_vars if _key_value(point[v]) is not None}


def simulate_points(
    run_trial,
    model,
    spec: TaskSpec,
    points: pd.DataFrame,
    point_vars: Sequence[str],
    settings: dict[str, dict[str, Any]],
    trials_per_point: int,
    seed: int,
    scene_module=None,
    score=None,
) -> pd.DataFrame:
    """Fresh simulated trials at each point (never seen by the model): P_sim per point.

    `run_trial(values, rng) -> (all values, outcome)` runs one trial. Trial i of a point sets
    the point's sampled `settings` (and, given the task's `scene_module`, the knobs of its
    measured ones) and draws every other sampled variable from the task's sampling with a
    generator seeded by (seed, task, the point's settings, i), so results do not depend on
    point order. A trial whose measured point variables (e.g. a container's size)
    fall in other intervals than the point's is discarded and counted.
    `score(point, values, outcome) -> bool | None` decides a trial's success (default: the
    task's outcome in X_goal); None discards it (a sequence task's action not attempted).
    """
    from pipeline.tasks import sample_values

    sampled = {v.name for v in spec.sampled_variables}
    rows = []
    for _, point in points.iterrows():
        pid = point["point"]
        fixed = settings.get(pid, {})
        want = _point_interval_states(point, point_vars)
        key = repr(sorted((k, _key_value(v)) for k, v in fixed.items()))
        n = k = dropped = 0
        for i in range(trials_per_point):
            rng = stream_rng(seed, spec.name, key, str(i))
            values = sample_values(spec, rng)
            values.update({name: v for name, v in fixed.items() if name in sampled})
            if scene_module is not None:
                values.update(measured_knobs(spec, scene_module, fixed))
            out_values, outcome = run_trial(values, rng)
            ok = score(point, out_values, outcome) if score else outcome in spec.outcome.goal
            got, _ = model.to_states({v: out_values[v] for v in want if out_values.get(v) is not None})
            if ok is None or any(got.get(v, want[v]) != s for v, s in want.items()):
                dropped += 1
                continue
            n += 1
            k += int(ok)
        rows.append({"point": pid, "sim_trials": n, "sim_successes": k, "sim_discarded": dropped,
                     "p_sim": k / n if n else math.nan})
    return pd.DataFrame(rows, columns=REFERENCE_COLUMNS)


def measured_knobs(spec: TaskSpec, scene_module, fixed: dict[str, Any]) -> dict[str, float]:
    """Sampled knobs that reproduce the measured values in `fixed`, through the inverses the
    scene module provides (the spec's `knob`s, as the closed loop uses them). A knob already
    in `fixed` is left alone; the first measured variable listed wins when two derive from
    one knob."""
    out: dict[str, float] = {}
    for name, (knob, selector, inverse) in spec.measured_knobs.items():
        if name in fixed and knob not in fixed and knob not in out and selector in fixed and knob in spec.variable_names:
            out[knob] = float(getattr(scene_module, inverse)(fixed[selector], float(fixed[name])))
    return out


def table_states(model, trials: pd.DataFrame, var: str) -> np.ndarray:
    """The model state (interval label or category) of every row's value of `var`."""
    if var in model.intervals:
        iv = model.intervals[var]
        vals = trials[var].to_numpy(np.float64, na_value=np.nan)
        idx, _ = iv.codes(np.nan_to_num(vals, nan=iv.edges[0]))
        labels = np.asarray(iv.labels, dtype=object)[idx]
        labels[np.isnan(vals)] = None
        return labels
    return np.array([None if pd.isna(x) else str(x) for x in trials[var]], dtype=object)


def table_reference(model, trials: pd.DataFrame, spec: TaskSpec, points: pd.DataFrame, point_vars: Sequence[str]) -> pd.DataFrame:
    """P_sim per point from the table's simulated trials whose states equal the point's.

    These are the trials the model was learned from (unless the table was split), so this is
    an in-sample check of the model's arithmetic, not a held-out figure.
    """
    sim = trials[trials["source"] == "sim"]
    ok = sim[SUCCESS].to_numpy(bool) if SUCCESS in sim else success_of(sim[spec.outcome.name], spec)
    states = {v: table_states(model, sim, v) for v in point_vars if v in sim}
    rows = []
    for _, point in points.iterrows():
        want = _point_interval_states(point, point_vars)
        mask = np.ones(len(sim), bool)
        if ACTION in sim:  # a sequence task: the rows scoring the point's action
            mask &= sim[ACTION].to_numpy() == point[ACTION]
        for v, s in want.items():
            mask &= states[v] == s
        n, k = int(mask.sum()), int(ok[mask].sum())
        rows.append({"point": point["point"], "sim_trials": n, "sim_successes": k, "sim_discarded": 0,
                     "p_sim": k / n if n else math.nan})
    return pd.DataFrame(rows, columns=REFERENCE_COLUMNS)


# --- one task, end to end ---------------------------------------------------------------------


@dataclass
class TaskResult:
    """Everything sim2real computes for one task."""

    task: str
    point_vars: list[str]
    # One row per (robot, point): values, intervals, counts, P_real, P_model, difference, flags.
    points: pd.DataFrame
    # One row per point: the simulated reference (None if not asked for).
    reference: pd.DataFrame | None
    # The figures (accuracy per robot, correspondence, model_vs_sim, sim_vs_real).
    summary: dict[str, Any]
    warnings: list[str]


def notes_for(points: pd.DataFrame) -> list[str]:
    """The per-point `note` column: outside the model's range, a single trial."""
    notes = []
    for _, r in points.iterrows():
        parts = []
        if r["outside"]:
            parts.append(f"outside trained range: {r['outside'].replace(';', ', ')}"
                         + (f" (by {r['outside_by']})" if r.get("outside_by") else ""))
        if r["trials"] == 1:
            parts.append("single trial: wide interval")
        if r.get("query") == "do":
            parts.append("states have probability 0 under the model: P_model from do()")
        notes.append("; ".join(parts))
    return notes


def evaluate_task(
    model,
    trials: pd.DataFrame,
    point_vars: Sequence[str],
    seed: int = 0,
    resamples: int = 2000,
    level: float = 0.95,
    reference: str = "none",
    run_trial=None,
    sim_trials_per_point: int = 40,
    scene_module=None,
) -> TaskResult:
    """sim2real for one task: points, the model's predictions, the figures, the warnings.

    `reference` is "resimulate" (fresh trials through `run_trial` at each point), "table"
    (the table's own simulated trials in the point's intervals) or "none".
    """
    from pipeline import sim2real_actions as seq

    spec = model.spec
    unknown = [v for v in point_vars if v not in spec.model_nodes]
    if unknown:
        raise TableError(f"point variables {unknown} are not nodes of the {spec.name!r} model ({', '.join(spec.model_nodes)})")
    rate = score = None
    if seq.sequence_task(model):
        # Points follow the actions (pipeline/sim2real_actions.py): one scored row per
        # attempted action, every planned offset kept, P of the action's own outcome.
        point_vars = seq.with_planned(spec, model.nodes, point_vars)
        trials = seq.scored_rows(trials, spec, point_vars)
        views: dict = {}

        def rate(row, states):
            return seq.action_rate(model, views, int(row[ACTION]), states)

        def score(point, values, outcome):
            return seq.simulated_score(spec, int(point[ACTION]), values, outcome)
    points = evaluation_points(trials, spec, point_vars, level)
    points = predict_points(model, points, point_vars, rate)
    points["note"] = notes_for(points)
    uniq = unique_points(points, point_vars)
    ref = None
    if reference == "resimulate":
        if run_trial is None:
            raise ValueError("evaluate_task: reference='resimulate' needs run_trial")
        settings = point_settings(trials, spec, point_vars)
        ref = simulate_points(run_trial, model, spec, uniq, point_vars, settings, sim_trials_per_point, seed, scene_module,
                              score)
    elif reference == "table":
        ref = table_reference(model, trials, spec, uniq, point_vars)
    elif reference != "none":
        raise ValueError(f"evaluate_task: unknown reference {reference!r}")
    if ref is not None:
        ref = uniq.merge(ref, on="point")
    summary = summarize(points, seed, resamples, level, ref)
    if ref is not None:
        summary["reference"] = reference
        points = points.merge(ref[REFERENCE_COLUMNS], on="point", how="left")
    warns = warnings_for(points)
    if ref is not None:
        empty = ref[ref["sim_trials"] == 0]["point"].tolist()
        if empty:
            warns.append(f"{spec.name}: no simulated reference trial fell in the intervals of {len(empty)} point(s), "
                         f"left out of model_vs_sim: {', '.join(empty)}")
    return TaskResult(spec.name, list(point_vars), points, ref, summary, warns)


def points_csv_frame(result: TaskResult) -> pd.DataFrame:
    """The per-point table as written to sim2real_<task>.csv (column order fixed)."""
    pv = result.point_vars
    cols = ["task", "robot", "point", *([ACTION] if ACTION in result.points else []), *pv,
            *[f"{v}_interval" for v in pv], "trials", "successes",
            "p_real", "p_real_low", "p_real_high", "p_model", "difference", "abs_difference",
            "outside", "outside_by", "query", "note"]
    if result.reference is not None:
        cols += ["sim_trials", "sim_successes", "sim_discarded", "p_sim"]
    return result.points[cols]
