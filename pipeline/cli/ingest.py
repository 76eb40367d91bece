"""`whyfail ingest SHEET... --out recordings/real/<task>/`: operator sheets (+ ROS 2 bags) -> MCAP."""

from __future__ import annotations

import argparse
import logging
import os
from pathlib import Path

from pipeline import schema
from pipeline.atomic import atomic_path
from pipeline.cli import lazy_models
from pipeline.errors import SheetError, WhyfailError

HELP = "validate operator sheets of real trials (and their ROS 2 bags) and write them as MCAP recordings"
log = logging.getLogger("whyfail.ingest")


def _models() -> dict[str, type]:
    """The params models of `whyfail ingest`, built on first use: `whyfail ingest --help`
    imports no pydantic (the module `__getattr__` below)."""
    from pipeline.params import StrictModel

    class Params(StrictModel):
        # TF frame that is the world frame of the task in the bags.
        world_frame: str = "world"
        # Per task: body -> TF frame id in the bags (bodies not listed: their own name).
        frames: dict[str, dict[str, str]] = {}

    return {"Params": Params}


__getattr__ = lazy_models(__name__, _models, "Params")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("sheets", nargs="+", help="operator sheets (CSV), one row a trial; name them <robot>-<date>.csv")
    parser.add_argument("--out", required=True, help="output folder, e.g. recordings/real/<task>/")
    parser.add_argument(
        "--allow-missing", action="append", default=[], metavar="VAR",
        help="a model variable the sheets have no column for (not recorded: stored as missing); "
             "repeat it or give a comma-separated list",
    )
    parser.add_argument("--overwrite", action="store_true", help="replace outputs written from another sheet, and outcomes a sheet corrects")


def _sheet_ref(sheet_path: str | Path, out: Path) -> str:
    """The sheet's path relative to the output folder, as the MCAP metadata records it."""
    return Path(os.path.relpath(Path(sheet_path).resolve(), out.resolve())).as_posix()


def run(args: argparse.Namespace, params: Params) -> int:
    from pipeline.ingest import check_against_ingested, check_output, ingested_outcomes, parse_sheet, write_sheet
    from pipeline.recording.reader import read_metadata

    out = Path(args.out)
    allow = tuple(v.strip() for item in args.allow_missing for v in item.split(",") if v.strip())
    ingested = ingested_outcomes(out)
    sheets, errors = [], []
    names: dict[str, str] = {}
    corrected: list[str] = []
    for path in args.sheets:
        try:
            sheet = parse_sheet(path, params.frames, params.world_frame, allow_missing=allow)
            if sheet.output_name in names:
                raise SheetError(path, [(0, "", f"has the same file name as {names[sheet.output_name]}: both would write {sheet.output_name}")])
            names[sheet.output_name] = path
            for line in check_against_ingested(sheet, ingested, overwrite=args.overwrite):
                corrected.append(f"{path}: {line}")
            target = out / sheet.output_name
            if target.exists() and not args.overwrite:
                own = {tid for tid, (_, f) in ingested.items() if f == sheet.output_name}
                check_output(sheet, _sheet_ref(path, out), read_metadata(target).get(schema.RUN_METADATA, {}), own)
            # Later sheets of this run must not repeat this one's trials.
            for rt in sheet.trials:
                ingested.setdefault(rt.trial["trial_id"], (rt.trial[sheet.spec.outcome.name], sheet.output_name))
            sheets.append(sheet)
        except SheetError as e:
            errors.append(e)
    if errors:
        # All sheets are checked before anything is written: one bad sheet writes nothing.
        raise errors[0] if len(errors) == 1 else WhyfailError("\n".join(str(e) for e in errors))
    for line in corrected:
        log.warning("outcome corrected (--overwrite): %s", line)
    for sheet in sheets:
        for warning in sheet.warnings:
            log.warning("%s: %s", sheet.path, warning)
        with atomic_path(out / sheet.output_name) as tmp:
            with open(tmp, "wb") as f:
                write_sheet(f, sheet, _sheet_ref(sheet.path, out))
        bags = sum(1 for rt in sheet.trials if rt.trajectory is not None)
        log.info("%s: %d %s trials (%d with a bag) -> %s", sheet.path, len(sheet.trials), sheet.spec.name, bags, out / sheet.output_name)
    return 0
