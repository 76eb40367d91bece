"""`whyfail prevent [TASK|MODEL ...] [--out metrics/prevention.json]`: failures prevented by
consulting the Advisor before acting (pipeline/prevent.py), per task, in the physics the
model was learned in (`default`) and in `reality-gap`. Reads the `prevent` params and the
Advisor's (`advise`) from the same params file."""

from __future__ import annotations

import argparse
import json
import logging
import os
import time
from pathlib import Path
from typing import Any

from pipeline.cli import lazy_models
from pipeline.tasks import task_defaults

HELP = "failures prevented by the advisor: plans vs advised plans, same random numbers, per physics profile"
PART_EPISODES = 250
log = logging.getLogger("whyfail.prevent")

METRICS_FILE = "metrics/prevention.json"


def _models() -> dict[str, type]:
    """The params models of `whyfail prevent`, built on first use: `whyfail prevent --help`
    imports no pydantic (the module `__getattr__` below)."""
    from pydantic import Field
    from pipeline.params import StrictModel

    class Params(StrictModel):
        """The `prevent` section of params.yaml."""

        # Episodes per task (plans drawn from the task's sampling ranges); sized for a 95 %
        # interval of about +-2 % on the error reduction (docs in the README).
        episodes: dict[str, int] = Field(default_factory=lambda: task_defaults("prevent", "episodes"))
        # Episode k draws its plan and perturbation from SeedSequence(seed, spawn_key=(k,));
        # not the simulate stage's seed, so that no episode repeats a training trial.
        seed: int = Field(1000, ge=0)
        # Physics profiles the episodes run in (the model is the one learned in `default`).
        profiles: list[str] = Field(default_factory=lambda: ["default", "reality-gap"])
        # Bootstrap resamples of the error reduction's interval, their seed, the level.
        resamples: int = Field(2000, ge=0)
        bootstrap_seed: int = Field(0, ge=0)
        level: float = Field(0.95, gt=0, lt=1)
        # A corrected plan whose outcome-parent cell had fewer training rows counts as thin support.
        thin_support: int = Field(100, ge=0)

    return {"Params": Params}


__getattr__ = lazy_models(__name__, _models, "Params")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from pipeline.tasks import list_tasks

    parser.add_argument("targets", nargs="*", metavar="TASK|MODEL",
                        help="model folders, task names (models/TASK) or adapted models' names (models/TASK@ROBOT, "
                             f"reported as TASK@ROBOT); default: {', '.join(list_tasks())}")
    parser.add_argument("--out", default=METRICS_FILE,
                        help=f"metrics file (default {METRICS_FILE}); other tasks' entries in it are kept")
    parser.add_argument("--episodes", type=int, help="episodes per task (overrides the params)")
    parser.add_argument("--workers", type=int, default=0,
                        help="processes running (task, profile) jobs in parallel (0: all cores); results do not depend on it")
    parser.add_argument("--executor", choices=("process", "ray"), default="process",
                        help="a local process pool, or Ray tasks on RAY_ADDRESS (else a local Ray); the same results")


def _merge(path: Path, metrics: dict[str, Any]) -> dict[str, Any]:
    """This run's tasks replace theirs in an existing metrics file; the others stay."""
    if not path.exists():
        return metrics
    try:
        old = json.loads(path.read_text())
    except (OSError, ValueError):
        log.warning("%s: not readable JSON; replaced", path)
        return metrics
    if not isinstance(old, dict):
        return metrics
    return {**old, **metrics}


def run(args: argparse.Namespace, params: Params) -> int:
    from pipeline.atomic import write_text
    from pipeline.cli.explain import load_model, model_dir
    from pipeline.errors import ParamsError
    from pipeline.sim import resolve_family
    from pipeline.tasks import list_tasks

    adv_params = advise_params(args.params)
    if args.episodes is not None and args.episodes < 1:
        raise ParamsError(f"--episodes {args.episodes}: must be at least 1")
    if args.workers < 0:
        raise ParamsError(f"--workers {args.workers}: must be 0 (all cores) or more")
    metrics: dict[str, Any] = {}
    jobs = []
    for place in args.targets or list_tasks():
        m = load_model(place)
        spec = m.spec
        n = args.episodes if args.episodes is not None else params.episodes.get(
            spec.name, task_defaults("prevent", "episodes").get(spec.name))  # else the task folder's default
        if n is None:
            raise ParamsError(f"prevent.episodes has no entry for task {spec.name!r} (nor its folder's defaults.prevent)")
        # The advisor checks the params (and the inventory) against the model before any work;
        # its settings are the task's own where advise.tasks.<task> gives them.
        advisor = advisor_for(m, adv_params)
        # An adapted model (models/<task>@<robot>) has its own entry beside the task's.
        robot = (getattr(m, "adaptation", None) or {}).get("robot")
        key = f"{spec.name}@{robot}" if robot else spec.name
        if key in metrics:
            raise ParamsError(f"{place}: a second model of {key}; give each task (or adapted model) once")
        metrics[key] = {"advisor": {"epsilon": advisor.epsilon, "margin": advisor.margin,
                                    "min_support": advisor.min_support}, "seed": params.seed}
        if robot:
            metrics[key]["model"] = key
        for profile in params.profiles:
            resolve_family(profile, spec.name)  # unknown profile: an error now
            jobs.append((str(model_dir(place)), key, profile, n))
    # Each job's episodes run in parts of at most PART_EPISODES (episode k's randomness is its
    # own, so the parts join to the same episodes whatever the split and the worker count):
    # the parts of the long jobs keep every worker busy to the end.
    parts = [(i, model, task, profile, lo, min(lo + PART_EPISODES, n))
             for i, (model, task, profile, n) in enumerate(jobs) for lo in range(0, n, PART_EPISODES)]
    workers = min(len(parts), args.workers or os.cpu_count() or 1)
    t0 = time.perf_counter()
    from pipeline.progress import map_in_order, progress

    # The bar counts episodes: one at a time in this process, a part's worth as each part
    # arrives from a worker; `done` keeps the parts' order whatever order they finish in.
    with progress(sum(hi - lo for *_, lo, hi in parts), "prevent", "episode") as advance:
        if workers <= 1 and args.executor == "process":
            done = [_part(p, adv_params, params.seed, advance) for p in parts]
        else:
            ship = _shipper(args.executor)
            done = map_in_order(_part, [((*p[:1], ship(p[1]), *p[2:]), adv_params, params.seed) for p in parts],
                                workers, lambda i: advance(parts[i][5] - parts[i][4]), executor=args.executor)
    episodes: list[list] = [[] for _ in jobs]
    for (i, *_), eps in zip(parts, done):
        episodes[i].extend(eps)
    from pipeline.prevent import prevention_metrics

    results = [prevention_metrics(eps, params.thin_support, params.resamples, params.bootstrap_seed, params.level)
               for eps in episodes]
    for (_, task, profile, n), fig in zip(jobs, results):
        metrics[task][profile] = fig
        lo, hi = fig["error_reduction_interval"]
        log.info(
            "%s, %s physics: %d episodes, failures %d planned -> %d advised, error reduction %s [%s, %s], "
            "%.1f %% changed, left alone succeed %.1f %%",
            task, profile, n, fig["failures_planned"], fig["failures_advised"], _pct(fig["error_reduction"]),
            _pct(lo), _pct(hi), 100 * (fig["changed_share"] or 0), 100 * (fig["success_rate_left_alone"] or 0),
        )
    log.info("%d jobs in %d parts on %d worker(s) in %.1f s", len(jobs), len(parts), workers, time.perf_counter() - t0)
    path = Path(args.out)
    write_text(path, json.dumps(_merge(path, metrics), indent=2, sort_keys=True) + "\n")
    return 0


def advise_params(params_file: str | None):
    """The Advisor's params prevent reads: the `advise` section of the params file (the
    section predict and serve read), or its defaults."""
    from pipeline.cli.predict import Params as AdviseParams
    from pipeline.params import load_section

    return load_section(params_file, "advise", AdviseParams) if params_file else AdviseParams()


def advisor_for(model, adv_params):
    """The advisor prevent consults: predict's and serve's (pipeline.cli.predict.make_advisor)."""
    from pipeline.cli.predict import make_advisor

    return make_advisor(model, adv_params)


def _shipper(executor: str):
    """How a job carries a model folder: its path (this machine's workers), or its bytes
    (Ray: a node need not share this file system), one copy per folder."""
    if executor != "ray":
        return lambda path: path
    from functools import cache

    from pipeline.cluster import Shipped

    return cache(Shipped)


def _part(part: tuple, adv_params, seed: int, progress=None) -> list:
    """Episodes lo..hi-1 of one (model folder, task, profile) job (runs in a worker; the
    folder a path or a pipeline.cluster.Shipped); `progress(1)` as each episode is done."""
    from pipeline.cluster import local
    from pipeline.prevent import run_episodes
    from pipeline.sim import resolve_family

    _, model, task, profile, lo, hi = part
    advisor = advisor_for(local(model), adv_params)
    # `task` names the job (the task, or <task>@<robot> for an adapted model); physics are the task's.
    # A plain profile, a physics variant or a family (each episode its own draw).
    return run_episodes(advisor.spec_, advisor, resolve_family(profile, advisor.spec_.name), range(lo, hi), seed,
                        progress)


def _pct(x: float | None) -> str:
    return "n/a" if x is None else f"{100 * x:.1f} %"
