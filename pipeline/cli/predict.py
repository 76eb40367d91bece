"""`whyfail predict models/<task> NAME=VALUE ... [--history NAME=VALUE ...] [--json]`:
P(success) of the planned action before acting and, if it is not above epsilon, the closest
correction as concrete values to execute (pipeline.advise.Advisor). Reads the `advise`
params (also read by `whyfail serve` and the prevent stage)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from pipeline.cli import lazy_models
from pipeline.errors import QueryError

HELP = "P(success) of a planned action and, below epsilon, the corrected plan as values to execute"

__all__ = ["HELP", "Params", "add_arguments", "run", "make_advisor", "format_advice", "read_inventory"]


def _models() -> dict[str, type]:
    """The params models of `whyfail predict`, built on first use: `whyfail predict --help`
    imports no pydantic (the module `__getattr__` below)."""
    from typing import Any as _Any, Literal as _Literal

    from pydantic import Field
    from pipeline.advise import AdviseSettings as D  # the Advisor's defaults: one place
    from pipeline.params import StrictModel

    class TaskAdvice(StrictModel):
        """One task's own Advisor settings (advise.tasks.<task>): each one given replaces the
        common one for that task (checked as the common ones are)."""

        epsilon: float = Field(D.epsilon, gt=0, lt=1)
        min_support: int = Field(D.min_support, ge=0)
        margin: float = Field(D.margin, gt=0, le=0.5)
        max_changes: int = Field(D.max_changes, ge=1)
        max_nodes: int = Field(D.max_nodes, ge=1)
        rating: _Literal["bound", "estimate"] = D.rating
        quantile: float = Field(D.quantile, gt=0, lt=0.5)
        shrink: float = Field(D.shrink, ge=0)
        fallback_gain: float | None = Field(D.fallback_gain, ge=0, lt=1)
        fallback_depth: int = Field(D.fallback_depth, ge=1)

    class Params(StrictModel):
        """The `advise` section of params.yaml: the Advisor's settings (pipeline.advise.
        AdviseSettings, whose defaults these are)."""

        # A plan is executed as it is when P(outcome in X_goal | plan, history) > epsilon.
        epsilon: float = Field(D.epsilon, gt=0, lt=1)
        # A correction's outcome-parent configuration needs at least this many training rows.
        min_support: int = Field(D.min_support, ge=0)
        # A corrected value lies at least margin * (interval width) inside the solution's
        # interval (0.5: the midpoint).
        margin: float = Field(D.margin, gt=0, le=0.5)
        # Search limits, as explain's.
        max_changes: int = Field(D.max_changes, ge=1)
        max_nodes: int = Field(D.max_nodes, ge=1)
        # Variables tried first, per task (as explain's priority); a task not listed: its
        # folder's defaults.explain.priority.
        priority: dict[str, list[str]] = Field(default_factory=dict)
        # Per task, what the lab can carry out (docs/advise.md, Inventory): checked against
        # the task when an advisor is made.
        inventory: dict[str, dict[str, _Any]] = Field(default_factory=dict)
        # Rated by the lower bound of P ("bound") or its point estimate ("estimate"); the
        # bound's Beta quantile and variant shrinkage (docs/advise.md, Robust promises).
        rating: _Literal["bound", "estimate"] = D.rating
        quantile: float = Field(D.quantile, gt=0, lt=0.5)
        shrink: float = Field(D.shrink, ge=0)
        # 1: rated by the worst bound of a cell and its neighbours along each actionable
        # continuous variable; 0: the cell alone (docs/advise.md, Robust promises).
        neighbours: _Literal[0, 1] = D.neighbours
        # No correction above epsilon within reach: the best rated one if it beats the plan by
        # this much (null: leave the plan), searched up to fallback_depth x max_changes deep.
        fallback_gain: float | None = Field(D.fallback_gain, ge=0, lt=1)
        fallback_depth: int = Field(D.fallback_depth, ge=1)
        # Per task, its own values of the settings above (e.g. {<task>: {epsilon: 0.85}});
        # a task not listed, and a setting a task does not give, take the common ones.
        tasks: dict[str, TaskAdvice] = Field(default_factory=dict)

        def settings(self, **overrides: _Any):
            """These params as the Advisor's AdviseSettings (with command-line overrides, which
            win over the tasks' own settings too)."""
            raw = {k: v for k, v in self.model_dump().items() if k != "tasks"}
            raw["priority"] = {t: tuple(v) for t, v in raw["priority"].items()}
            given = {k: v for k, v in overrides.items() if v is not None}
            raw.update(given)
            raw["tasks"] = {t: {k: v for k, v in own.model_dump(exclude_unset=True).items() if k not in given}
                            for t, own in self.tasks.items()}
            try:
                return D(**raw)
            except ValueError as e:
                from pipeline.errors import ParamsError

                raise ParamsError(str(e)) from None

    return {"Params": Params, "TaskAdvice": TaskAdvice}


__getattr__ = lazy_models(__name__, _models, "Params", "TaskAdvice")


def make_advisor(model: Any, params: Params, **overrides: Any):
    """The Advisor of a model folder, a model name (models/<task>, models/<task>@<robot>) or
    a loaded model, with these params (and overrides such as epsilon=0.9): the one advisor
    of predict, serve and prevent."""
    from pipeline.advise import Advisor
    from pipeline.cli.explain import model_dir

    if isinstance(model, (str, Path)):
        from pipeline.causal.model import CausalModel

        model = CausalModel.load(model_dir(str(model)))
    return Advisor(model, params.settings(**overrides))


def read_inventory(path: str) -> dict[str, Any]:
    """An inventory file (YAML or JSON; docs/advise.md); ParamsError naming the file."""
    import yaml

    from pipeline.errors import ParamsError

    try:
        raw = yaml.safe_load(Path(path).read_text())
    except FileNotFoundError:
        raise ParamsError(f"--inventory {path}: file not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ParamsError(f"--inventory {path}: cannot read it: {e}") from None
    except yaml.YAMLError as e:
        raise ParamsError(f"--inventory {path}: not valid YAML or JSON: {e}") from None
    if not isinstance(raw, dict):
        raise ParamsError(f"--inventory {path}: expected a mapping with 'variables' and/or 'objects', "
                          f"got {type(raw).__name__}")
    return raw


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "targets",
        nargs="+",
        metavar="MODEL|TASK NAME=VALUE",
        help="a model folder, a task name (models/TASK) or an adapted model's name (models/TASK@ROBOT), and the "
             "planned values (metres; categories in any case)",
    )
    parser.add_argument(
        "--history", nargs="+", default=[], metavar="NAME=VALUE",
        help="values of earlier actions (multi-action tasks): evidence, never changed",
    )
    add_settings_arguments(parser)
    parser.add_argument("--inventory", metavar="FILE",
                        help="what the lab can carry out (YAML or JSON: variables' ranges and steps, objects; "
                             "docs/advise.md); replaces the params' inventory of the task")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of text")


def add_settings_arguments(parser: argparse.ArgumentParser) -> None:
    """--epsilon and --margin (predict and serve): override the params."""
    parser.add_argument("--epsilon", type=float, metavar="P",
                        help="execute a plan as it is when P(success) > P, in (0, 1) (default: the params' advise.epsilon)")
    parser.add_argument("--margin", type=float, metavar="F",
                        help="place a corrected value F x (interval width) inside its interval, in (0, 0.5] "
                             "(default: the params' advise.margin)")


def overrides_of(args: argparse.Namespace) -> dict[str, Any]:
    """The settings given on the command line, checked (ParamsError naming the flag)."""
    from pipeline.advise import check_epsilon, check_margin
    from pipeline.errors import ParamsError

    out = {}
    for name, check in (("epsilon", check_epsilon), ("margin", check_margin)):
        x = getattr(args, name, None)
        if x is not None:
            try:
                out[name] = check(x, f"--{name}")
            except ValueError as e:
                raise ParamsError(str(e)) from None
    return out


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
    if a.lab_object:
        lines.append(f"the lab's object to use: {a.lab_object}")
    for label, pr in (("plan", a.plan_promise), ("advised", a.promise)):
        if pr:
            lines.append(f"promised P ({label}): {pr['p']:.3f} [{pr['low']:.3f}, {pr['high']:.3f}] "
                         f"at level {pr['level']:g}")
    lines.append(a.sentence)
    return "\n".join(lines)


def run(args: argparse.Namespace, params: Params) -> int:
    from pipeline.cli.explain import print_json, split_targets
    from pipeline.explain.query import parse_assignments

    places, items = split_targets(args.targets)
    if len(places) != 1 or not items:
        raise QueryError("predict takes one model folder (or task) and NAME=VALUE items, e.g. "
                         "whyfail predict models/<task> NAME=VALUE ...")
    overrides = overrides_of(args)
    inventory = read_inventory(args.inventory) if args.inventory else None
    advisor = make_advisor(places[0], params, **overrides)
    plan = parse_assignments(advisor.spec_, items)
    history = parse_assignments(advisor.spec_, args.history)
    if inventory is not None:
        from pipeline.explain.inventory import parse_inventory

        inventory = parse_inventory(advisor.spec_, inventory, f"--inventory {args.inventory}")
    advice = advisor.advise(plan, history, inventory=inventory)
    if args.json:
        print_json(advice.to_json())
    else:
        print(format_advice(advisor.model_, advice))
    return 0
