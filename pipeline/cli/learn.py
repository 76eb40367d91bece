"""`whyfail learn data/<task>/trials.parquet --task TASK --out models/<task>/`: the causal
Bayesian network of a task from its simulated trials (intervals, Grow-Shrink, CPTs, k-fold CV)."""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

from pipeline.atomic import atomic_dir, write_text
from pipeline.cli import lazy_models
from pipeline.errors import TableError
from pipeline.progress import progress
from pipeline.tasks import load_task

HELP = "learn the causal Bayesian network of a task from its simulated trials"
log = logging.getLogger("whyfail.learn")


def _models() -> dict[str, type]:
    """The params models of `whyfail learn`, built on first use: `whyfail learn --help`
    imports no pydantic (the module `__getattr__` below)."""
    from pydantic import Field
    from pipeline.causal.params import LearnParams
    from pipeline.params import StrictModel

    class Params(StrictModel):
        # Per task name: how its network is learned (a task not listed uses the defaults).
        tasks: dict[str, LearnParams] = Field(default_factory=dict)

    return {"Params": Params}


__getattr__ = lazy_models(__name__, _models, "Params")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("trials", help="trials table, e.g. data/<task>/trials.parquet")
    parser.add_argument("--task", help="task name (default: the table's task metadata)")
    parser.add_argument("--out", required=True, help="model folder, e.g. models/<task>/")
    parser.add_argument("--metrics", help="also write the CV metrics JSON here, e.g. metrics/learn_<task>.json")


def _task_of(path: Path) -> str:
    import pyarrow.parquet as pq

    try:
        meta = pq.read_schema(path).metadata or {}
    except FileNotFoundError:
        raise TableError(f"{path}: trials table not found") from None
    except Exception as e:
        raise TableError(f"{path}: not a readable Parquet file: {e}") from None
    task = meta.get(b"task")
    if not task:
        raise TableError(f"{path}: no task in the table's metadata: pass --task")
    return task.decode()


def _row_count(path: Path) -> int:
    import pyarrow.parquet as pq

    return pq.ParquetFile(path).metadata.num_rows


def _variant_counts(path: Path, spec, model, p):
    """Per physics variant, the outcome nodes' counts per parent cell (pipeline/explain/robust.py),
    when the table records each trial's physics variant (a run over a physics family)."""
    import pyarrow.parquet as pq
    from pipeline.explain.robust import VARIANT_COLUMN, variant_counts

    names = pq.ParquetFile(path).schema_arrow.names
    if VARIANT_COLUMN not in names:
        return None
    cols = [c for c in ["trial_id", "source", VARIANT_COLUMN, *spec.model_nodes] if c in names]
    return variant_counts(pq.read_table(path, columns=cols).to_pandas(), model, p)


def run(args: argparse.Namespace, params: Params) -> int:
    # Imported here, after the arguments are parsed: numpy, pyarrow, scipy and matplotlib
    # cost seconds, and `whyfail learn --help` needs none of them.
    from pipeline.causal.cv import cross_validate, cv_metrics
    from pipeline.causal.data import check_columns, encode_table, parquet_source, trial_id_reader
    from pipeline.causal.model import CV_FILE, DAG_PNG_FILE, fit_encoded
    from pipeline.causal.params import LearnParams
    from pipeline.causal.plot import write_dag_png

    path = Path(args.trials)
    spec = load_task(args.task or _task_of(path))
    p = params.tasks.get(spec.name, LearnParams())
    p.check_against(spec, f"learn.tasks.{spec.name}")
    source, names = parquet_source(path, ["source", *spec.model_nodes], p.batch_size)
    check_columns(spec, names, str(path))
    rows = _row_count(path)
    with progress(rows, f"{spec.name}: read", "row") as advance:
        def counted():
            for batch in source():
                yield batch
                advance(batch.num_rows)

        enc = encode_table(counted, spec, p, str(path), trial_id_at=trial_id_reader(path))
    model = fit_encoded(enc, spec, p)
    report = None
    if p.cv.folds:
        with progress(p.cv.folds, f"{spec.name}: {p.cv.folds}-fold CV", "fold") as advance:
            report = cross_validate(enc, spec, p, model, progress=advance)
    model.variant_counts = _variant_counts(path, spec, model, p)
    with atomic_dir(args.out) as tmp:
        model.save(tmp)
        write_dag_png(tmp / DAG_PNG_FILE, model.nodes, model.edges, model.arc_origin, model.outcome, f"{spec.name}: learned DAG")
        if report is not None:
            (tmp / CV_FILE).write_text(json.dumps(report, indent=2, allow_nan=False) + "\n")
    if args.metrics:
        metrics = cv_metrics(report, model) if report else {"n_rows": enc.n_rows, "n_arcs": len(model.edges)}
        write_text(args.metrics, json.dumps(metrics, indent=2, allow_nan=False) + "\n")
    log.info("%s: %d sim rows (%d dropped for missing values) -> %s", spec.name, enc.n_rows, enc.n_dropped, args.out)
    log.info("arcs: %s", ", ".join(f"{a}->{b}" for a, b in model.edges) or "none")
    for iv in model.intervals.values():
        log.info("%s (%s): %s", iv.name, iv.printed_unit, iv.describe())
    if report:
        pred, logl, bdeu = (report["loss"][k] for k in ("pred", "logl", "logl_bdeu"))
        log.info(
            "%d-fold CV: pred loss %.5f (sd %.5f); %s%s.",
            report["folds"], pred["mean"], pred["sd"] or 0.0,
            f"the MLE log loss is infinite in some folds (a held-out trial had probability 0), the BDeu log loss is {bdeu['mean']:.4f} nats/row"
            if logl["mean"] is None else f"log loss {logl['mean']:.4f} nats/row (BDeu {bdeu['mean']:.4f})",
            f"; {report['fold_arbitrary_orientations']} fold arc(s) oriented as the model" if report["fold_arbitrary_orientations"] else "",
        )
    return 0
