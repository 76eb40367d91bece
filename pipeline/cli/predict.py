"""`whyfail predict models/<task> NAME=VALUE ... [--history NAME=VALUE ...] [--json]`:
P(success) of the planned action before acting and, if it is not above epsilon, the closest
correction as concrete values to execute (pipeline.advise.Advisor). Reads the `advise`
params (also read by `whyfail serve` and the prevent stage)."""

from __future__ import annotations

import argparse
from typing import Any

from pipeline.cli import lazy_models
from pipeline.errors import QueryError

HELP = "P(success) of a planned action and, below epsilon, the corrected plan as values to execute"

__all__ = ["HELP", "Params", "add_arguments", "run", "make_advisor", "format_advice"]


def _default_priority() -> dict[str, list[str]]:
    from pipeline.cli.explain import Params as ExplainParams

    return dict(ExplainParams().priority)


def _models() -> dict[str, type]:
    """The params models of `whyfail predict`, built on first use: `whyfail predict --help`
    imports no pydantic (the module `__getattr__` below)."""
    from pydantic import Field
    from pipeline.params import StrictModel

    class Params(StrictModel):
        """The `advise` section of params.yaml: the Advisor's settings."""

        # A plan is executed as it is when P(outcome in X_goal | plan, history) > epsilon.
        # Defaults: the best of benchmarks/advise_sweep.py (README, Results).
        epsilon: float = Field(0.95, gt=0, lt=1)
        # A correction's outcome-parent configuration needs at least this many training rows.
        min_support: int = Field(20, ge=0)
        # A corrected value lies at least margin * (interval width) inside the solution's
        # interval (0.5: the midpoint).
        margin: float = Field(0.5, gt=0, le=0.5)
        # Search limits, as explain's.
        max_changes: int = Field(8, ge=1)
        max_nodes: int = Field(20000, ge=1)
        # Variables tried first, per task (as explain's priority).
        priority: dict[str, list[str]] = Field(default_factory=_default_priority)

    return {"Params": Params}


__getattr__ = lazy_models(__name__, _models, "Params")


def make_advisor(model: Any, params: Params):
    """An Advisor for a model folder (or loaded model) with these settings."""
    from pipeline.advise import Advisor
    from pipeline.causal.model import CausalModel
    from pipeline.cli.explain import model_dir, search_settings

    if not isinstance(model, CausalModel):
        model = CausalModel.load(model_dir(str(model)))
    # search_settings checks the priority names against the spec (ParamsError).
    s = search_settings(params, model.spec)
    return Advisor(
        model, epsilon=params.epsilon, min_support=params.min_support, margin=params.margin,
        max_changes=params.max_changes, max_nodes=params.max_nodes, priority=s.priority,
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "targets",
        nargs="+",
        metavar="MODEL|TASK NAME=VALUE",
        help="a model folder (or task name, meaning models/TASK) and the planned values (metres, categories)",
    )
    parser.add_argument(
        "--history", nargs="+", default=[], metavar="NAME=VALUE",
        help="values of earlier actions (multi-action tasks): evidence, never changed",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of text")


def _value(m, var: str, x: Any, state: str) -> str:
    from pipeline.cli.explain import interval_text

    unit = m.spec.variable(var).unit
    shown = f"{x:.6g}" + (f" {unit}" if unit else "") if isinstance(x, float) else str(x)
    return f"{shown:>12}  {state:<4}{interval_text(m, var, state):<16}"


def format_advice(m, a) -> str:
    """The human-readable form of an Advice."""
    verdict = "go ahead" if not a.correct else ("correct" if a.found else "no correction found")
    lines = [
        f"task {a.task}, action {a.action}: P({m.outcome} in X_goal) = "
        f"{'no support' if a.p_success is None else f'{a.p_success:.3f}'}, "
        f"epsilon {a.epsilon:g}: {verdict}"
    ]
    for v, x in a.history.items():
        lines.append(f"  history {v:<12}{x}")
    lines.append(f"  {'variable':<14}{'planned':>12}  {'interval':<20}{'advised':>12}  interval")
    for v, x in a.plan.items():
        mark = "  *" if v in a.changed else ""
        flag = "  (outside the trained range)" if v in a.outside_range else ""
        lines.append(
            f"  {v:<14}{_value(m, v, x, a.intervals.get(v, '')) }"
            f"{_value(m, v, a.advised[v], a.advised_intervals.get(v, ''))}{mark}{flag}".rstrip()
        )
    if a.changed:
        lines.append(f"P(success) advised: {a.p_advised:.3f} (changed: {', '.join(a.changed)}; "
                     f"training rows there: {a.support_advised})")
    lines.append(a.sentence)
    return "\n".join(lines)


def run(args: argparse.Namespace, params: Params) -> int:
    from pipeline.cli.explain import print_json, split_targets
    from pipeline.explain.query import parse_assignments

    places, items = split_targets(args.targets)
    if len(places) != 1 or not items:
        raise QueryError("predict takes one model folder (or task) and NAME=VALUE items, e.g. "
                         "whyfail predict models/<task> NAME=VALUE ...")
    advisor = make_advisor(places[0], params)
    plan = parse_assignments(advisor.spec_, items)
    history = parse_assignments(advisor.spec_, args.history)
    advice = advisor.advise(plan, history)
    if args.json:
        print_json(advice.to_json())
    else:
        print(format_advice(advisor.model_, advice))
    return 0
