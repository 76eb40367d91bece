"""`whyfail suggest MODEL --robot R --budget N [--grid VAR=STEP,...] --out SHEET.csv`."""

from __future__ import annotations

import argparse
import logging
from datetime import datetime, timezone
from pathlib import Path

from pipeline.atomic import atomic_path
from pipeline.cli import lazy_models
from pipeline.errors import ModelError, ParamsError

HELP = ("Suggest the N evaluation points whose real trials are expected to improve the robot's "
        "model most; write them as a pre-filled operator sheet (outcomes empty).")
log = logging.getLogger("whyfail.suggest")


def _models() -> dict[str, type]:
    """The params models of `whyfail suggest`, built on first use: `whyfail suggest --help`
    imports no pydantic (the module `__getattr__` below)."""
    from pydantic import Field
    from pipeline.params import StrictModel

    class Params(StrictModel):
        # Real trials per suggested point (rows of the sheet).
        trials_per_point: int = Field(5, ge=1)
        # Grid step per continuous variable, in SI units (metres); others use default_step.
        grid: dict[str, float] = {}
        default_step: float = Field(0.005, gt=0)

    return {"Params": Params}


__getattr__ = lazy_models(__name__, _models, "Params")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("model", type=Path, help="the robot's adapted model (models/<task>@<robot>) or a simulation model")
    parser.add_argument("--robot", required=True, help="the robot that will run the trials")
    parser.add_argument("--budget", required=True, type=int, help="number of evaluation points to suggest")
    parser.add_argument("--grid", help="grid steps, e.g. VAR=0.01,VAR2=0.005 (metres)")
    parser.add_argument("--trials-per-point", type=int, help="real trials per point (default: params)")
    parser.add_argument("--operator", default="operator", help="pre-filled operator column")
    parser.add_argument("--start", help="planned time of the first trial, ISO 8601 (default: today 09:00 UTC)")
    parser.add_argument("--spacing-s", type=float, default=90.0, help="seconds between planned trials")
    parser.add_argument("--id-prefix", help="trial id prefix (default: <robot>-<task>-next)")
    parser.add_argument("--out", required=True, type=Path, help="the operator sheet to write (CSV)")


def parse_grid(text: str | None) -> dict[str, float]:
    """`a=0.01,b=0.005` -> {"a": 0.01, "b": 0.005}."""
    out: dict[str, float] = {}
    for part in (text or "").split(","):
        if not part.strip():
            continue
        name, sep, val = part.partition("=")
        try:
            step = float(val)
        except ValueError:
            step = float("nan")
        if not sep or not name.strip() or not step > 0:
            raise ParamsError(f"--grid: {part!r} is not VAR=STEP with a positive step in metres")
        out[name.strip()] = step
    return out


def run(args: argparse.Namespace, params: Params) -> int:
    from pipeline import suggest
    from pipeline.causal.model import CausalModel
    from pipeline.cli.adapt import Params as AdaptParams

    model = CausalModel.load(args.model)
    robot_of_model = model.adaptation.get("robot")
    if robot_of_model and robot_of_model != args.robot:
        raise ModelError(f"{args.model}: adapted to robot {robot_of_model!r}, not {args.robot!r}")
    parents = model.parents(model.outcome)
    steps = {p: params.default_step for p in parents if p in model.intervals}
    given = {**params.grid, **parse_grid(args.grid)}
    unknown = sorted(set(given) - set(steps))
    if unknown:
        raise ParamsError(f"--grid: {unknown} are not continuous parents of {model.outcome} ({', '.join(steps)})")
    steps.update(given)
    tpp = args.trials_per_point or params.trials_per_point
    adapt_params = AdaptParams()
    ess = suggest.prior_strength(model, adapt_params.default_ess or 10.0, adapt_params.ess_grid)
    l2 = suggest.prior_penalty(model, adapt_params.l2_grid)
    points = suggest.suggest_points(model, args.budget, steps, tpp, ess, l2)
    if args.start:
        try:
            start = datetime.fromisoformat(args.start.replace("Z", "+00:00"))
        except ValueError:
            raise ParamsError(f"--start: {args.start!r} is not an ISO 8601 date and time") from None
    else:
        start = datetime.now(timezone.utc).replace(hour=9, minute=0, second=0, microsecond=0)
    prefix = args.id_prefix or f"{args.robot}-{model.spec.name}-next"
    sheet = suggest.sheet_rows(model, points, args.robot, tpp, args.operator, start, args.spacing_s, prefix)
    with atomic_path(args.out, suffix=".csv") as tmp:
        sheet.to_csv(tmp, index=False, lineterminator="\n")
    print(f"{model.spec.name} / {args.robot}: {len(points)} point(s) x {tpp} trials -> {args.out} "
          f"(fill in {model.outcome}, then whyfail ingest)")
    cols = [f"{p}_interval" for p in parents]
    for i, r in points.iterrows():
        where = ", ".join(f"{p}={r[p]}" for p in parents)
        states = " ".join(str(r[c]) for c in cols)
        print(f"  {i + 1:2d}. {where}  ({states})  P={r['p']:.2f}  real trials {r['real_trials']}  "
              f"plan weight {r['plan_weight']:.4f}  score {r['score']:.3g}")
    return 0
