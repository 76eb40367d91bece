"""`whyfail tabulate RECORDINGS... --out data/<task>/`: MCAP recordings -> Parquet tables."""

from __future__ import annotations

import argparse
import json
import logging
import os
from pathlib import Path

from pipeline import schema
from pipeline.atomic import atomic_path, write_text
from pipeline.cli import lazy_models
from pipeline.errors import ParamsError, RecordingError
from pipeline.progress import progress

# With --workers 0, recordings smaller than this in all are read in this process: starting a
# worker (a Python with pyarrow) costs about a second, the work of this many bytes about two.
POOL_MIN_BYTES = 8_000_000

HELP = "turn MCAP recordings (sim and real, one task) into trials.parquet and trajectories.parquet"
log = logging.getLogger("whyfail.tabulate")


def _models() -> dict[str, type]:
    """The params models of `whyfail tabulate`, built on first use: `whyfail tabulate --help`
    imports no pydantic (the module `__getattr__` below)."""
    from pydantic import Field
    from pipeline.params import StrictModel

    class Params(StrictModel):
        # Rows buffered before a Parquet row group is written (bounds memory).
        batch_rows: int = Field(65536, gt=0)
        # Simulate runs that may share one task's table on purpose (a physics family: several
        # profiles or seeds), task -> [PROFILE/sSEED, ...]; a task not listed takes one run.
        mix: dict[str, list[str]] = {}

    return {"Params": Params}


__getattr__ = lazy_models(__name__, _models, "Params")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recordings", nargs="+", help="MCAP files or folders of them (their *.mcap)")
    parser.add_argument("--out", required=True, help="output folder, e.g. data/<task>/")
    parser.add_argument("--task", help="expected task (default: the task of the first trial)")
    parser.add_argument(
        "--salvage",
        action="store_true",
        help=f"keep the intact chunks of damaged files and write {schema.SALVAGE_REPORT_FILE} saying what was lost",
    )
    parser.add_argument(
        "--partial", action="store_true",
        help="tabulate incomplete simulate runs too (the table's metadata names the missing chunks)",
    )
    parser.add_argument(
        "--mix", nargs="+", metavar="PROFILE/sSEED",
        help="the simulate runs this table holds on purpose, e.g. default/s0 reality-gap/s1 "
             "(default: params tabulate.mix.TASK; else exactly one run)",
    )
    parser.add_argument("--workers", type=int, default=0, metavar="W",
                        help=f"processes decoding files in parallel (0: all cores, or one for under {POOL_MIN_BYTES // 1_000_000} MB "
                        "of recordings); the tables do not depend on it")


def run(args: argparse.Namespace, params: Params) -> int:
    from pipeline.tables import SALVAGE_REPORT_FILE, ParquetSink, find_recordings, tabulate

    if args.workers < 0:
        raise ParamsError(f"--workers {args.workers}: must be 0 (all cores) or more")
    from pipeline.runs import parse_declared

    sources = find_recordings(args.recordings)
    if args.mix:
        mix: list[str] | dict[str, list[str]] = parse_declared(args.mix, "--mix")
    else:
        mix = {t: parse_declared(names, f"tabulate.mix.{t}") for t, names in params.mix.items()}
    workers = min(len(sources), args.workers or os.cpu_count() or 1)
    if not args.workers and sum(s.path.stat().st_size for s in sources) < POOL_MIN_BYTES:
        workers = 1
    out = Path(args.out)
    with atomic_path(out / schema.TRIALS_FILE) as trials_tmp, atomic_path(out / schema.TRAJECTORIES_FILE) as traj_tmp:
        sink = ParquetSink(trials_tmp, traj_tmp)
        try:
            with progress(len(sources), "tabulate", "file") as advance:
                result = tabulate(sources, sink, batch_rows=params.batch_rows, salvage=args.salvage, task=args.task,
                                  progress=advance, workers=workers, partial=args.partial, mix=mix or None)
        except RecordingError as e:
            if "damaged MCAP" in str(e) and not args.salvage:
                raise RecordingError(f"{e}\n(nothing was written; --salvage keeps the intact chunks' trials)") from None
            raise
        finally:
            sink.close()
        report = out / SALVAGE_REPORT_FILE
        if args.salvage:
            write_text(report, json.dumps(result.salvage_report(), indent=2) + "\n")
        else:
            report.unlink(missing_ok=True)  # a report of an earlier run would describe other tables
    damaged = sum(1 for f in result.files if f.damage)
    if result.trials and not _has_real(out / schema.TRIALS_FILE):
        # A task without real trials (none ingested, or no real folder given): learned and
        # explained from simulation alone; sim2real has nothing to score it against.
        log.info("%s: no real trials among %s: the table holds simulation alone", result.task,
                 ", ".join(dict.fromkeys(map(str, args.recordings))))
    log.info(
        "%s: %d trials, %d trajectory rows from %d file(s) on %d worker(s)%s -> %s",
        result.task, result.trials, result.trajectory_rows, len(sources), workers,
        f", {damaged} damaged (salvaged, see {out / SALVAGE_REPORT_FILE})" if damaged else "", out,
    )
    return 0


def _has_real(trials_file: Path) -> bool:
    """Whether the trials table just written holds a real trial (its source column)."""
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    source = pq.read_table(trials_file, columns=["source"]).column("source")
    return bool(pc.any(pc.equal(source.cast("string"), "real")).as_py())
