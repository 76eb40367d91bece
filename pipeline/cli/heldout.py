"""`whyfail heldout data/<task>/trials.parquet [--task TASK] [--out metrics/heldout_<task>.json]`:
the advice and the model scored on physics they never saw. The table is of a physics family
run (`simulate --profile family`): for each physics variant in it, the model is learned
without that variant's trials and scored in it (pipeline/heldout.py): error reduction with
its interval, harm, needless changes, promised P against realized success with a
reliability table, and the sim2real accuracy over the model's cells on the variant's own
trials. Reads the `heldout` params, and `learn` and `advise` from the same params file."""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

from pipeline.cli import lazy_models

HELP = "advice and model scored on physics left out of training (leave one physics variant out)"
log = logging.getLogger("whyfail.heldout")


def _models() -> dict[str, type]:
    """The params models of `whyfail heldout`, built on first use."""
    from pydantic import Field
    from pipeline.params import StrictModel

    class Params(StrictModel):
        """The `heldout` section of params.yaml."""

        # Episodes per left-out variant (plans from the task's ranges), their seed (not
        # simulate's nor prevent's), and the bootstrap of the error reduction's interval.
        episodes: int = Field(300, ge=1)
        seed: int = Field(2000, ge=0)
        resamples: int = Field(2000, ge=0)
        bootstrap_seed: int = Field(0, ge=0)
        level: float = Field(0.95, gt=0, lt=1)

    return {"Params": Params}


__getattr__ = lazy_models(__name__, _models, "Params")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("trials", help="trials table of a physics family run, e.g. data/<task>/trials.parquet")
    parser.add_argument("--task", help="task (default: the task of the table's first row)")
    parser.add_argument("--variants", nargs="+", metavar="NAME", help="only these variants (default: every one)")
    parser.add_argument("--episodes", type=int, help="episodes per variant (default: params heldout.episodes)")
    parser.add_argument("--out", help="metrics JSON (default: metrics/heldout_<task>.json)")


def run(args: argparse.Namespace, params: Params) -> int:
    import pandas as pd

    from pipeline.atomic import write_text
    from pipeline.causal.params import LearnParams
    from pipeline.cli.learn import Params as LearnSection
    from pipeline.cli.prevent import advise_params
    from pipeline.errors import ParamsError, TableError
    from pipeline.heldout import leave_one_out
    from pipeline.params import load_section
    from pipeline.progress import progress
    from pipeline.tasks import load_task

    path = Path(args.trials)
    if not path.is_file():
        raise TableError(f"{path}: no such trials table (tabulate a family run first)")
    trials = pd.read_parquet(path)
    if trials.empty:
        raise TableError(f"{path}: the table has no rows")
    spec = load_task(args.task or str(trials["task"].iloc[0]))
    learn = load_section(args.params, "learn", LearnSection) if args.params else LearnSection()
    lp = learn.tasks.get(spec.name, LearnParams())
    lp = lp.model_copy(update={"cv": lp.cv.model_copy(update={"folds": 0})})
    adv = advise_params(args.params).settings()
    n = args.episodes if args.episodes is not None else params.episodes
    if n < 1:
        raise ParamsError(f"--episodes {n}: must be at least 1")
    try:
        with progress(None, f"{spec.name}: heldout", "episode") as advance:
            figs = leave_one_out(trials, spec, lp, adv, n, params.seed, params.resamples, params.bootstrap_seed,
                                 params.level, args.variants, progress=advance)
    except TableError as e:
        raise TableError(f"{path}: {e}") from None
    for v, f in figs.items():
        lo, hi = f["error_reduction_interval"]
        red = f["error_reduction"]
        log.info("%s without %s, scored in %s: %d -> %d failures, error reduction %s [%s, %s], harm %.1f %%, "
                 "promised %s, realized %s; sim2real accuracy %s", spec.name, v, v, f["failures_planned"],
                 f["failures_advised"], "-" if red is None else f"{100 * red:.1f} %",
                 "-" if lo is None else f"{100 * lo:.1f}", "-" if hi is None else f"{100 * hi:.1f}",
                 100 * (f["harm_share"] or 0), _r(f["corrected_promised"]), _r(f["corrected_realized"]),
                 _r(f["sim2real"]["accuracy"]))
    out = Path(args.out or f"metrics/heldout_{spec.name}.json")
    body = {spec.name: {"episodes": n, "seed": params.seed, "advisor": {"epsilon": adv.epsilon, "rating": adv.rating},
                        "variants": figs}}
    write_text(out, json.dumps(body, indent=2, sort_keys=True, allow_nan=False) + "\n")
    return 0


def _r(x) -> str:
    return "-" if x is None else f"{x:.3f}"
