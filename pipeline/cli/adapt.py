"""`whyfail adapt MODEL REAL_TRIALS --robot R --out models/<task>@<robot>/`."""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path
from typing import Literal

from pipeline.atomic import atomic_dir
from pipeline.cli import lazy_models
from pipeline.errors import ModelError, TableError

HELP = ("Adapt a simulation-learned model to one robot with its real trials; write the adapted "
        "model (the same format as a learned one).")
log = logging.getLogger("whyfail.adapt")
REPORT_FILE = "adapt.json"


def _models() -> dict[str, type]:
    """The params models of `whyfail adapt`, built on first use: `whyfail adapt --help`
    imports no pydantic (the module `__getattr__` below)."""
    from pydantic import Field
    from pipeline.params import StrictModel

    class Params(StrictModel):
        # Dirichlet prior strengths tried, in trials per parent configuration of the outcome
        # (null: the recalibrated simulation as is).
        ess_grid: list[float | None] = [1.0, 3.0, 10.0, 30.0, 100.0, None]
        # L2 penalties of the recalibration tried (null: no recalibration).
        l2_grid: list[float | None] = [0.3, 3.0, 30.0, None]
        # Used when the trials cover fewer than min_cv_points parent configurations.
        default_ess: float | None = Field(10.0, gt=0)
        default_l2: float | None = Field(None, gt=0)
        min_cv_points: int = Field(3, ge=2)
        # A robot needs at least this many real trials.
        min_trials: int = Field(10, ge=1)
        # Significance level of the structure tests on the real trials.
        alpha: float = Field(0.05, gt=0, lt=1)
        # Loss of the choice of l2 (leave one configuration out): deviance | abs.
        cv_loss: Literal["deviance", "abs"] = "deviance"

        def settings(self):
            """These params as pipeline.adapt.AdaptSettings."""
            from pipeline.adapt import AdaptSettings

            for name, grid in (("ess_grid", self.ess_grid), ("l2_grid", self.l2_grid)):
                if not grid or any(v is not None and v <= 0 for v in grid):
                    raise_params(f"adapt.{name}: a non-empty list of positive numbers (or null), got {grid}")
            return AdaptSettings(
                ess_grid=tuple(self.ess_grid), l2_grid=tuple(self.l2_grid), default_ess=self.default_ess,
                default_l2=self.default_l2, min_cv_points=self.min_cv_points, min_trials=self.min_trials,
                alpha=self.alpha, cv_loss=self.cv_loss,
            )

    return {"Params": Params}


__getattr__ = lazy_models(__name__, _models, "Params")


def raise_params(msg: str):
    from pipeline.errors import ParamsError

    raise ParamsError(msg)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("model", type=Path, help="the simulation model folder (models/<task>)")
    parser.add_argument("trials", type=Path,
                        help="the robot's real trials: its ingested recording (recordings/real/<task>/<robot>.mcap) "
                             "or a trials table (.parquet) whose real rows are all of this robot")
    parser.add_argument("--robot", required=True, help="the robot adapted to; every real trial must be of it")
    parser.add_argument("--out", required=True, type=Path, help="the adapted model folder (models/<task>@<robot>)")


def read_real_trials(path: Path, spec) -> "pd.DataFrame":
    """The trials of an ingested MCAP recording or a trials table, as a DataFrame."""
    import pandas as pd

    if not path.exists():
        raise TableError(f"{path}: real trials not found")
    if path.suffix == ".mcap":
        from pipeline.recording.reader import read_recording

        rec = read_recording(path, trajectories=False)
        if not rec.trials:
            raise TableError(f"{path}: no trials in the recording")
        return pd.DataFrame(rec.trials)
    try:
        return pd.read_parquet(path)
    except Exception as e:  # pyarrow raises several types for a damaged file
        raise TableError(f"{path}: cannot read as Parquet (or pass an ingested .mcap): {type(e).__name__}: {e}") from None


def run(args: argparse.Namespace, params: Params) -> int:
    from pipeline import adapt
    from pipeline.causal.model import DAG_PNG_FILE, CausalModel
    from pipeline.causal.plot import write_dag_png

    settings = params.settings()
    model = CausalModel.load(args.model)
    if model.adaptation:
        raise ModelError(f"{args.model}: already adapted (from {model.adaptation.get('adapted_from')!r}, robot "
                         f"{model.adaptation.get('robot')!r}); adapt the simulation model instead")
    if args.out.resolve() == args.model.resolve():
        raise ModelError(f"{args.out}: the adapted model would replace the simulation model; choose another --out "
                         f"(models/{model.spec.name}@{args.robot})")
    trials = read_real_trials(args.trials, model.spec)
    result = adapt.adapt(model, trials, args.robot, settings, str(args.trials), source=str(args.model))
    for w in result.warnings:
        log.warning(w)
    with atomic_dir(args.out) as tmp:
        result.model.save(tmp)
        m = result.model
        write_dag_png(tmp / DAG_PNG_FILE, m.nodes, m.edges, m.arc_origin, m.outcome,
                      f"{m.spec.name}@{args.robot}: DAG learned from simulation")
        (tmp / REPORT_FILE).write_text(json.dumps(m.adaptation, indent=2, allow_nan=False) + "\n")
    r = result.report
    lab = lambda v: "off" if v is None else f"{v:g}"  # noqa: E731
    print(f"{model.spec.name}@{args.robot}: adapted on {len(m.adaptation['trial_ids'])} real trials at "
          f"{len(r['configurations'])} parent configuration(s) of {m.outcome}; ess {lab(r['ess'])}, "
          f"l2 {lab(r['l2'])} ({r['chosen_by']}) -> {args.out}")
    return 0
