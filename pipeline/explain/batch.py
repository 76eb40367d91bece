"""Explain every failed trial of a trials table (simulated and real)."""

from __future__ import annotations

import logging
import math
from typing import Any, Iterator, Mapping

import pandas as pd

from pipeline.errors import QueryError
from pipeline.explain.actions import action_model, failed_action, per_action, up_to_action
from pipeline.explain.records import FIELDS, explanation_record
from pipeline.explain.search import Explainer

log = logging.getLogger(__name__)

# Which records keep their search tree: every one; real trials and simulated trials whose
# trajectory was recorded (the ones the review stage can show); none.
TREE_MODES = ("all", "reviewable", "none")


def failed_trials(df: pd.DataFrame, outcome: str, goal: tuple[bool, ...]) -> pd.DataFrame:
    """The rows whose outcome is not in X_goal, in trial_id order."""
    failed = df[~df[outcome].astype(bool).isin(list(goal))]
    return failed.sort_values("trial_id", kind="stable").reset_index(drop=True)


def _value(x: Any) -> Any:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return None
    if hasattr(x, "item"):
        return x.item()
    return x


def unexplained_record(spec, meta: Mapping[str, Any], values: Mapping[str, Any], reason: str) -> dict[str, Any]:
    """A record for a failure that cannot be searched (e.g. a value the outcome needs is missing)."""
    rec = {k: None for k in FIELDS}
    rec.update(
        trial_id=meta.get("trial_id"), task=spec.name, source=meta.get("source"), robot=meta.get("robot"),
        values=dict(values), intervals={}, outside_range=[], found=False, changed=[], sentence=reason,
        other_solutions=[], nodes_expanded=0, search_ms=0.0, tree=[],
    )
    return rec


def failure_columns(model, failed: pd.DataFrame) -> list[str]:
    """The columns of a failed-trials frame that explain_failures reads."""
    names = [v.name for v in model.spec.model_variables if v.name in model.nodes]
    wanted = ["trial_id", "source", "robot", "has_trajectory", *names]
    return [c for c in dict.fromkeys(wanted) if c in failed.columns]


def explain_failures(explainer: Explainer, failed: pd.DataFrame, trees: str = "reviewable") -> Iterator[dict[str, Any]]:
    """One explanation record per row of `failed` (trials-table columns), in row order.

    Failures with the same states share one search (Explainer.search_cached); each record
    still gets its own trial fields, values and outside-range flags.
    """
    if trees not in TREE_MODES:
        raise ValueError(f"trees must be one of {TREE_MODES}, got {trees!r}")
    m = explainer.model
    spec = m.spec
    names = [v.name for v in spec.model_variables if v.name in m.nodes]
    across = per_action(m)
    views: dict = {}
    needed: dict = {}  # per explainer: the outcome parents a failure must give

    def for_row(values: dict) -> tuple[Explainer, dict]:
        # A multi-action task with action outcome nodes: the failed action's own outcome
        # (pipeline/explain/actions.py), over that action's variables and the earlier ones.
        j = failed_action(spec, values) if across else None
        if j is None:
            return explainer, values
        ex = views.get(j)
        if ex is None:
            ex = Explainer(action_model(m, j), explainer.settings, cache=explainer.cache, remember=explainer.remember)
            views[j] = ex
        return ex, up_to_action(spec, values, j, ex.model.outcome)

    # Every column's states at once (CausalModel.column_states, vectorized for intervals);
    # a row with a value it cannot bin goes through to_states, which names the problem.
    # The rows are read column by column (Series.tolist: the Python values to_dict gives).
    cols = {c: [_value(x) for x in failed[c].tolist()] for c in failure_columns(m, failed)}
    binned = {n: m.column_states(n, cols[n]) for n in names if n in cols}
    nothing = [None] * len(failed)
    meta_cols = [(k, cols.get(k, nothing)) for k in ("trial_id", "source", "robot")]
    value_cols = [(n, cols[n]) for n in names if n in cols]
    trajectory = cols.get("has_trajectory", nothing)

    for r in range(len(failed)):
        meta = {k: c[r] for k, c in meta_cols}
        values = {n: c[r] for n, c in value_cols}
        values = {n: v for n, v in values.items() if v is not None}
        ex, values = for_row(values)
        known = None
        if ex is explainer:
            cells = [binned[n][r] for n in values]
            if all(c is not None for c in cells):
                known = (
                    {n: c[0] for n, c in zip(values, cells)},
                    [n for n, c in zip(values, cells) if c[1]],
                )
        # A variable of an action that was not attempted has no value by design: it is inferred.
        required = needed.get(ex)
        if required is None:
            required = needed[ex] = [p for p in ex.model.parents(ex.model.outcome) if spec.absent_when(p) is None]
        missing = [n for n in required if n not in values]
        if missing:
            log.warning("trial %s: no value for %s; not explained", meta["trial_id"], ", ".join(missing))
            yield unexplained_record(
                spec, meta, values,
                f"Not explained: the trial has no value for {', '.join(missing)} "
                f"(the outcome depends on {', '.join(required)}).",
            )
            continue
        keep = trees == "all" or (
            trees == "reviewable" and (meta["source"] == "real" or bool(trajectory[r]))
        )
        try:
            yield explanation_record(ex, values, with_tree=keep, states=known, **meta)
        except QueryError as e:
            log.warning("trial %s: %s; not explained", meta["trial_id"], e)
            yield unexplained_record(spec, meta, values, f"Not explained: {e}.")
