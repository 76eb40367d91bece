"""What an output folder already holds (resume), its lock, and the check that a run left every
chunk of its plan in it."""

from __future__ import annotations

import contextlib
import fcntl
import json
import logging
import os
import re
import socket
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mcap.exceptions import McapError
from mcap.records import Channel, Message, Metadata
from mcap.stream_reader import StreamReader

from pipeline import schema
from pipeline.errors import FolderLockedError, RecordingError, SimulationError
from pipeline.recording.reader import read_metadata
from pipeline.runs import LOCK_FILE
from pipeline.simulate.plan import RunPlan, _chunk_range

log = logging.getLogger("pipeline.simulate")
_CHUNK_RE = re.compile(r"^chunk-(\d{6})\.mcap$")

@dataclass(frozen=True)
class ChunkCheck:
    """Verdict on one chunk file found in the output folder."""

    index: int
    path: Path
    # complete: holds exactly the expected trials, CRCs valid; damaged: redo it (or remove
    # it if it lies beyond the run); stale: same params but other trials (a run with another
    # trial count): redo it; other: other params or beyond the run, with --overwrite.
    status: str
    reason: str = ""
    trials: int = 0
    successes: int = 0
    capped: int = 0


def scan_trial_messages(path: Path) -> tuple[dict[str, dict[str, str]], list[dict[str, Any]]]:
    """Read one MCAP file end to end, validating every CRC (also of chunks holding only
    trajectories, which an indexed read by topic would skip), and decode only trial messages."""
    metadata: dict[str, dict[str, str]] = {}
    trials: list[dict[str, Any]] = []
    trial_channels: set[int] = set()
    try:
        with open(path, "rb") as f:
            for rec in StreamReader(f, validate_crcs=True).records:
                if isinstance(rec, Message):
                    if rec.channel_id in trial_channels:
                        trials.append(json.loads(rec.data))
                elif isinstance(rec, Channel):
                    if rec.topic == schema.TRIAL_TOPIC:
                        trial_channels.add(rec.id)
                elif isinstance(rec, Metadata):
                    metadata[rec.name] = dict(rec.metadata)
    except (McapError, struct.error, ValueError, OSError, EOFError) as e:
        raise RecordingError(f"{path}: damaged or unreadable MCAP: {type(e).__name__}: {e}") from None
    return metadata, trials


def _differences(found: dict[str, Any], expected: dict[str, Any], prefix: str = "") -> list[str]:
    out = []
    for key in sorted(set(found) | set(expected)):
        a, b = found.get(key), expected.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            out += _differences(a, b, f"{prefix}{key}.")
        elif a != b:
            out.append(f"{prefix}{key}: {a!r} in the file, {b!r} now")
    return out


def check_folder(out_dir: Path, plan: RunPlan, overwrite: bool = False) -> list[ChunkCheck]:
    """Inspect the chunk files already in `out_dir` against `plan`.

    Raises RecordingError if a readable chunk was made with other params (naming the file
    and the differing keys) or lies beyond the plan's trials, unless `overwrite` is set
    (then such chunks are marked for deletion or redoing). Damaged chunks are marked for
    redoing. Returns one ChunkCheck per chunk file.
    """
    checks: list[ChunkCheck] = []
    if not out_dir.exists():
        return checks
    expected_params = plan.content_params()
    fingerprint = plan.fingerprint()
    goal = set(plan.spec.outcome.goal)
    outcome = plan.spec.outcome.name
    for path in sorted(out_dir.glob(schema.CHUNK_GLOB)):
        m = _CHUNK_RE.match(path.name)
        if not m:
            raise RecordingError(f"{path}: not a chunk file name of the form {schema.chunk_name(0)}")
        index = int(m.group(1))
        try:
            meta = read_metadata(path)
        except RecordingError as e:
            checks.append(ChunkCheck(index, path, "damaged", str(e)))
            continue
        run = meta.get(schema.RUN_METADATA, {})
        if run.get("fingerprint") != fingerprint:
            try:
                found = json.loads(run.get("params", "{}"))
            except json.JSONDecodeError:
                found = {}
            diffs = _differences(found, expected_params) or ["fingerprint differs"]
            if not overwrite:
                raise RecordingError(
                    f"{path}: made with other params than this run; refusing to mix them "
                    f"(use another output folder, or --overwrite to replace them): " + "; ".join(diffs)
                )
            checks.append(ChunkCheck(index, path, "other", "; ".join(diffs)))
            continue
        if index >= plan.n_chunks:
            if not overwrite:
                raise RecordingError(
                    f"{path}: chunk {index} lies beyond this run's {plan.trials} trials "
                    f"({plan.n_chunks} chunks); remove it, use another output folder, or --overwrite"
                )
            checks.append(ChunkCheck(index, path, "other", "beyond the run's trials"))
            continue
        try:
            _meta, trials = scan_trial_messages(path)
        except RecordingError as e:
            checks.append(ChunkCheck(index, path, "damaged", str(e)))
            continue
        ids = [t.get("trial_id") for t in trials]
        want = [plan.trial_id(k) for k in plan.chunk_trials(index)]
        if ids != want:
            checks.append(ChunkCheck(index, path, "stale", f"holds {len(ids)} trials, expected {len(want)}"))
            continue
        checks.append(
            ChunkCheck(
                index,
                path,
                "complete",
                trials=len(trials),
                successes=sum(bool(t.get(outcome)) in goal for t in trials),
                capped=sum(bool(t.get("capped")) for t in trials),
            )
        )
    return checks


def remove_leftovers(out_dir: Path) -> int:
    """Delete temporary chunk files a killed run left behind; returns how many."""
    n = 0
    for tmp in out_dir.glob(".chunk-*.tmp"):
        tmp.unlink(missing_ok=True)
        n += 1
    return n


# The lock file of a folder a simulate run is writing (pipeline.runs.LOCK_FILE): JSON {"pid",
# "host"} of the owner, held with flock(2) for the run, so the kernel releases it when the
# owner dies, however it dies; tabulate refuses a folder whose lock is held.


def _lock_owner(fd: int) -> str:
    """"pid N on host H" from an open lock file ("" if it is empty or unreadable)."""
    try:
        owner = json.loads(os.pread(fd, 4096, 0) or b"null")
        return f"pid {int(owner['pid'])} on host {owner['host']}"
    except (OSError, ValueError, TypeError, KeyError):
        return ""


@contextlib.contextmanager
def folder_lock(folder: Path) -> Iterator[None]:
    """Hold `folder`'s simulate lock for the block; FolderLockedError if another run holds it.

    The lock file names the owner's pid and host. One left by a run that died (its flock
    released by the kernel) is taken over with a warning naming the dead owner.
    """
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / LOCK_FILE
    for _ in range(20):
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            owner = _lock_owner(fd) or "another process"
            os.close(fd)
            raise FolderLockedError(
                f"{folder}: another whyfail simulate ({owner}) is writing to this folder (lock file "
                f"{path}); wait for it to finish, or use another output folder"
            ) from None
        try:
            current = os.stat(path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            current = False
        if current:  # not a file its owner unlinked between our open and flock
            break
        os.close(fd)
    else:  # pragma: no cover - twenty runs racing for one folder
        raise FolderLockedError(f"{folder}: could not take the lock {path}: other runs keep replacing it")
    try:
        if stale := _lock_owner(fd):
            log.warning("%s: took over the stale lock of a run that no longer holds it (%s)", folder, stale)
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps({"pid": os.getpid(), "host": socket.gethostname()}).encode(), 0)
        yield
    finally:
        try:
            os.unlink(path)
        except FileNotFoundError:  # pragma: no cover - removed by hand
            pass
        os.close(fd)  # releases the flock


def check_complete(plan: RunPlan, out_dir: Path, done: set[int]) -> None:
    """SimulationError naming every chunk of `plan` that is not in `out_dir`, with its trial
    range: never handed back by the executor (`done`), or gone from the folder since. The
    complete chunks stay; a re-run resumes and simulates only the missing ones."""
    missing = [i for i in range(plan.n_chunks) if i not in done or not (out_dir / schema.chunk_name(i)).is_file()]
    if missing:
        shown = "; ".join(_chunk_range(plan, i) for i in missing[:10])
        more = f"; and {len(missing) - 10} more" if len(missing) > 10 else ""
        raise SimulationError(
            f"{plan.task}: the run is incomplete: {len(missing)} of {plan.n_chunks} chunks missing from "
            f"{out_dir}: {shown}{more}. The complete chunks are kept; run the same command again to "
            "simulate the missing ones"
        )
