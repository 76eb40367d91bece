"""`whyfail sim2real MODEL_DIR TRIALS [MODEL_DIR TRIALS ...] --out metrics/ [--plots plots/]`."""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path
from typing import Literal

from pipeline.atomic import atomic_path, write_text
from pipeline.cli import lazy_models
from pipeline.errors import ParamsError, TableError
from pipeline.tasks import task_defaults

HELP = "Measure the model's sim2real accuracy on the real trials; write metrics and the paper's plots."
METRICS_FILE = "sim2real.json"
CURVE_CSV = "adapt_curve_{task}.csv"
CURVE_PNG = "adapt_curve_{task}.png"
log = logging.getLogger("whyfail.sim2real")


def _models() -> dict[str, type]:
    """The params models of `whyfail sim2real`, built on first use: `whyfail sim2real --help`
    imports no pydantic (the module `__getattr__` below)."""
    from pydantic import Field
    from pipeline.params import StrictModel

    class Params(StrictModel):
        # Bootstrap resamples behind every interval.
        resamples: int = Field(2000, ge=100)
        # Seed of the bootstrap and of the re-simulated reference trials.
        seed: int = 0
        # Level of the bootstrap intervals (and of the per-point Wilson intervals).
        level: float = Field(0.95, gt=0, lt=1)
        # Variables whose values identify an evaluation point, per task; a task not listed uses
        # every model variable its real trials record. Default: the task folders' `defaults.sim2real`.
        point_variables: dict[str, list[str]] = Field(default_factory=lambda: task_defaults("sim2real", "point_variables"))
        # The two axes of every heatmap: one pair for every task, or per task (a task not listed:
        # its first two continuous point variables).
        axes: tuple[str, str] | dict[str, tuple[str, str]] = Field(default_factory=lambda: task_defaults("sim2real", "axes"))
        # Variables given one CPT panel per state, per task (a task not listed: the outcome's
        # parents other than the axes, at most two). The paper's Fig. 6 and 9.
        cpt_panels: dict[str, list[str]] = Field(default_factory=lambda: task_defaults("sim2real", "cpt_panels"))
        # The simulated reference at the evaluation points: fresh trials simulated there
        # ("resimulate", held out by construction), the table's own simulated trials in the
        # point's intervals ("table", in-sample), or none.
        sim_reference: Literal["resimulate", "table", "none"] = "resimulate"
        # Fresh simulated trials per evaluation point (sim_reference: resimulate).
        sim_trials_per_point: int = Field(40, ge=1)
        # Physics profile of the re-simulation (the one the model was learned from).
        sim_profile: str = "default"
        # Score the model adapted to each robot (params `adapt`) on real trials it never saw:
        # leave one point out, split by iteration, learning curve.
        adapted: bool = True
        # Split by iteration: the first k trials of every point adapt, the rest are scored.
        split_trials: int = Field(3, ge=1)
        # Learning curve: seeded draws of the points adapted on, per number of points.
        curve_repeats: int = Field(10, ge=0)

    return {"Params": Params}


__getattr__ = lazy_models(__name__, _models, "Params")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "inputs", nargs="+", metavar="MODEL_DIR TRIALS",
        help="pairs of a model folder (models/<task>) and its trials table (data/<task>/trials.parquet)",
    )
    parser.add_argument("--out", required=True, type=Path, help="metrics folder: sim2real.json, sim2real_<task>.csv")
    parser.add_argument("--json", type=Path, metavar="FILE",
                        help=f"the metrics file (default: OUT/{METRICS_FILE}); one task's stage writes metrics/sim2real_<task>.json")
    parser.add_argument("--plots", type=Path, help="write the PNG figures into this folder")
    parser.add_argument("--workers", type=int, default=0,
                        help="processes, one task each (0 = all cores; the results are the same whatever the number)")
    parser.add_argument("--executor", choices=("process", "ray"), default="process",
                        help="a local process pool, or Ray tasks on RAY_ADDRESS (else a local Ray); the same results")


def axes_of(params: Params, spec) -> tuple[str, str]:
    """The heatmap axes of task `spec`: params' pair or its entry, else the first two
    continuous model variables (ParamsError if it has fewer)."""
    if isinstance(params.axes, tuple):
        return params.axes
    if spec.name in params.axes:
        return tuple(params.axes[spec.name])
    cont = [v.name for v in spec.model_variables if v.is_continuous]
    if len(cont) < 2:
        raise ParamsError(f"sim2real.axes.{spec.name}: not set, and the task has fewer than two continuous variables")
    return (cont[0], cont[1])


def _read_trials(path: Path, task: str) -> "pd.DataFrame":
    import pandas as pd

    try:
        trials = pd.read_parquet(path)
    except FileNotFoundError:
        raise TableError(f"{path}: trials table not found") from None
    except Exception as e:  # pyarrow raises several types for a damaged file
        raise TableError(f"{path}: cannot read as Parquet: {type(e).__name__}: {e}") from None
    for col in ("task", "source"):
        if col not in trials:
            raise TableError(f"{path}: no column {col!r}; is this a trials table?")
    other = sorted(set(trials["task"].dropna().astype(str)) - {task})
    if other:
        raise TableError(f"{path}: holds trials of {other}, but the model is of task {task!r}")
    return trials


def _adapt_params(args: argparse.Namespace):
    """The `adapt` section of the params file given with --params (its defaults without)."""
    from pipeline.cli.adapt import Params as AdaptParams
    from pipeline.params import load_section

    import yaml

    path = getattr(args, "params", None)
    if not path:
        return AdaptParams()
    try:
        has = "adapt" in (yaml.safe_load(Path(path).read_text()) or {})
    except (OSError, yaml.YAMLError):
        has = True  # let load_section name the problem
    return load_section(path, "adapt", AdaptParams) if has else AdaptParams()


def _flag_in_sample(model, real: pd.DataFrame, result) -> None:
    """An adapted model scored on its robot's trials: count (and warn about) the scored trials
    it was adapted on; those figures are in-sample."""
    used = set(model.adaptation.get("trial_ids", []))
    robot = model.adaptation.get("robot")
    n = int(real["trial_id"].astype(str).isin(used).sum())
    if robot in result.summary["accuracy"]:
        result.summary["accuracy"][robot]["in_sample_trials"] = n
    if n:
        result.warnings.append(
            f"{model.spec.name}: the model is adapted to {robot!r} on {n} of the trials scored here: its accuracy "
            f"on them is in-sample; the held-out figures come from sim2real on the simulation model"
        )


def _run_trial_for(spec, profile: str):
    """A `run_trial(values, rng)` on pybullet with the named physics profile, and its closer."""
    from pipeline.sim.physics import resolve_profile
    from pipeline.sim.simulator import Simulator, load_scene_module

    sim = Simulator(spec, resolve_profile(profile, spec.name))

    def run_trial(values, rng):
        r = sim.run_trial(values, rng, record=False)
        return r.values, r.outcome

    return run_trial, sim.close, load_scene_module(spec.scene)


def run(args: argparse.Namespace, params: Params) -> int:
    import os

    from pipeline import sim2real

    if len(args.inputs) % 2:
        raise ParamsError(f"inputs must be pairs of MODEL_DIR TRIALS; got {len(args.inputs)} paths: {args.inputs}")
    if args.workers < 0:
        raise ParamsError(f"--workers {args.workers}: must be 0 (all cores) or more")
    pairs = [(Path(a), Path(b)) for a, b in zip(args.inputs[::2], args.inputs[1::2])]
    metrics: dict = {
        "definition": sim2real.DEFINITIONS,
        "level": params.level,
        "resamples": params.resamples,
        "seed": params.seed,
        "tasks": {},
    }
    adapt_params = _adapt_params(args)
    if args.plots is not None:
        args.plots.mkdir(parents=True, exist_ok=True)
    # One task a job: its evaluation and its figures (every figure before any metrics file,
    # so that no metrics claim a finished run should a figure fail). Each task's numbers
    # come from its own seeded streams, so they are the same whatever the worker count.
    jobs = [(m, t, params, adapt_params, args.plots) for m, t in pairs]
    workers = min(len(jobs), args.workers or os.cpu_count() or 1)
    from pipeline.progress import map_in_order, progress

    # The bar counts tasks as each one's result arrives; `done` keeps the inputs' order.
    with progress(len(jobs), "sim2real", "task") as advance:
        if args.executor == "ray":  # a node need not share this file system: inputs and figures travel as bytes
            from pipeline.cluster import Shipped

            shipped = [(Shipped(m), Shipped(t), p, a, plots is not None) for m, t, p, a, plots in jobs]
            done = map_in_order(_task_shipped, shipped, workers, lambda i: advance(1), executor="ray")
            for d in done:
                for name, data in d.pop("figures").items():
                    with atomic_path(args.plots / name) as tmp:
                        tmp.write_bytes(data)
        else:
            done = map_in_order(_task, jobs, workers, lambda i: advance(1))
    args.out.mkdir(parents=True, exist_ok=True)
    for d in done:
        for line in d["lines"]:
            print(line)
        for w in d["warnings"]:
            log.warning(w)
        metrics["tasks"][d["task"]] = d["entry"]
        if d["frame"] is not None:
            with atomic_path(args.out / f"sim2real_{d['task']}.csv", suffix=".csv") as tmp:
                d["frame"].to_csv(tmp, index=False, float_format="%.6g")
        if d["curve"] is not None:
            with atomic_path(args.out / CURVE_CSV.format(task=d["task"]), suffix=".csv") as tmp:
                d["curve"].to_csv(tmp, index=False, float_format="%.6g")
    path = args.json or args.out / METRICS_FILE
    write_text(path, json.dumps(metrics, indent=2, sort_keys=False) + "\n")
    print(f"wrote {path}")
    return 0


def _task_shipped(model, trials, params: Params, adapt_params, plots: bool) -> dict:
    """`_task` on a Ray node: the model folder and the trials table are pipeline.cluster.Shipped,
    and the figures come back as bytes (`figures`: file name -> PNG) for the driver to write."""
    import tempfile

    from pipeline.cluster import collect_files

    with tempfile.TemporaryDirectory(prefix="whyfail-sim2real-") as d:
        out = _task(model.path(), trials.path(), params, adapt_params, Path(d) if plots else None)
        out["figures"] = collect_files(d)
    return out


def _task(model_dir: Path, trials_path: Path, params: Params, adapt_params, plots: Path | None) -> dict:
    """One task's sim2real (runs in a worker): its metrics entry, the lines to print, its
    warnings, its points and learning-curve tables; its figures written into `plots`."""
    from pipeline import sim2real
    from pipeline.causal.model import CausalModel

    model = CausalModel.load(model_dir)
    task = model.spec.name
    trials = _read_trials(trials_path, task)
    real = trials[trials["source"] == "real"]
    out = {"task": task, "lines": [], "warnings": [], "frame": None, "curve": None}
    lines = out["lines"]
    if real.empty:
        msg = f"{trials_path}: no real trials of {task}; sim2real skipped for this task"
        lines.append(f"whyfail sim2real: {msg}")
        out["entry"] = {"skipped": msg}
        return out
    point_vars = params.point_variables.get(task) or sim2real.default_point_variables(model.spec, real)
    missing = [v for v in point_vars if v not in trials]
    if missing:
        raise TableError(f"{trials_path}: no column {missing} (point variables of {task}, params sim2real.point_variables)")
    run_trial, close, scene_module = (None, lambda: None, None)
    if params.sim_reference == "resimulate":
        run_trial, close, scene_module = _run_trial_for(model.spec, params.sim_profile)
    try:
        result = sim2real.evaluate_task(
            model, trials, point_vars, params.seed, params.resamples, params.level,
            params.sim_reference, run_trial, params.sim_trials_per_point, scene_module,
        )
    finally:
        close()
    scores = None
    if model.adaptation:
        _flag_in_sample(model, real, result)
    elif params.adapted:
        from pipeline.adapted import evaluate_adapted

        scores = evaluate_adapted(
            model, trials, result.points, point_vars, adapt_params.settings(), params.seed, params.resamples,
            params.level, params.split_trials, params.curve_repeats,
        )
        result.summary["adapted"] = scores.summary
        for robot, e in scores.summary.items():
            lo = e.get("leave_one_point_out")
            if lo:
                lines.append(f"{task} {robot}: adapted, leave one point out {lo['value']:.3f} [{lo['ci_low']:.3f}, "
                             f"{lo['ci_high']:.3f}] (simulation only {lo['sim_only']:.3f}, noise ceiling {lo['noise_ceiling']:.3f})")
            sp = e.get("split_by_iteration")
            if sp:
                lines.append(f"{task} {robot}: adapted, split by iteration (first {params.split_trials} adapt) "
                             f"{sp['value']:.3f} [{sp['ci_low']:.3f}, {sp['ci_high']:.3f}] (simulation only "
                             f"{sp['sim_only']['value']:.3f} on the same trials)")
    out["warnings"] = list(result.warnings)
    entry = dict(result.summary)
    entry["point_variables"] = result.point_vars  # a sequence task: every planned offset
    entry["warnings"] = result.warnings
    out["entry"] = entry
    for robot, fig in result.summary["accuracy"].items():
        lines.append(f"{task} {robot}: sim2real accuracy {fig['value']:.3f} "
                     f"[{fig['ci_low']:.3f}, {fig['ci_high']:.3f}] over {fig['points']} points, {fig['trials']} trials")
    for pair, fig in result.summary["correspondence"].items():
        lines.append(f"{task} {pair}: correspondence {fig['value']:.3f} [{fig['ci_low']:.3f}, {fig['ci_high']:.3f}] "
                     f"over {fig['points']} shared points")
    if "model_vs_sim" in result.summary:
        fig = result.summary["model_vs_sim"]
        what = "fresh simulated" if params.sim_reference == "resimulate" else "the table's simulated"
        lines.append(f"{task}: model vs {what} trials at the points {fig['value']:.3f} "
                     f"[{fig['ci_low']:.3f}, {fig['ci_high']:.3f}]")
    if plots is not None:
        from pipeline.plots import plot_learning_curve, write_task_figures

        for path in write_task_figures(model, result, plots, axes_of(params, model.spec), params.cpt_panels.get(task)):
            lines.append(f"wrote {path}")
        # (An empty curve, a sequence task's, still gets its figure: it says why it is empty.)
        if scores is not None and (len(scores.curve) or not scores.folds):
            lines.append(f"wrote {plot_learning_curve(scores.curve, task, plots / CURVE_PNG.format(task=task))}")
    frame = sim2real.points_csv_frame(result)
    if scores is not None:
        frame = frame.merge(scores.lopo.rename(columns={"p_adapted": "p_adapted_lopo"}),
                            on=["task", "robot", "point"], how="left")
        out["curve"] = scores.curve
    out["frame"] = frame
    return out
