"""`whyfail ingest SHEET... --out recordings/real/<task>/`: operator sheets (+ ROS 2 bags) -> MCAP."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from pipeline.atomic import atomic_path
from pipeline.errors import SheetError, WhyfailError
from pipeline.params import StrictModel

HELP = "validate operator sheets of real trials (and their ROS 2 bags) and write them as MCAP recordings"
log = logging.getLogger("whyfail.ingest")


class Params(StrictModel):
    # TF frame that is the world frame of the task in the bags.
    world_frame: str = "world"
    # Per task: body -> TF frame id in the bags (bodies not listed: their own name).
    frames: dict[str, dict[str, str]] = {}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("sheets", nargs="+", help="operator sheets (CSV), one row a trial")
    parser.add_argument("--out", required=True, help="output folder, e.g. recordings/real/cube_stacking/")


def run(args: argparse.Namespace, params: Params) -> int:
    from pipeline.ingest import check_against_ingested, ingested_outcomes, parse_sheet, write_sheet

    out = Path(args.out)
    ingested = ingested_outcomes(out)
    sheets, errors = [], []
    names: dict[str, str] = {}
    for path in args.sheets:
        try:
            sheet = parse_sheet(path, params.frames, params.world_frame)
            if sheet.output_name in names:
                raise SheetError(path, [(0, "", f"has the same file name as {names[sheet.output_name]}: both would write {sheet.output_name}")])
            names[sheet.output_name] = path
            check_against_ingested(sheet, ingested)
            # Later sheets of this run must not repeat this one's trials.
            for rt in sheet.trials:
                ingested.setdefault(rt.trial["trial_id"], (rt.trial[sheet.spec.outcome.name], sheet.output_name))
            sheets.append(sheet)
        except SheetError as e:
            errors.append(e)
    if errors:
        # All sheets are checked before anything is written: one bad sheet writes nothing.
        raise errors[0] if len(errors) == 1 else WhyfailError("\n".join(str(e) for e in errors))
    for sheet in sheets:
        with atomic_path(out / sheet.output_name) as tmp:
            with open(tmp, "wb") as f:
                write_sheet(f, sheet)
        bags = sum(1 for rt in sheet.trials if rt.trajectory is not None)
        log.info("%s: %d %s trials (%d with a bag) -> %s", sheet.path, len(sheet.trials), sheet.spec.name, bags, out / sheet.output_name)
    return 0
