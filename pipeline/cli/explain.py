"""`whyfail explain`: why did a trial fail, and what would have worked?

One query:   whyfail explain models/<task> NAME=VALUE ... [--json]
The stage:   whyfail explain TASK [TASK ...] [--metrics DIR]  (python stages/explain.py ...)
             models/<task> + data/<task>/trials.parquet -> explanations/<task>.parquet, .jsonl,
             and, only with --metrics, DIR/explain_<task>.json (failures, explained)
(Whether advice prevents failures is the prevent stage's question: whyfail prevent.)
"""

from __future__ import annotations

import argparse
import json
import logging
import re
import sys
from pathlib import Path
from typing import Any

from pipeline import schema
from pipeline.atomic import write_text
from pipeline.cli import lazy_models
from pipeline.errors import ModelError, ParamsError, QueryError, TableError
from pipeline.tasks import list_tasks, task_defaults

HELP = "explain failures: the closest successful parametrization and a sentence (one query, or every failed trial)"
log = logging.getLogger("whyfail.explain")

MODELS_DIR = "models"
DATA_DIR = "data"
METRICS_NAME = "explain_{task}.json"


def _models() -> dict[str, type]:
    """The params models of `whyfail explain`, built on first use: `whyfail explain --help`
    imports no pydantic (the module `__getattr__` below)."""
    from pydantic import Field, field_validator
    from pipeline.explain.search import SearchSettings as D  # the search's defaults: one place
    from pipeline.params import StrictModel

    class Validity(StrictModel):
        per_action: int = Field(100, ge=0)
        plans: int = Field(600, ge=0)
        seed: int = 0
        profiles: list[str] = Field(default_factory=lambda: ["default", "reality-gap"])

    class Params(StrictModel):
        """The `explain` section of params.yaml (also read by `whyfail predict`)."""

        # Success threshold: a solution has P(outcome in X_goal | do(solution)) > epsilon.
        epsilon: float = Field(D.epsilon, gt=0, lt=1)
        # Per task, a threshold in place of `epsilon` (docs/explain.md, explanation validity).
        # Default: the task folders' `defaults.explain.epsilon`.
        task_epsilon: dict[str, float] = Field(default_factory=lambda: task_defaults("explain", "epsilon"))
        # A solution's outcome-parent configuration needs at least this many training rows.
        min_support: int = Field(D.min_support, ge=0)
        # Search limit: most single-interval steps from the failure, and most nodes generated.
        max_changes: int = Field(D.max_changes, ge=1)
        max_nodes: int = Field(D.max_nodes, ge=1)
        # Variables tried first, per task (the others follow in spec order): decides which of
        # several minimal solutions is "the" closest one (Table I, Example 2). Default: each task
        # folder's `defaults.explain.priority`.
        priority: dict[str, list[str]] = Field(default_factory=lambda: task_defaults("explain", "priority"))
        # Which records keep their search tree: all | reviewable (real trials and simulated trials
        # with a recorded trajectory) | none.
        trees: str = "reviewable"
        # Explanation validity (pipeline/explain/validity.py): per physics profile, up to
        # `per_action` explained failures per failed action are re-simulated with their change
        # and the same random numbers; `default` takes the table's failed trials, another
        # profile `plans` fresh plans run in it. per_action 0: not measured.
        validity: Validity = Field(default_factory=Validity)

        @field_validator("trees")
        @classmethod
        def _trees(cls, v: str) -> str:
            from pipeline.explain.batch import TREE_MODES

            if v not in TREE_MODES:
                raise ValueError(f"trees must be one of {', '.join(TREE_MODES)}")
            return v

    return {"Params": Params, "Validity": Validity}


__getattr__ = lazy_models(__name__, _models, "Params", "Validity")


def search_settings(params: Params, spec) -> "Any":
    """The SearchSettings of `spec`'s task; ParamsError for a priority name not in the spec."""
    from pipeline.explain.search import SearchSettings

    priority = params.priority.get(spec.name, [])
    unknown = [v for v in priority if v not in spec.variable_names]
    if unknown:
        raise ParamsError(
            f"explain.priority.{spec.name}: unknown variable(s) {', '.join(unknown)}; "
            f"valid: {', '.join(v.name for v in spec.model_variables)}"
        )
    eps = getattr(params, "task_epsilon", {}).get(spec.name, params.epsilon)  # (advise params have none)
    if not 0.0 < eps < 1.0:
        raise ParamsError(f"explain.task_epsilon.{spec.name}: {eps} is not in (0, 1)")
    return SearchSettings(
        epsilon=eps,
        min_support=params.min_support,
        max_changes=params.max_changes,
        max_nodes=params.max_nodes,
        priority=tuple(priority),
        # A sequence task: an earlier action is blamed only when needed (SearchSettings).
        fewest_variables=bool(spec.actions),
    )


def add_query_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of text")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "targets",
        nargs="*",
        metavar="MODEL|TASK [NAME=VALUE ...]",
        help="a model folder (or task name, meaning models/TASK) and the failure's values "
        "(metres, categories); without values: explain every failed trial of each task "
        f"({', '.join(list_tasks())}; default: all)",
    )
    add_query_arguments(parser)
    parser.add_argument("--trials", metavar="FILE", help="trials table (default: data/TASK/trials.parquet)")
    parser.add_argument("--out", metavar="FILE", help="output .parquet (default: explanations/TASK.parquet; .jsonl beside it)")
    parser.add_argument("--metrics", metavar="DIR", help=f"also write DIR/{METRICS_NAME} per task (failures, explained); default: none")
    parser.add_argument("--workers", type=int, default=0, metavar="W",
                        help="processes explaining a task's failures in parts (0: all cores); the outputs do not depend on it")
    # Accepted for older scripts; explain no longer re-simulates (see whyfail prevent).
    parser.add_argument("--no-closed-loop", action="store_true", help=argparse.SUPPRESS)


# -- shared by explain and predict ------------------------------------------------------
def split_targets(targets: list[str]) -> tuple[list[str], list[str]]:
    """(model folders or task names, NAME=VALUE items)."""
    items = [t for t in targets if "=" in t]
    places = [t for t in targets if "=" not in t]
    return places, items


def model_dir(place: str) -> Path:
    """A model folder; models/<task> for a task name, models/<task>@<robot> for an adapted
    model's name. ModelError saying how to build it when the folder does not exist."""
    path = Path(place)
    if path.is_dir():
        return path
    task, _, robot = path.name.partition("@")
    if len(path.parts) == 1 and task in list_tasks():
        path = Path(MODELS_DIR) / place
        if path.is_dir():
            return path
    if task not in list_tasks():
        raise ModelError(f"no model at {place}: not a folder, and {task!r} is not a task "
                         f"(tasks: {', '.join(list_tasks())}; an adapted model: <task>@<robot>)")
    if robot:
        how = (f"'dvc repro adapt@{task}-{robot}' (a stage of dvc.yaml's adapt) or 'whyfail adapt models/{task} "
               f"recordings/real/{task}/<sheet>.mcap --robot {robot} --out {path}'")
    else:
        how = (f"'dvc repro learn@{task}' or 'whyfail learn data/{task}/trials.parquet --task {task} --out {path}'")
    raise ModelError(f"no model at {path}: build it with {how}")


def load_model(place: str):
    from pipeline.causal.model import CausalModel

    return CausalModel.load(model_dir(place))


def query_record(place: str, items: list[str], params: Params) -> tuple[Any, dict[str, Any]]:
    """Load the model, check the values, search: (model, explanation record)."""
    from pipeline.explain.query import check_complete, parse_assignments
    from pipeline.explain.records import explanation_record
    from pipeline.explain.search import Explainer

    from pipeline.explain.actions import given_conditions, p_sequence

    m = load_model(place)
    values = parse_assignments(m.spec, items)
    check_complete(m.spec, values, m.parents(m.outcome))
    ex = Explainer(m, search_settings(params, m.spec))
    rec = dict(explanation_record(ex, values))
    parents = m.parents(m.outcome)
    if all(p in rec["intervals"] for p in parents):
        config = {p: rec["intervals"][p] for p in parents}
        if m.support(m.outcome, config) == 0:
            from pipeline.advise import no_support_sentence

            # A cell never seen in training: its P is a placeholder, not an answer.
            rec["p_now"] = None
            rec["sentence"] = no_support_sentence(m, config) + (" " + rec["sentence"] if rec["found"] else "")
    if m.spec.actions:
        # A sequence task's query: the earlier outcomes it gives are conditions (said so), and
        # the plan's own chance, action by action, never above its first action's.
        rec["conditions"] = given_conditions(m.spec, values)
        states, _ = m.to_states(values)
        rec["p_sequence"] = dict(p_sequence(m, states)) or None
    return m, rec


_LABEL = re.compile(r"(\S+): ([\[(][^\]]*\])")


def interval_text(m, var: str, state: str) -> str:
    """'(0.6, 1.8] cm' for an interval state, '' for a category."""
    if var not in m.intervals:
        return ""
    iv = m.intervals[var]
    spans = dict(_LABEL.findall(iv.describe()))
    return f"{spans.get(state, '?')} {iv.printed_unit}"


def _states_line(m, states: dict[str, str], base: dict[str, str] | None = None) -> str:
    parts = []
    for v, s in states.items():
        mark = "*" if base is not None and base.get(v) != s else ""
        parts.append(f"{v}={s}{mark}")
    return " ".join(parts)


def format_record(m, rec: dict[str, Any], epsilon: float) -> str:
    """The human-readable form of an explanation record."""
    lines = [f"task {rec['task']}: P({m.outcome} in X_goal), epsilon {epsilon:g}"]
    lines.append(f"  {'variable':<14}{'value':>12}  {'interval':<9}range")
    for v, s in rec["intervals"].items():
        x = rec["values"][v]
        shown = f"{x:g}" if isinstance(x, float) else str(x)
        unit = m.spec.variable(v).unit
        flag = "  (outside the trained range)" if v in rec["outside_range"] else ""
        lines.append(f"  {v:<14}{shown + (' ' + unit if unit else ''):>12}  {s:<9}{interval_text(m, v, s)}{flag}")
    lines.append("P(success) now: " + ("no support" if rec["p_now"] is None else f"{rec['p_now']:.3f}"))
    if rec.get("conditions"):
        lines.append("  given as conditions (not predicted): "
                     + ", ".join(f"{k} = {v}" for k, v in rec["conditions"].items()))
    if rec.get("p_sequence"):
        seq = rec["p_sequence"]
        parts = " x ".join(f"P({k}) {p:.3f}" for k, p in seq.items() if k != "all")
        lines.append(f"P(the whole plan succeeds, each action given the earlier ones stood): {seq['all']:.3f} = {parts}")
    if rec["found"]:
        lines.append(
            f"closest solution: {_states_line(m, rec['solution_intervals'], rec['intervals'])}"
            f"  P = {rec['p_solution']:.3f}  (changed: {', '.join(rec['changed'])})"
        )
        for v in rec["changed"]:
            s = rec["solution_intervals"][v]
            lines.append(f"  {v}: {rec['intervals'][v]} -> {s} {interval_text(m, v, s)}".rstrip())
    lines.append(rec["sentence"])
    if rec["other_solutions"]:
        lines.append("other minimal solutions:")
        for o in rec["other_solutions"]:
            lines.append(f"  {_states_line(m, o['intervals'], rec['intervals'])}  P = {o['p']:.3f}  {o['sentence']}")
    lines.append(f"search: {len(rec['tree'])} nodes, {rec['nodes_expanded']} expanded, {rec['search_ms']:.2f} ms")
    return "\n".join(lines)


def print_json(obj: Any) -> None:
    from pipeline.explain.records import record_json

    sys.stdout.write(record_json(obj) + "\n")


# -- the command -------------------------------------------------------------------------
def run(args: argparse.Namespace, params: Params) -> int:
    places, items = split_targets(args.targets)
    if items:
        if len(places) != 1:
            raise QueryError(
                f"a query names one model folder (or task) before its values, got {len(places)}: {places or 'none'}"
            )
        m, rec = query_record(places[0], items, params)
        if args.json:
            print_json(rec)
        else:
            print(format_record(m, rec, search_settings(params, m.spec).epsilon))
        return 0
    return run_stage(args, params, places or list_tasks())


# Records per Parquet row group of the explanations, and per part given to a worker.
BATCH_ROWS = 5000
# Parts a task needs before it goes to worker processes: a worker's start (imports, the
# model, its own caches) costs a few CPU-s; the cube task's 14,865 failures (3 parts) took
# 8.1 CPU-s in one process and 13.8 on two.
MIN_PARTS = 8


def run_stage(args: argparse.Namespace, params: Params, places: list[str]) -> int:
    """Explain every failed trial of each task; write only the outputs named (or defaulted).
    With more than one worker, a task of at least MIN_PARTS parts of BATCH_ROWS failures is
    explained on a pool of worker processes (pipeline/explain/parts.py): the same bytes."""
    import contextlib
    import os

    import pandas as pd

    from pipeline.explain.batch import explain_failures, failed_trials, failure_columns
    from pipeline.explain.records import explanation_paths, write_explanations
    from pipeline.explain.search import Explainer
    from pipeline.progress import progress, track
    from pipeline.provenance import write_provenance

    if (args.trials or args.out) and len(places) != 1:
        raise ParamsError("--trials and --out name the files of one task; give one model folder or task")
    workers = getattr(args, "workers", 1)
    if workers < 0:
        raise ParamsError(f"--workers {workers}: must be 0 (all cores) or more")
    workers = workers or os.cpu_count() or 1
    with contextlib.ExitStack() as stack:
        pool = None
        for place in places:
            m = load_model(place)
            spec = m.spec
            trials_path = Path(args.trials or Path(DATA_DIR) / spec.name / schema.TRIALS_FILE)
            if not trials_path.exists():
                raise TableError(f"{trials_path}: trials table not found (run tabulate for {spec.name})")
            df = pd.read_parquet(trials_path)
            for col in ("trial_id", "source", m.outcome):
                if col not in df.columns:
                    raise TableError(f"{trials_path}: no column {col!r}")
            failed = failed_trials(df, m.outcome, spec.outcome.goal)
            settings = search_settings(params, spec)
            if args.out:
                out_parquet = Path(args.out)
                out_jsonl = out_parquet.with_suffix(".jsonl")
            else:
                p, j = explanation_paths(spec.name)
                out_parquet, out_jsonl = Path(p), Path(j)
            # What the counts below need of each record (the rest stays in the worker).
            validity = params.validity.per_action > 0 and bool(params.validity.profiles)
            kept = ("found", "search_ms", *(("intervals", "changed") if spec.actions or validity else ()),
                    *(("trial_id", "solution_intervals") if validity else ()))
            where = f"{trials_path}: "
            desc = f"{spec.name}: explain"
            if workers > 1 and len(failed) > (MIN_PARTS - 1) * BATCH_ROWS:
                from pipeline.explain.parts import explain_in_parts

                if pool is None:
                    pool_size = min(workers, -(-len(failed) // BATCH_ROWS))
                    pool = stack.enter_context(_pool(pool_size))
                rows = failed[failure_columns(m, failed)]
                log.info("%s: %d failures in %d parts on %d worker processes", spec.name, len(failed),
                         -(-len(failed) // BATCH_ROWS), pool_size)
                with progress(len(failed), desc, "failure") as advance:
                    records = explain_in_parts(pool, str(model_dir(place).resolve()), spec, settings, params.trees,
                                               rows, out_parquet, out_jsonl, BATCH_ROWS, kept, where, advance)
            else:
                ex = Explainer(m, settings)
                batch = track(explain_failures(ex, failed, params.trees), len(failed), desc, "failure")
                records = write_explanations(spec, batch, out_parquet, out_jsonl, BATCH_ROWS, kept, where)
            found = sum(r["found"] for r in records)
            ms = sorted(r["search_ms"] for r in records)
            write_provenance(out_parquet.with_suffix(""), "explain", {
                "failures": len(records),
                "search_ms": {
                    "total": round(sum(ms), 3),
                    "median": ms[len(ms) // 2] if ms else None,
                    "p99": ms[min(len(ms) - 1, int(0.99 * len(ms)))] if ms else None,
                    "max": ms[-1] if ms else None,
                },
            })
            log.info(
                "%s: %d failed trials of %d, %d explained (P > %g), %d without a solution, median search %.3f ms -> %s",
                spec.name, len(records), len(df), found, settings.epsilon, len(records) - found,
                ms[len(ms) // 2] if ms else 0.0, out_parquet,
            )
            if args.metrics:
                # Deterministic numbers only (a DVC metric): no timings. One file per task.
                path = Path(args.metrics) / METRICS_NAME.format(task=spec.name)
                figures = {"failures": len(records), "explained": found}
                if spec.actions:
                    from pipeline.explain.actions import action_counts

                    figures.update(action_counts(spec, records))
                if validity:
                    from pipeline.explain.validity import measure_validity

                    v = params.validity
                    figures["validity"] = measure_validity(m, settings, failed, records, v.per_action, v.plans,
                                                           v.seed, v.profiles)
                write_text(path, json.dumps(figures, indent=2, sort_keys=True) + "\n")
    return 0


def _pool(workers: int):
    """The explain stage's pool (pipeline.workers.Pool): its workers wait from one task to the
    next, keeping their Explainers."""
    from pipeline.workers import Pool

    return Pool(workers, keep_idle=True)
