"""A digest of what an .rrd file holds, the same for two runs that logged the same data.

rerun 0.41 stamps every row, chunk and log message with a TUID (time since the epoch plus a
per-thread random increment, `re_tuid::Tuid::new`), and the Python SDK offers no way to seed
them; the blueprint store gets a random recording id. So two reviews of the same data are
different bytes with the same content. The review stage therefore writes, beside
`review/<task>.rrd`, `review/<task>.rrd.digest.json`: a SHA-256 over the decoded content
(store kind and application/recording id, then every row as canonical JSON: entity path,
static flag, each column's values; the row ids, log times and the blueprint's UUIDs left
out; rows sorted, so how rerun batched them into chunks does not matter), plus counts. DVC tracks the digest, not
the .rrd, so `dvc.lock` is the same in every clone; the .rrd stays the viewer's file,
git-ignored.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

from pipeline.atomic import atomic_path
from pipeline.errors import WhyfailError

DIGEST_SUFFIX = ".digest.json"
ROW_ID = "rerun.controls.RowId"


class RrdError(WhyfailError):
    """An .rrd file that cannot be read."""


# Columns that hold what rerun stamps per run (row ids, log time, the recording's start
# time, blueprint UUID links).
_RUN_COLUMNS = {ROW_ID, "log_time", "log_tick", "RecordingInfo:start_time", "ContainerBlueprint:contents", "ContainerBlueprint:active_tab",
                "ViewportBlueprint:root_container", "ViewportBlueprint:maximized"}


def _rows(chunk, blueprint: bool) -> list[str]:
    """One canonical JSON line per row of a chunk: entity path (not for blueprints, whose
    paths are UUIDs), static flag, every other column's value (nulls left out)."""
    rb = chunk.to_record_batch()
    names = [n for n in rb.schema.names if n not in _RUN_COLUMNS]
    cols = {n: rb.column(n).to_pylist() for n in names}
    out = []
    for i in range(rb.num_rows):
        row = {n: cols[n][i] for n in names if cols[n][i] is not None}
        if not blueprint:
            row["entity"] = str(chunk.entity_path)
        row["static"] = bool(chunk.is_static)
        out.append(json.dumps(row, sort_keys=True, default=str))
    return out


def rrd_content(path: str | Path) -> dict[str, Any]:
    """Digest and counts of the recording (and blueprint) stores of an .rrd file: a SHA-256
    over the sorted canonical rows of each store (so neither the ids rerun generates nor how
    it happened to batch rows into chunks changes it)."""
    from rerun.chunk import RrdReader

    if not Path(path).is_file():
        raise RrdError(f"{path}: .rrd file not found")
    try:
        reader = RrdReader(str(path))
        stores = [("recording", e) for e in reader.recordings()] + [("blueprint", e) for e in reader.blueprints()]
        h = hashlib.sha256()
        out: dict[str, Any] = {"recordings": [], "rows": 0, "entities": 0, "blueprint_rows": 0}
        entities: set[str] = set()
        for kind, entry in stores:
            rows: list[str] = []
            for c in reader.stream(store=entry):
                rows += _rows(c, blueprint=kind == "blueprint")
                if kind == "recording":
                    entities.add(str(c.entity_path))
            head = [kind, entry.application_id] + ([entry.recording_id] if kind == "recording" else [])
            h.update(("\0".join(head) + "\n").encode())
            for r in sorted(rows):
                h.update(r.encode() + b"\n")
            if kind == "recording":
                out["recordings"].append(entry.recording_id)
                out["rows"] += len(rows)
            else:
                out["blueprint_rows"] += len(rows)
    except (OSError, ValueError, RuntimeError) as e:  # rerun's decoding errors
        raise RrdError(f"{path}: not a readable .rrd file: {e}") from None
    out["entities"] = len(entities)
    out["sha256"] = h.hexdigest()
    return out


def write_digest(rrd: str | Path) -> Path:
    """Write `<rrd>.digest.json` beside the file (atomically); returns its path."""
    rrd = Path(rrd)
    path = rrd.with_name(rrd.name + DIGEST_SUFFIX)
    body = {"rrd": rrd.name, **rrd_content(rrd)}
    with atomic_path(path, DIGEST_SUFFIX) as tmp:
        tmp.write_text(json.dumps(body, indent=2, sort_keys=True) + "\n")
    return path


def main(argv: list[str] | None = None) -> int:
    """`python -m pipeline.review.digest FILE.rrd...`: write each file's digest beside it."""
    import sys

    paths = sys.argv[1:] if argv is None else argv
    if not paths:
        print("usage: python -m pipeline.review.digest FILE.rrd...", file=sys.stderr)
        return 2
    try:
        for p in paths:
            print(f"{p}: {json.loads(write_digest(p).read_text())['sha256']}")
    except WhyfailError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
