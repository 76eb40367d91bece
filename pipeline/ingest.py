"""Operator sheets (CSV, one row a trial) -> validated real trials, ready for TrialWriter.

A sheet is accepted whole or rejected whole: every problem is collected with its line number
and column and raised together as one SheetError. Lengths are in metres; a value outside the
variable's `physical_range` (typically centimetres typed as metres) is a problem. A sheet without
a column for a variable of the task's model is refused, naming it, unless the operator says it
was not recorded (`allow_missing`); an empty cell, or an allowed absent column, is stored as
missing (null), never derived or invented (a measured class is not filled in from the category
it follows, for instance). A category contradicting a fixed relation of the spec (`determined_by`) is a
warning listing the rows, not an error: the sheet says what was seen.
"""

from __future__ import annotations

import csv
import hashlib
import io
import math
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any

from pipeline import __version__
from pipeline.errors import RecordingError, SheetError, SpecError
from pipeline.recording.reader import read_recording
from pipeline.recording.writer import TrialWriter
from pipeline.rosbag import read_tf_trajectory
from pipeline.tasks import TaskSpec, list_tasks, load_task, match_category
from pipeline.trajectory import Trajectory

# Columns every sheet must have (plus the task's outcome column).
REQUIRED_COLUMNS = ("trial_id", "task", "robot", "operator", "timestamp")
# Columns a sheet may have besides the task's variables.
OPTIONAL_COLUMNS = ("recording", "notes")
OUTCOME_LABELS = {
    "true": True, "1": True, "yes": True, "success": True,
    "false": False, "0": False, "no": False, "failure": False,
}


@dataclass(frozen=True)
class RealTrial:
    """One validated sheet row: the trial message, and its trajectory when a bag was given."""

    line: int
    trial: dict[str, Any]
    trajectory: Trajectory | None = None
    bag: str | None = None  # the `recording` cell, as written in the sheet


@dataclass(frozen=True)
class Sheet:
    """A validated operator sheet."""

    path: Path
    spec: TaskSpec
    trials: tuple[RealTrial, ...]
    sha256: str
    # Accepted but suspicious: rows that contradict a fixed relation of the spec.
    warnings: tuple[str, ...] = ()

    @property
    def output_name(self) -> str:
        """File name of this sheet's recording in the output folder."""
        return f"{self.path.stem}.mcap"


def action_problems(spec: TaskSpec, values: dict[str, Any]) -> list[tuple[str, str]]:
    """(column, message) for each value a multi-action trial cannot have: any value of an
    action after one that failed or was not attempted (it was not attempted: its outcome is
    `not_attempted` or empty, its variables empty)."""
    from pipeline.tasks import ACTION_SUCCESS, NOT_ATTEMPTED

    out = []
    stopped = None  # (action index, its outcome column, its state) of the first one that did not succeed
    for a in spec.actions:
        state = values.get(a.outcome)
        if stopped is not None:
            i, col, was = stopped
            for v in spec.variables:
                if v.action == a.index and values.get(v.name) is not None and not (v.name == a.outcome and state == NOT_ATTEMPTED):
                    out.append((v.name, f"{values[v.name]!r} given for action {a.index}, but action {i} did not succeed "
                                        f"({col} = {was}): an action after a failed one is not attempted; leave it empty"
                                        f"{' or ' + NOT_ATTEMPTED if v.name == a.outcome else ''}"))
        elif state is not None and state != ACTION_SUCCESS:
            stopped = (a.index, a.outcome, state)
    return out


def _frames(spec: TaskSpec, frames: dict[str, dict[str, str]]) -> dict[str, str]:
    mapping = dict(frames.get(spec.name, {}))
    unknown = set(mapping) - set(spec.bodies)
    if unknown:
        raise SpecError(f"frame mapping for {spec.name}: {sorted(unknown)} are not bodies of the task {list(spec.bodies)}")
    return {b: mapping.get(b, b) for b in spec.bodies}


def _number(v, raw: str) -> tuple[float | None, str | None]:
    try:
        x = float(raw)
    except ValueError:
        unit = f" in {v.unit}" if v.unit and v.unit != "1" else ""
        return None, f"{raw!r} is not a number (write plain numbers{unit}, e.g. 0.02)"
    if not math.isfinite(x):
        return None, f"{raw!r} is not a finite number"
    if v.physical_range is not None:
        lo, hi = v.physical_range
        if not lo <= x <= hi:
            hint = " (a length in centimetres typed as metres?)" if v.unit == "m" else ""
            return None, f"{x:g} {v.unit} is outside the physical range [{lo:g}, {hi:g}] of {v.name}{hint}"
    return x, None


def _category(v, raw: str) -> tuple[str | None, str | None]:
    c = match_category(v.categories, raw)
    if c is not None:
        return c, None
    return None, f"{raw!r} is not one of {', '.join(v.categories)}"


def parse_sheet(
    path: str | Path,
    frames: dict[str, dict[str, str]] | None = None,
    world_frame: str = "world",
    allow_missing: tuple[str, ...] | list[str] = (),
) -> Sheet:
    """Read and validate one operator sheet; SheetError listing every problem otherwise.

    frames: per task, body -> TF frame id in the bags (bodies not listed: their own name).
    allow_missing: model variables the sheet may lack a column for (stored as missing).
    """
    path = Path(path)
    problems: list[tuple[int, str, str]] = []
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise SheetError(path, [(0, "", f"cannot read the sheet: {e.strerror or e}")]) from None
    try:
        text = raw.decode("utf-8-sig")  # a BOM is accepted
    except UnicodeDecodeError as e:
        raise SheetError(path, [(1, "", f"not UTF-8 text: {e}")]) from None
    try:
        numbered = _numbered_rows(text)  # CRLF accepted; blank lines skipped
    except csv.Error as e:
        raise SheetError(path, [(0, "", f"not a readable CSV file: {e}")]) from None
    if not numbered:
        raise SheetError(path, [(1, "", "the sheet is empty (no header, no trials)")])
    header_line, header = numbered[0]
    header = [h.strip() for h in header]
    body = numbered[1:]
    if not body:
        raise SheetError(path, [(header_line, "", "the sheet has a header but no trial rows")])

    # The task: named in every row, one per sheet.
    col = {name: i for i, name in enumerate(header)}
    if "task" not in col:
        raise SheetError(path, [(header_line, "task", "missing required column")])
    tasks = [(ln, r[col["task"]].strip() if col["task"] < len(r) else "") for ln, r in body]
    known = [t for _, t in tasks if t in list_tasks()]
    if not known:
        raise SheetError(
            path, [(ln, "task", f"unknown task {t!r}; valid tasks: {', '.join(list_tasks())}") for ln, t in tasks]
        )
    spec = load_task(known[0])
    outcome = spec.outcome.name
    frame_of = _frames(spec, frames or {})

    allowed = set(REQUIRED_COLUMNS) | set(OPTIONAL_COLUMNS) | set(spec.variable_names) | {outcome}
    for name in header:
        if name not in allowed:
            problems.append((header_line, name, f"unknown column (the {spec.name} sheet columns: {', '.join(sorted(allowed))})"))
    for name in [*REQUIRED_COLUMNS, outcome]:
        if name not in col:
            problems.append((header_line, name, "missing required column"))
    problems += _missing_model_columns(spec, header, header_line, allow_missing)
    seen_names = set()
    for name in header:
        if name in seen_names:
            problems.append((header_line, name, "column appears twice"))
        seen_names.add(name)
    # Rows are still checked when the header has problems, so that every problem is listed.
    present = set(header)

    first_line: dict[str, int] = {}
    trials: list[RealTrial] = []
    for ln, r in body:
        if len(r) != len(header):
            problems.append((ln, "", f"row has {len(r)} cells, the header has {len(header)}"))
            continue
        cell = {name: r[i].strip() for i, name in enumerate(header)}
        for name in [*REQUIRED_COLUMNS, outcome]:
            cell.setdefault(name, "")
        row_problems: list[tuple[int, str, str]] = []

        def bad(column: str, msg: str):
            row_problems.append((ln, column, msg))

        if cell["task"] != spec.name:
            bad("task", f"{cell['task']!r}: every row of a sheet must be the same task ({spec.name!r}, as on line {body[0][0]})"
                if cell["task"] in list_tasks() else f"unknown task {cell['task']!r}; valid tasks: {', '.join(list_tasks())}")
        tid = cell["trial_id"]
        if "trial_id" not in present:
            pass
        elif not tid:
            bad("trial_id", "empty")
        elif tid in first_line:
            bad("trial_id", f"duplicate trial_id {tid!r} (first on line {first_line[tid]})")
        else:
            first_line[tid] = ln
        for name in ("robot", "operator"):
            if not cell[name] and name in present:
                bad(name, "empty")
        ts = cell["timestamp"]
        if "timestamp" not in present:
            pass
        elif not ts:
            bad("timestamp", "empty (ISO 8601 expected, e.g. 2026-12-01T14:03:00Z)")
        else:
            try:
                datetime.fromisoformat(ts)
            except ValueError:
                bad("timestamp", f"{ts!r} is not an ISO 8601 date and time")
        label = cell[outcome].lower()
        if label not in OUTCOME_LABELS and outcome in present:
            bad(outcome, f"{cell[outcome]!r} is not an outcome label (true/false, 1/0, yes/no, success/failure)")
        values: dict[str, Any] = {}
        for v in spec.variables:
            rawv = cell.get(v.name, "")
            if not rawv:
                values[v.name] = None  # not recorded: missing, never invented
                continue
            value, msg = (_number if v.is_continuous else _category)(v, rawv)
            if msg:
                bad(v.name, msg)
            values[v.name] = value
        for column, msg in action_problems(spec, values):
            bad(column, msg)
        trajectory = None
        bag = cell.get("recording") or None
        if bag:
            bag_path = (path.parent / bag)
            if not bag_path.is_file():
                bad("recording", f"{bag!r} does not exist (paths are relative to the sheet's folder)")
            else:
                try:
                    trajectory = read_tf_trajectory(bag_path, frame_of, world_frame)
                except RecordingError as e:
                    bad("recording", str(e))
        problems += row_problems
        if row_problems:
            continue
        trial = {
            "trial_id": tid,
            "task": spec.name,
            "source": "real",
            "robot": cell["robot"],
            "operator": cell["operator"],
            "seed": None,
            "profile": None,
            "timestamp": ts,
            "notes": cell.get("notes") or None,
            "steps": None,
            "sim_seconds": None,
            "capped": None,
            **values,
            outcome: OUTCOME_LABELS[label],
        }
        trials.append(RealTrial(line=ln, trial=trial, trajectory=trajectory, bag=bag))
    if problems:
        raise SheetError(path, problems)
    return Sheet(path=path, spec=spec, trials=tuple(trials), sha256=hashlib.sha256(raw).hexdigest(),
                 warnings=relation_warnings(spec, trials))


def _missing_model_columns(
    spec: TaskSpec, header: list[str], header_line: int, allow_missing
) -> list[tuple[int, str, str]]:
    """Problems for model variables without a column (unless allowed) and bad allow_missing names."""
    out = []
    for name in allow_missing:
        if name not in spec.variable_names:
            out.append((header_line, "", f"--allow-missing {name}: not a variable of {spec.name} ({', '.join(spec.variable_names)})"))
    for v in spec.model_variables:
        if v.name not in header and v.name not in allow_missing:
            out.append((header_line, v.name, f"no column for {v.name}, a variable of the {spec.name} model; add the column "
                        f"(empty cells are missing values), or pass --allow-missing {v.name} if it was not recorded"))
    return out


def relation_warnings(spec: TaskSpec, trials) -> tuple[str, ...]:
    """One warning per `determined_by` relation of the spec that some rows contradict, listing them."""
    out = []
    for v in spec.variables:
        if v.determined_by is None:
            continue
        parent, mapping = v.determined_by
        rows = [
            f"line {rt.line} ({parent} {rt.trial[parent]}, {v.name} {rt.trial[v.name]})"
            for rt in trials
            if rt.trial[v.name] is not None and rt.trial[parent] is not None and mapping[rt.trial[parent]] != rt.trial[v.name]
        ]
        if rows:
            fixed = ", ".join(f"{a} has {b}" for a, b in mapping.items())
            out.append(f"{len(rows)} row(s) contradict the spec's fixed relation of {v.name} to {parent} "
                       f"({fixed}); kept as written: " + "; ".join(rows))
    return tuple(out)


def _numbered_rows(text: str) -> list[tuple[int, list[str]]]:
    """Non-blank CSV rows with the line each starts on, as an editor numbers them (1 = header)."""
    reader = csv.reader(io.StringIO(text, newline=""))
    out = []
    previous = 0
    for row in reader:
        start, previous = previous + 1, reader.line_num
        if any(c.strip() for c in row):
            out.append((start, row))
    return out


def ingested_outcomes(out_dir: str | Path) -> dict[str, tuple[bool, str]]:
    """trial_id -> (outcome, file name) of every trial already in the output folder."""
    out: dict[str, tuple[bool, str]] = {}
    out_dir = Path(out_dir)
    if not out_dir.is_dir():
        return out
    for f in sorted(out_dir.glob("*.mcap")):
        rec = read_recording(f, trajectories=False)
        for t in rec.trials:
            try:
                outcome = t[load_task(t["task"]).outcome.name]
            except (SpecError, KeyError):
                raise RecordingError(f"{f}: trial {t.get('trial_id')!r} has no known task or outcome") from None
            out[t["trial_id"]] = (outcome, f.name)
    return out


def check_against_ingested(
    sheet: Sheet, ingested: dict[str, tuple[bool, str]], overwrite: bool = False
) -> list[str]:
    """SheetError for trials already ingested with another outcome, or from another sheet.

    Trials already in this sheet's own output file with the same outcome are fine: re-ingesting
    a sheet replaces its file with the same trials (idempotent). A trial of its own output
    whose outcome the sheet corrects is refused unless `overwrite`; then the correction
    replaces it, and the corrected rows are returned (one line each, for a warning). A trial
    ingested from another sheet is refused either way (it would be held twice).
    """
    problems = []
    corrected = []
    outcome = sheet.spec.outcome.name
    for rt in sheet.trials:
        tid = rt.trial["trial_id"]
        if tid not in ingested:
            continue
        old, file = ingested[tid]
        if file != sheet.output_name:
            problems.append((rt.line, "trial_id", f"trial {tid!r} was already ingested from another sheet, in {file}"))
        elif old != rt.trial[outcome]:
            change = f"trial {tid!r}: {outcome} {old} in {file}, {rt.trial[outcome]} in this sheet"
            if overwrite:
                corrected.append(f"line {rt.line}: {change}")
            else:
                problems.append((rt.line, outcome, f"{change}; pass --overwrite to replace the ingested outcome"))
    if problems:
        raise SheetError(sheet.path, problems)
    return corrected


def check_output(sheet: Sheet, sheet_ref: str, existing: dict[str, str] | None, existing_trials: set[str]) -> None:
    """SheetError if the output this sheet would replace was written from another sheet.

    sheet_ref: the sheet's path relative to the output folder (as `write_sheet` records it);
    existing: the `whyfail.run` metadata of the output file (None: there is none yet);
    existing_trials: its trial ids. The same content may always be re-ingested; the sheet at
    the same path, edited, may replace its own output if it keeps at least one of its trials.
    A sheet from another path, or at the same path but sharing no trial (a new sheet saved over
    an old one), is another sheet: refused, naming both.
    """
    if existing is None or existing.get("sheet_sha256") == sheet.sha256:
        return
    old = existing.get("sheet")
    out = sheet.output_name
    common = {rt.trial["trial_id"] for rt in sheet.trials} & existing_trials
    if old == sheet_ref and common:
        return
    if old is None:
        why = "it was not written by ingest from a sheet"
    elif old != sheet_ref:
        why = f"it was written from another sheet, {old} (SHA-256 {existing.get('sheet_sha256', '?')[:12]}…)"
    else:
        why = (f"it holds {len(existing_trials)} trials of an earlier sheet at this path (SHA-256 "
               f"{existing.get('sheet_sha256', '?')[:12]}…), none of which this sheet has")
    raise SheetError(sheet.path, [(0, "", f"would replace {out}, but {why}; name sheets <robot>-<date>.csv "
                                          f"so they cannot collide, or pass --overwrite to replace it")])


def write_sheet(stream, sheet: Sheet, sheet_ref: str | None = None) -> None:
    """Write the sheet's trials (and trajectories) to an open binary stream as one MCAP file.

    sheet_ref: how the metadata names the sheet, its path relative to the output folder
    (default: its file name, i.e. a sheet beside its output).
    """
    meta = {
        "source": "real",
        "task": sheet.spec.name,
        "sheet": sheet_ref or sheet.path.name,
        "sheet_sha256": sheet.sha256,
        "whyfail_version": __version__,
        "bags": {rt.trial["trial_id"]: rt.bag for rt in sheet.trials if rt.bag},
    }
    writer = TrialWriter(stream, sheet.spec, meta)
    for rt in sheet.trials:
        writer.write_trial(rt.trial, rt.trajectory)
    writer.finish()


__all__ = [
    "OUTCOME_LABELS", "REQUIRED_COLUMNS", "OPTIONAL_COLUMNS", "RealTrial", "Sheet",
    "parse_sheet", "relation_warnings", "ingested_outcomes", "check_against_ingested", "check_output", "write_sheet",
]
