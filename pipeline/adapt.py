"""Adapt a simulation-learned model to one robot with that robot's real trials.

The simulation model is the prior; the structure stays as learned from simulation (the real
data only tests it, see `structure_tests`). Only the outcome's CPT, P(outcome | parents),
changes: the other CPTs describe how the experiment draws its settings and how containers
are shaped, not how the robot acts, and the real trials are run at chosen points, not drawn
from that distribution.

For every configuration c of the outcome's parents (flat, C order, the last parent varying
fastest):

1. **Recalibration** (carries to configurations without real trials): a logistic model

       logit P_recal(c) = a + b * logit P_sim(c) + sum_j w_j * f_j(c)

   with one term per parent variable j: f_j = its interval's midpoint (or an ordinal's index)
   scaled so the trained range spans [-1, 1]; a categorical parent gets one 0/1 term per
   category but the first. It is fitted by maximum likelihood on the robot's trials (a
   binomial per configuration) with an L2 penalty `l2/2 * |theta - theta_0|^2` towards the
   identity theta_0 = (a=0, b=1, w=0), so a large `l2` keeps the simulation's values.
   `l2 = None` ("off") is the identity itself: P_recal = P_sim. logit P_sim is taken from
   the simulation's counts with half a success added, (k + 0.5) / (n + 1), so a 0/300 cell
   and a 0/3 cell do not look alike.
2. **Dirichlet update** (where the robot has trials): P_adapt(c) = (ess * P_recal(c) + k_c)
   / (ess + n_c), with k_c successes in n_c real trials at c; `ess` is the prior's strength
   in trials per parent configuration.

`ess` and `l2` are chosen by cross-validation on the real trials given (and only those):
`l2` by leave-one-configuration-out (what the recalibration is for: configurations without
trials), scored by the binomial deviance of the held-out configurations' trials (a proper
score; `cv_loss: abs`, the mean |P - k/n| of the sim2real figure, is the alternative);
then `ess` by leave-one-trial-out with that recalibration, scored by the Brier score (the
recalibration is fitted once on all the given trials for this step). Each picks by the
one-standard-error rule: the strongest prior (the largest `l2`,
the largest `ess`) whose CV loss exceeds the best one's by at most one standard error of
the paired differences (per held-out configuration or trial); the grids
include "off" (the simulation's values), so adaptation that does not clearly help is not
chosen.
With fewer than `min_cv_points` configurations the defaults are used.

Pure logic: DataFrames and arrays in, a new CausalModel and a report out.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np
import pandas as pd

from pipeline.causal.citest import g_test
from pipeline.causal.parameters import CPT
from pipeline.errors import ModelError, QueryError, TableError
from pipeline.fixedorder import matvec, rmatvec, solve, weighted_gram

# Keys an adapted model's model.json carries (see CausalModel.adaptation).
ADAPTED_FROM = "adapted_from"


@dataclass(frozen=True)
class AdaptSettings:
    """How to adapt (the `adapt` section of params.yaml, see pipeline/cli/adapt.py)."""

    # Dirichlet prior strengths tried (trials per parent configuration); None = the
    # recalibrated simulation as is (infinite strength).
    ess_grid: tuple[float | None, ...] = (1.0, 3.0, 10.0, 30.0, 100.0, None)
    # L2 penalties of the recalibration tried; None = no recalibration (the identity).
    l2_grid: tuple[float | None, ...] = (0.3, 3.0, 30.0, None)
    # Used when the trials cover fewer than min_cv_points configurations.
    default_ess: float | None = 10.0
    default_l2: float | None = None
    min_cv_points: int = 3
    # A robot needs at least this many real trials.
    min_trials: int = 10
    # Significance level of the structure tests.
    alpha: float = 0.05
    # Loss of the leave-one-configuration-out choice of l2: deviance (the binomial
    # negative log-likelihood per trial) or abs (|P - k/n|).
    cv_loss: str = "deviance"


@dataclass(frozen=True)
class RealCounts:
    """A robot's real trials mapped onto the outcome's parent configurations."""

    # The rows used, in input order.
    trial_ids: tuple[str, ...]
    # Flat parent configuration of each row, and its success (outcome in X_goal).
    config: np.ndarray
    success: np.ndarray
    # Rows whose values lie outside the trained range: (trial_id, [variables]).
    outside: tuple[tuple[str, tuple[str, ...]], ...] = ()
    # Rows left out because a parent of the outcome is not recorded: (trial_id, [variables]).
    missing: tuple[tuple[str, tuple[str, ...]], ...] = ()

    def totals(self, q: int) -> tuple[np.ndarray, np.ndarray]:
        """(successes, trials) per configuration, length q."""
        n = np.bincount(self.config, minlength=q).astype(np.float64)
        k = np.bincount(self.config, weights=self.success.astype(np.float64), minlength=q)
        return k, n

    def subset(self, mask: np.ndarray) -> "RealCounts":
        """The rows where `mask` is True (outside/missing lists kept as they are)."""
        ids = tuple(t for t, m in zip(self.trial_ids, mask) if m)
        return dataclasses.replace(self, trial_ids=ids, config=self.config[mask], success=self.success[mask])


@dataclass(frozen=True)
class Prior:
    """What the simulation model says per outcome-parent configuration."""

    parents: tuple[str, ...]
    shape: tuple[int, ...]
    # P_sim(goal | c) as in the CPT, and the smoothed logit used as a feature.
    p_sim: np.ndarray
    logit_sim: np.ndarray
    # Simulated training rows per configuration (0: unsupported).
    support: np.ndarray
    # Features f_j(c), shape (q, d), and their names.
    features: np.ndarray
    feature_names: tuple[str, ...]

    @property
    def q(self) -> int:
        return int(self.p_sim.size)

    def design(self) -> np.ndarray:
        """(q, 2 + d): intercept, logit P_sim, the parent terms."""
        return np.column_stack([np.ones(self.q), self.logit_sim, self.features])


def _expit(x: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * x))


def prior_of(model) -> Prior:
    """The outcome CPT of `model` as a prior, with the recalibration's features."""
    c = model.cpt(model.outcome)
    parents, p_goal = model.outcome_cpt()
    shape = tuple(p_goal.shape)
    p = np.asarray(p_goal, np.float64).reshape(-1)
    support = np.asarray(c.support, np.float64).reshape(-1)
    k = p * support
    logit = np.log((k + 0.5) / (support - k + 0.5))
    cols: list[np.ndarray] = []
    names: list[str] = []
    grids = np.meshgrid(*[np.arange(s) for s in shape], indexing="ij") if shape else []
    for j, par in enumerate(parents):
        idx = grids[j].reshape(-1)
        r = shape[j]
        if par in model.intervals:
            iv = model.intervals[par]
            n_iv = len(iv.labels)
            # States past the intervals (a multi-action task's `na`: the action was not
            # attempted) are not on the variable's scale: their own 0/1 term, 0 on the scale.
            mids = np.array([iv.midpoint(i) if i < n_iv else np.nan for i in range(r)])
            lo, hi = iv.edges[0], iv.edges[-1]
            x = (2.0 * (mids[idx] - lo) / (hi - lo)) - 1.0
            off_scale = np.isnan(x)
            cols.append(np.where(off_scale, 0.0, x))
            names.append(par)
            states = model.states(par)
            for s in range(n_iv, r):
                cols.append((idx == s).astype(np.float64))
                names.append(f"{par}={states[s]}")
        elif model.spec.variable(par).kind == "ordinal":
            cols.append(2.0 * idx / max(r - 1, 1) - 1.0)
            names.append(par)
        else:
            states = model.states(par)
            for s in range(1, r):
                cols.append((idx == s).astype(np.float64))
                names.append(f"{par}={states[s]}")
    feats = np.column_stack(cols) if cols else np.zeros((p.size, 0))
    return Prior(tuple(parents), shape, p, logit, support, feats, tuple(names))


# --- the robot's trials ---------------------------------------------------------------------


def _rows_named(frame: pd.DataFrame, mask: np.ndarray, limit: int = 10) -> str:
    """`row N (trial_id)`, N counting from 1 over the rows of the input (column `_row`)."""
    ids = frame["trial_id"].astype(str).to_numpy()[mask]
    rows = frame["_row"].to_numpy()[mask]
    shown = [f"row {r + 1} ({t})" for r, t in zip(rows[:limit], ids[:limit])]
    more = f" and {len(rows) - limit} more" if len(rows) > limit else ""
    return ", ".join(shown) + more


def check_real_trials(model, trials: pd.DataFrame, robot: str, min_trials: int, where: str) -> pd.DataFrame:
    """The real rows of `trials`, refused (TableError naming rows) unless every one is of the
    model's task and of `robot`, and there are at least `min_trials` of them."""
    task = model.spec.name
    for col in ("trial_id", "task", "source", "robot", model.outcome):
        if col not in trials:
            raise TableError(f"{where}: no column {col!r}; is this a trials table or a real recording?")
    real = trials.assign(_row=np.arange(len(trials)))
    real = real[real["source"].astype(str) == "real"].reset_index(drop=True)
    bad_task = (real["task"].astype(str) != task).to_numpy()
    if bad_task.any():
        others = sorted(set(real["task"].astype(str)[bad_task]))
        raise TableError(f"{where}: {int(bad_task.sum())} real trial(s) of task {others}, but the model is of "
                         f"{task!r}: {_rows_named(real, bad_task)}")
    robots = real["robot"].astype(object).where(real["robot"].notna(), "").astype(str)
    bad_robot = (robots != robot).to_numpy()
    if bad_robot.any():
        others = sorted(set(robots[bad_robot]))
        raise TableError(f"{where}: {int(bad_robot.sum())} real trial(s) of robot(s) {others}, not of {robot!r}: "
                         f"{_rows_named(real, bad_robot)}; adapt one robot at a time (its ingested recording, "
                         f"recordings/real/{task}/{robot}.mcap, holds only its trials)")
    if len(real) < min_trials:
        raise TableError(f"{where}: {len(real)} real trial(s) of {robot!r} on {task}; adapting needs at least "
                         f"{min_trials} (params adapt.min_trials)")
    return real.drop(columns="_row")


def real_counts(model, real: pd.DataFrame) -> RealCounts:
    """Map real rows onto the outcome's parent configurations. Values outside the trained
    range go to the end interval (as everywhere in whyfail) and are listed; rows with a
    parent not recorded are left out and listed."""
    parents, p_goal = model.outcome_cpt()
    shape = p_goal.shape
    goal = set(model.spec.outcome.goal)
    ids, configs, succ, outside, missing = [], [], [], [], []
    for row in real.itertuples(index=False):
        r = row._asdict()
        tid = str(r["trial_id"])
        absent = tuple(p for p in parents if _is_missing(r.get(p)))
        if absent:
            missing.append((tid, absent))
            continue
        states, off = model.to_states({p: r[p] for p in parents})
        if off:
            outside.append((tid, tuple(off)))
        idx = tuple(model.states(p).index(states[p]) for p in parents)
        configs.append(int(np.ravel_multi_index(idx, shape)) if parents else 0)
        succ.append(bool(r[model.outcome]) in goal)
        ids.append(tid)
    return RealCounts(tuple(ids), np.asarray(configs, np.int64), np.asarray(succ, bool), tuple(outside), tuple(missing))


def _is_missing(v) -> bool:
    return v is None or v is pd.NA or (isinstance(v, float) and math.isnan(v))


# --- the recalibration and the Dirichlet update -----------------------------------------------


def fit_recalibration(design: np.ndarray, k: np.ndarray, n: np.ndarray, l2: float, iterations: int = 50,
                      start: np.ndarray | None = None) -> np.ndarray:
    """theta minimizing the binomial negative log-likelihood of (k, n) under
    logit p = design @ theta, plus l2/2 |theta - theta_0|^2 (theta_0: a=0, b=1, w=0).
    Newton's method with step halving from `start` (default theta_0); rows with n = 0 do
    not count. The objective is strictly convex, so the start changes only the speed. The
    products and the solve are `pipeline.fixedorder`'s (BLAS's kernels differ by CPU in the
    last bits)."""
    use = n > 0
    X, kk, nn = design[use], k[use], n[use]
    theta0 = np.zeros(design.shape[1])
    theta0[1] = 1.0
    theta = theta0.copy() if start is None else np.array(start, dtype=np.float64)
    eye = np.eye(X.shape[1])

    def objective(t: np.ndarray) -> float:
        eta = matvec(X, t)
        # n log(1 + e^eta) - k eta, computed stably
        return float(np.sum(nn * np.logaddexp(0.0, eta) - kk * eta) + 0.5 * l2 * np.sum((t - theta0) ** 2))

    f = objective(theta)
    for _ in range(iterations):
        p = _expit(matvec(X, theta))
        grad = rmatvec(X, nn * p - kk) + l2 * (theta - theta0)
        hess = weighted_gram(X, nn * p * (1 - p)) + l2 * eye
        step = solve(hess, grad)
        t = 1.0
        while True:
            cand = theta - t * step
            fc = objective(cand)
            if fc <= f + 1e-12 or t < 1e-6:
                break
            t *= 0.5
        done = abs(f - fc) < 1e-11 * max(1.0, abs(f)) or float(np.max(np.abs(t * step))) < 1e-9
        theta, f = cand, fc
        if done:
            break
    return theta


def recalibrated(prior: Prior, theta: np.ndarray | None) -> np.ndarray:
    """P_recal per configuration (theta None: the simulation's P as is)."""
    if theta is None:
        return prior.p_sim.copy()
    return _expit(matvec(prior.design(), theta))


def dirichlet(p_recal: np.ndarray, k: np.ndarray, n: np.ndarray, ess: float | None) -> np.ndarray:
    """(ess * p_recal + k) / (ess + n); ess None: p_recal (a prior of infinite strength)."""
    if ess is None:
        return p_recal.copy()
    with np.errstate(invalid="ignore", divide="ignore"):
        out = (ess * p_recal + k) / (ess + n)
    return np.where(ess + n > 0, out, p_recal)


def _theta(prior: Prior, k: np.ndarray, n: np.ndarray, l2: float | None) -> np.ndarray | None:
    return None if l2 is None else fit_recalibration(prior.design(), k, n, float(l2))


def select_settings(prior: Prior, counts: RealCounts, settings: AdaptSettings) -> dict[str, Any]:
    """Choose l2 then ess by cross-validation on `counts` alone (see the module docstring).
    Returns {ess, l2, chosen_by, cv: {l2: {value: error}, ess: {value: brier}}}."""
    k, n = counts.totals(prior.q)
    groups = np.nonzero(n > 0)[0]
    if groups.size < settings.min_cv_points:
        return {"ess": settings.default_ess, "l2": settings.default_l2, "chosen_by":
                f"default: {groups.size} configuration(s) with trials, cross-validation needs {settings.min_cv_points}",
                "cv": {}}
    # Strongest prior first: the one-standard-error rule picks the first whose CV error is
    # within one standard error of the best.
    l2s = sorted(settings.l2_grid, key=lambda v: math.inf if v is None else -v)
    design = prior.design()
    losses = []
    for l2 in l2s:
        errs = np.empty(groups.size)
        full = None if l2 is None else fit_recalibration(design, k, n, float(l2))
        for i, g in enumerate(groups):
            kk, nn = k.copy(), n.copy()
            kk[g] = nn[g] = 0.0
            theta = None if l2 is None else fit_recalibration(design, kk, nn, float(l2), start=full)
            p = prior.p_sim[g] if theta is None else float(_expit(matvec(design[g : g + 1], theta))[0])
            if settings.cv_loss == "deviance":
                pc = min(max(p, 1e-6), 1 - 1e-6)
                errs[i] = -(k[g] * math.log(pc) + (n[g] - k[g]) * math.log(1 - pc)) / n[g]
            else:
                errs[i] = abs(p - k[g] / n[g])
        losses.append(errs)
    best_l2, l2_err = _one_se(l2s, losses)
    p_recal = recalibrated(prior, _theta(prior, k, n, best_l2))
    # Leave one trial out: its configuration keeps the other trials.
    c = counts.config
    y = counts.success.astype(np.float64)
    esss = sorted(settings.ess_grid, key=lambda v: math.inf if v is None else -v)
    best_ess, ess_err = _one_se(esss, [(dirichlet(p_recal[c], k[c] - y, n[c] - 1.0, e) - y) ** 2 for e in esss])
    return {"ess": best_ess, "l2": best_l2, "chosen_by": "cross-validation on the real trials (one-standard-error rule)",
            "cv": {f"l2_leave_one_configuration_out_{settings.cv_loss}": l2_err, "ess_leave_one_trial_out_brier": ess_err}}


def _one_se(candidates: list, losses: list[np.ndarray]) -> tuple[Any, dict[str, float]]:
    """The first candidate (strongest prior first) whose mean loss exceeds the best mean by
    at most one standard error of the paired differences (candidate - best, per held-out
    unit); and every mean, by label."""
    means = [float(np.mean(x)) for x in losses]
    b = int(np.argmin(means))

    def within(i: int) -> bool:
        d = losses[i] - losses[b]
        se = float(np.std(d, ddof=1) / math.sqrt(d.size)) if d.size > 1 else 0.0
        return float(np.mean(d)) <= se + 1e-12

    pick = next(i for i in range(len(means)) if within(i))
    return candidates[pick], {_label(c): round(m, 6) for c, m in zip(candidates, means)}


def _label(v: float | None) -> str:
    return "off" if v is None else f"{v:g}"


@dataclass
class Adaptation:
    """The fitted adaptation of one robot: the outcome's new P(goal | c) and how it was made."""

    p_adapted: np.ndarray
    p_recal: np.ndarray
    theta: np.ndarray | None
    choice: dict[str, Any]
    counts: RealCounts
    prior: Prior


def fit_adaptation(prior: Prior, counts: RealCounts, settings: AdaptSettings,
                   fixed: tuple[float | None, float | None] | None = None) -> Adaptation:
    """Choose (ess, l2) by CV on `counts` (or use `fixed`), then fit on all of `counts`."""
    if fixed is None:
        choice = select_settings(prior, counts, settings)
    else:
        choice = {"ess": fixed[0], "l2": fixed[1], "chosen_by": "given", "cv": {}}
    k, n = counts.totals(prior.q)
    theta = _theta(prior, k, n, choice["l2"])
    p_recal = recalibrated(prior, theta)
    p = dirichlet(p_recal, k, n, choice["ess"])
    # A configuration neither simulated nor tried on the robot keeps the uniform column.
    p = np.where((prior.support == 0) & (n == 0), prior.p_sim, p)
    return Adaptation(p, p_recal, theta, choice, counts, prior)


def adapted_model(model, adaptation: Adaptation, info: dict[str, Any]):
    """A CausalModel like `model` with the adapted outcome CPT; support = simulated + real
    rows per configuration; `info` (adapted_from, robot, trial ids, ...) goes to model.json."""
    if getattr(model, "adaptation", None):
        raise ModelError(f"the model is already adapted (from {model.adaptation.get(ADAPTED_FROM)!r}, robot "
                         f"{model.adaptation.get('robot')!r}); adapt the simulation model instead")
    old = model.cpt(model.outcome)
    states = model.states(model.outcome)
    goal = [states.index(g) for g in model.goal_states]
    if len(states) != 2:
        raise ModelError(f"adapt needs a two-state outcome; {model.outcome} has {states}")
    p = adaptation.p_adapted.reshape(adaptation.prior.shape)
    table = np.empty_like(old.table)
    table[goal[0]] = p
    table[1 - goal[0]] = 1.0 - p
    _, n = adaptation.counts.totals(adaptation.prior.q)
    support = old.support + n.reshape(old.support.shape).astype(np.int64)
    cpts = dict(model.cpts)
    cpts[model.outcome] = CPT(old.node, old.parents, table, support)
    new = dataclasses.replace(model, cpts=cpts, adaptation=dict(info))
    new.__dict__.pop("bn", None)
    return new


def adaptation_report(adaptation: Adaptation, model) -> dict[str, Any]:
    """What was chosen and fitted, for model.json: settings, CV errors, coefficients, and per
    configuration with real trials its counts and probabilities."""
    pr = adaptation.prior
    k, n = adaptation.counts.totals(pr.q)
    rows = []
    for c in np.nonzero(n > 0)[0]:
        idx = np.unravel_index(int(c), pr.shape) if pr.shape else ()
        rows.append({
            "config": {p: model.states(p)[int(i)] for p, i in zip(pr.parents, idx)},
            "trials": int(n[c]), "successes": int(k[c]),
            "p_sim": round(float(pr.p_sim[c]), 6), "p_recalibrated": round(float(adaptation.p_recal[c]), 6),
            "p_adapted": round(float(adaptation.p_adapted[c]), 6),
        })
    names = ["intercept", "logit_p_sim", *pr.feature_names]
    theta = None if adaptation.theta is None else {a: round(float(b), 6) for a, b in zip(names, adaptation.theta)}
    ch = adaptation.choice
    return {
        "ess": ch["ess"], "l2": ch["l2"], "chosen_by": ch["chosen_by"], "cv": ch["cv"],
        "recalibration": theta, "configurations": rows,
    }


# --- the structure against the real data --------------------------------------------------------


def structure_tests(model, real: pd.DataFrame, alpha: float) -> tuple[list[dict[str, Any]], list[str]]:
    """G tests (the learner's `mi` test) on the real rows: for each parent P of the outcome,
    outcome independent of P given the other parents; for each other model variable V the
    real trials record, outcome independent of V given the parents. Strata without trials
    (and levels never seen) count no degrees of freedom. Returns (tests, warnings): a warning
    for an arc the real data does not support (p >= alpha) and for an absent arc it
    suggests (p < alpha). The structure is never changed."""
    out = model.outcome
    parents = model.parents(out)
    tests, warns = [], []
    for v in model.nodes:
        if v == out or v not in real or real[v].isna().all():
            continue
        given = [p for p in parents if p != v]
        cols = [out, v, *given]
        sub = real[cols].dropna()
        if sub.empty:
            continue
        st = [model.to_states(r._asdict())[0] for r in sub.itertuples(index=False)]
        frame = pd.DataFrame(st)
        res = _g_observed(frame, out, v, given)
        if res is None:
            continue
        present = v in parents
        entry = {"arc": f"{v} -> {out}", "in_model": present, "given": given, "trials": len(frame),
                 "statistic": round(res.statistic, 6), "dof": res.dof, "p_value": round(res.p_value, 6)}
        tests.append(entry)
        if present and res.p_value >= alpha:
            warns.append(f"the real trials do not show the arc {v} -> {out} (G = {res.statistic:.2f}, "
                         f"dof {res.dof}, p = {res.p_value:.3g} >= {alpha}); kept, as learned from simulation")
        elif not present and res.p_value < alpha:
            warns.append(f"the real trials contradict the absence of {v} -> {out} (G = {res.statistic:.2f}, "
                         f"dof {res.dof}, p = {res.p_value:.3g} < {alpha}); the structure is not changed")
    return tests, warns


def _g_observed(frame: pd.DataFrame, x: str, y: str, given: Sequence[str]):
    if frame[x].nunique() < 2 or frame[y].nunique() < 2:
        return None
    xs = {s: i for i, s in enumerate(sorted(frame[x].unique()))}
    ys = {s: i for i, s in enumerate(sorted(frame[y].unique()))}
    strata = frame[list(given)].astype(str).agg("|".join, axis=1) if given else pd.Series([""] * len(frame))
    zs = {s: i for i, s in enumerate(sorted(strata.unique()))}
    t = np.zeros((len(xs), len(ys), len(zs)))
    np.add.at(t, (frame[x].map(xs).to_numpy(), frame[y].map(ys).to_numpy(), strata.map(zs).to_numpy()), 1.0)
    res = g_test(t)
    # Degrees of freedom of the strata that vary: (levels of x seen - 1)(levels of y seen - 1).
    dof = 0
    for z in range(t.shape[2]):
        tz = t[:, :, z]
        dof += max(int((tz.sum(1) > 0).sum()) - 1, 0) * max(int((tz.sum(0) > 0).sum()) - 1, 0)
    if dof == 0:
        return None
    from scipy.special import chdtrc

    return type(res)(statistic=res.statistic, dof=dof, p_value=float(chdtrc(dof, res.statistic)))


# --- one call: adapt a model to a robot ---------------------------------------------------------


@dataclass
class AdaptResult:
    model: Any
    report: dict[str, Any]
    warnings: list[str] = field(default_factory=list)


def adapt(model, trials: pd.DataFrame, robot: str, settings: AdaptSettings, where: str,
          source: str = "") -> AdaptResult:
    """Adapt the simulation `model` to `robot` with the real rows of `trials` (refused if any
    is of another task or robot, or if there are fewer than settings.min_trials)."""
    if getattr(model, "adaptation", None):
        raise ModelError(f"the model is already adapted (from {model.adaptation.get(ADAPTED_FROM)!r}, robot "
                         f"{model.adaptation.get('robot')!r}); adapt the simulation model instead")
    real = check_real_trials(model, trials, robot, settings.min_trials, where)
    counts = real_counts(model, real)
    if len(counts.trial_ids) < settings.min_trials:
        raise TableError(f"{where}: {len(counts.trial_ids)} real trial(s) of {robot!r} record every parent of "
                         f"{model.outcome} ({len(counts.missing)} do not); adapting needs at least {settings.min_trials}")
    prior = prior_of(model)
    fit = fit_adaptation(prior, counts, settings)
    tests, warns = structure_tests(model, real, settings.alpha)
    if counts.outside:
        listed = ", ".join(f"{t} ({', '.join(v)})" for t, v in counts.outside[:20])
        more = f" and {len(counts.outside) - 20} more" if len(counts.outside) > 20 else ""
        warns.insert(0, f"{where}: {len(counts.outside)} real trial(s) with a value outside the trained range, "
                        f"used in the end interval: {listed}{more}")
    if counts.missing:
        listed = ", ".join(f"{t} ({', '.join(v)})" for t, v in counts.missing[:20])
        warns.insert(0, f"{where}: {len(counts.missing)} real trial(s) left out, a parent of {model.outcome} not recorded: {listed}")
    report = adaptation_report(fit, model)
    info = {
        ADAPTED_FROM: source,
        "robot": robot,
        "trial_ids": list(counts.trial_ids),
        "adaptation": {
            **report,
            "outside_trained_range": [{"trial_id": t, "variables": list(v)} for t, v in counts.outside],
            "left_out_missing": [{"trial_id": t, "variables": list(v)} for t, v in counts.missing],
            "structure_tests": tests,
            "warnings": warns,
        },
    }
    return AdaptResult(adapted_model(model, fit, info), report, warns)


def predict_with(model, adaptation: Adaptation, states: dict[str, str]) -> float:
    """P(goal | states) under `model` with the outcome's P(goal | c) replaced by the
    adaptation's (no copy of the model when every parent is in `states`)."""
    pr = adaptation.prior
    if all(p in states for p in pr.parents):
        idx = tuple(model.states(p).index(states[p]) for p in pr.parents)
        c = int(np.ravel_multi_index(idx, pr.shape)) if pr.parents else 0
        return float(adaptation.p_adapted[c])
    from pipeline.explain.query import p_model_at

    m = adapted_model(model, adaptation, {ADAPTED_FROM: "", "robot": ""})
    try:
        return p_model_at(m, states)[0]
    except QueryError:
        return math.nan
