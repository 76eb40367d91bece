"""`whyfail simulate TASK`: simulate trials in pybullet and record them to MCAP chunk files."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any, Literal

from pipeline import __version__
from pipeline.cli import lazy_models
from pipeline.errors import ParamsError
from pipeline.progress import progress
from pipeline.provenance import write_provenance
from pipeline.schema import EXECUTORS, TRAJECTORY_MODES
from pipeline.tasks import list_tasks, task_defaults
from pipeline.workers import RETRIES

# Trials per MCAP file unless params.yaml says otherwise.
DEFAULT_CHUNK_SIZE = 1000

HELP = "simulate trials of a task in pybullet and record them to MCAP (chunked, resumable, parallel)"


def _models() -> dict[str, type]:
    """The params models of `whyfail simulate`, built on first use: `whyfail simulate --help`
    imports no pydantic (the module `__getattr__` below)."""
    from pydantic import Field, NonNegativeInt, PositiveFloat, PositiveInt
    from pipeline.params import StrictModel

    class Params(StrictModel):
        """The `simulate` section of params.yaml."""

        # Trials per task (default: each task folder's `defaults.simulate.trials`); --trials overrides.
        trials: dict[str, PositiveInt] = Field(default_factory=lambda: task_defaults("simulate", "trials"))
        # Seed of the run: trial k draws from SeedSequence(seed, spawn_key=(k,)).
        seed: NonNegativeInt = 0
        # Physics profile: default | reality-gap, a variant (grippy, slippery, parallel, suction,
        # coarse, imperfect), family (their mixture) or family-without-<variant>.
        profile: str = "default"
        # Trials per MCAP file, one number or per task (a task left out: DEFAULT_CHUNK_SIZE).
        chunk_size: PositiveInt | dict[str, PositiveInt] = DEFAULT_CHUNK_SIZE
        # Worker processes; 0 = all cores.
        workers: NonNegativeInt = 0
        # process (a local pool) or ray (RAY_ADDRESS, else a local Ray).
        executor: Literal[EXECUTORS] = "process"
        # Times a chunk is retried after its worker process died (killed, a physics-engine crash).
        retries: NonNegativeInt = RETRIES
        # Trajectory sample rate (Hz).
        record_hz: PositiveFloat = 30.0
        # Which trials keep a trajectory: all | failures | fraction | none.
        trajectories: Literal[TRAJECTORY_MODES] = "failures"
        # Share kept of the trials the mode selects, one number or per task (bounds 800k-trial runs).
        trajectory_fraction: float | dict[str, float] = Field(
            default_factory=lambda: task_defaults("simulate", "trajectory_fraction")
        )
        # Physics overrides: profile or variant -> task -> {PhysicsProfile field: value, and
        # spread: {field: {uniform|normal|loguniform: [a, b]}}, weight, extends (a new variant)}.
        physics: dict[str, dict[str, dict[str, Any]]] = {}
        # Sampling range overrides: task -> {variable: [min, max]} (SI units).
        ranges: dict[str, dict[str, list[float]]] = {}

    return {"Params": Params}


__getattr__ = lazy_models(__name__, _models, "Params")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("task", metavar="TASK", help=f"task name ({', '.join(list_tasks())})")
    parser.add_argument("--trials", type=int, metavar="N", help="number of trials (default: params trials.TASK)")
    parser.add_argument("--out", metavar="DIR", help="output folder (default: recordings/sim/TASK)")
    parser.add_argument("--seed", type=int, metavar="S", help="seed of the run")
    parser.add_argument("--workers", type=int, metavar="W", help="worker processes (0 = all cores)")
    parser.add_argument("--chunk-size", type=int, metavar="C", help="trials per MCAP file")
    parser.add_argument("--profile", metavar="NAME",
                        help="physics profile (default, reality-gap), a variant (grippy, slippery, parallel, "
                             "suction, coarse, imperfect), family or family-without-VARIANT")
    parser.add_argument("--executor", choices=EXECUTORS, help="process pool (default) or Ray tasks")
    parser.add_argument("--retries", type=int, metavar="R", help=f"retries of a chunk whose worker died (default {RETRIES})")
    parser.add_argument("--trajectories", choices=TRAJECTORY_MODES, help="which trials keep a trajectory")
    parser.add_argument(
        "--overwrite",
        action="store_true",
        help="replace chunks made with other params instead of refusing to mix them",
    )


def _pick(cli: Any, param: Any) -> Any:
    return param if cli is None else cli


def provenance() -> dict[str, str]:
    """The code versions that can change results, for the MCAP metadata (the same in every
    clone of a commit; host, wall time, git commit and Python go to the side log)."""
    from pipeline.sim.bullet import pybullet_version

    return {
        "whyfail_version": __version__,
        "pybullet_version": pybullet_version(),
    }


def _check_task_keys(params: Params) -> None:
    """Per-task params must name known tasks (a typo would otherwise be ignored)."""
    known = list_tasks()
    per_task = (("trials", params.trials), ("trajectory_fraction", params.trajectory_fraction),
                ("chunk_size", params.chunk_size))
    for key, value in per_task:
        for t in value if isinstance(value, dict) else {}:
            if t not in known:
                raise ParamsError(f"simulate.{key}: unknown task {t!r}; valid tasks: {', '.join(known)}")


def run(args: argparse.Namespace, params: Params) -> int:
    from pipeline.simulate import make_plan, run_simulation  # numpy, mcap: not needed for --help

    _check_task_keys(params)
    task = args.task
    trials = args.trials
    if trials is None:
        if task not in params.trials:
            if task not in list_tasks():
                make_plan(task, 1)  # SpecError naming the valid tasks
            raise ParamsError(f"no trial count for task {task!r}: pass --trials N or set simulate.trials.{task}")
        trials = params.trials[task]
    fraction = params.trajectory_fraction
    if isinstance(fraction, dict):
        fraction = fraction.get(task, 1.0)
    chunk_size = params.chunk_size
    if isinstance(chunk_size, dict):
        chunk_size = chunk_size.get(task, DEFAULT_CHUNK_SIZE)
    plan = make_plan(
        task,
        trials,
        seed=_pick(args.seed, params.seed),
        profile=_pick(args.profile, params.profile),
        chunk_size=_pick(args.chunk_size, chunk_size),
        record_hz=params.record_hz,
        trajectories=_pick(args.trajectories, params.trajectories),
        trajectory_fraction=fraction,
        physics_overrides=params.physics,
        ranges=params.ranges,
    )
    out = Path(args.out or Path("recordings") / "sim" / plan.task)
    with progress(plan.trials, plan.task, "trial") as advance:
        summary = run_simulation(
            plan,
            out,
            provenance(),
            workers=_pick(args.workers, params.workers),
            executor=_pick(args.executor, params.executor),
            overwrite=args.overwrite,
            progress=advance,
            retries=_pick(args.retries, params.retries),
        )
    write_provenance(out, "simulate", {
        "trials": summary.trials, "simulated": summary.simulated, "chunks_written": summary.chunks_written,
        "chunks_resumed": summary.chunks_resumed, "workers": summary.workers, "seconds": round(summary.seconds, 3),
    })
    print(f"{summary.line()} -> {out}")
    return 0
