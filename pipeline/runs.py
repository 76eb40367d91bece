"""What simulate runs a set of recordings holds: one folder is one run, complete and not being
written, unless the user says otherwise.

Every chunk simulate writes carries its run's identity in its `whyfail.run` metadata: the
fingerprint of everything that decides its trials (task, profile, seed, chunk size, physics,
ranges, the simulating code's versions and hash) and the run's trial count; its
`whyfail.chunk` metadata holds its index. From these alone (no chunk is decompressed) tabulate
can tell an incomplete run (a chunk missing), a folder holding two runs (an interrupted
`--overwrite` of an older release, files copied together), a run still being written (its
folder lock is held) and several runs mixed without being declared.

Real recordings (written by ingest from an operator sheet) are not chunks of a run: each
file stands alone.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pipeline import schema
from pipeline.errors import RecordingError, TableError

# Lock file of a folder a simulate run is writing (pipeline/simulate/folder.py holds it with flock).
LOCK_FILE = ".whyfail-simulate.lock"


@dataclass
class Run:
    """One simulate run found among the recordings: its identity and the chunks present."""

    fingerprint: str
    task: str
    profile: str
    seed: int
    chunk_size: int
    # The run's trial count: the largest any chunk records (a run grown by a resume with
    # more trials keeps its earlier chunks, which record the earlier count).
    trials: int
    # chunk index -> file (label as tabulate names it)
    chunks: dict[int, str] = field(default_factory=dict)
    folders: set[str] = field(default_factory=set)

    @property
    def name(self) -> str:
        """How params and messages name the run: PROFILE/sSEED (e.g. default/s0)."""
        return f"{self.profile}/s{self.seed}"

    @property
    def n_chunks(self) -> int:
        return -(-self.trials // self.chunk_size)

    def missing(self) -> list[int]:
        return [i for i in range(self.n_chunks) if i not in self.chunks]

    def chunk_range(self, index: int) -> str:
        start = index * self.chunk_size
        stop = min(start + self.chunk_size, self.trials)
        return f"chunk {index} (trials {start}-{stop - 1})"

    def describe(self) -> str:
        return (f"run {self.name} of {self.task} ({self.trials} trials in {self.n_chunks} chunks of "
                f"{self.chunk_size}, fingerprint {self.fingerprint})")


def run_of(metadata: dict[str, dict[str, str]], where: str) -> tuple[dict[str, Any], int] | None:
    """(run params, chunk index) of a simulate chunk's metadata; None for a file that is not a
    chunk of a simulate run (a real recording). RecordingError for unreadable run metadata."""
    run = metadata.get(schema.RUN_METADATA, {})
    chunk = metadata.get(schema.CHUNK_METADATA)
    if chunk is None or "fingerprint" not in run:
        return None
    try:
        params = json.loads(run["params"])
        index = int(chunk["index"])
        params["fingerprint"] = run["fingerprint"]
        params["trials"] = int(run["trials"])
        params["seed"], params["chunk_size"] = int(params["seed"]), int(params["chunk_size"])
        params["task"], params["profile"] = str(params["task"]), str(params["profile"])
    except (KeyError, ValueError, TypeError) as e:
        raise RecordingError(f"{where}: unreadable simulate run metadata ({type(e).__name__}: {e})") from None
    return params, index


def lock_holder(folder: Path) -> str | None:
    """"pid N on host H" when a simulate run holds `folder`'s lock now, else None."""
    path = folder / LOCK_FILE
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except OSError:
            try:
                owner = json.loads(os.pread(fd, 4096, 0) or b"null")
                return f"pid {int(owner['pid'])} on host {owner['host']}"
            except (OSError, ValueError, TypeError, KeyError):
                return "another process"
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)


@dataclass
class Survey:
    """The runs among a set of recordings, and the files that are no run's chunks."""

    runs: list[Run]
    others: list[str]

    def partial(self) -> dict[str, Any]:
        """JSON-ready: every incomplete run, its missing chunks and trial counts."""
        out = {}
        for r in self.runs:
            if r.missing():
                out[r.name] = {
                    "fingerprint": r.fingerprint,
                    "trials_planned": r.trials,
                    "chunks_planned": r.n_chunks,
                    "missing_chunks": r.missing(),
                }
        return out


def survey(files: list[tuple[Path, str]], metadata: dict[Path, dict[str, dict[str, str]]]) -> Survey:
    """Group simulate chunks by run. `files`: (path, label) of every recording; `metadata`:
    each file's MCAP metadata. TableError if one folder holds chunks of two runs."""
    runs: dict[str, Run] = {}
    others: list[str] = []
    by_folder: dict[Path, dict[str, str]] = {}
    for path, label in files:
        found = run_of(metadata[path], label)
        if found is None:
            others.append(label)
            continue
        params, index = found
        fp = params["fingerprint"]
        folder = path.parent.resolve()
        seen = by_folder.setdefault(folder, {})
        seen.setdefault(fp, label)
        if len(seen) > 1:
            (fa, la), (fb, lb) = seen.items()  # the second run seen makes two
            raise TableError(
                f"{path.parent}: holds chunks of two simulate runs ({la}: fingerprint {fa}; {lb}: fingerprint "
                f"{fb}): one folder is one run. Re-simulate the run you want with --overwrite, or move the "
                "other run's chunks to a folder of their own"
            )
        run = runs.get(fp)
        if run is None:
            run = runs[fp] = Run(fingerprint=fp, task=params["task"], profile=params["profile"], seed=params["seed"],
                                 chunk_size=params["chunk_size"], trials=params["trials"])
        run.trials = max(run.trials, params["trials"])
        run.folders.add(str(path.parent))
        # a chunk held twice (a copy) is left to the trial-id duplicate check, which names both
        run.chunks.setdefault(index, label)
    return Survey(sorted(runs.values(), key=lambda r: (r.name, r.fingerprint)), others)


def check_runs(found: Survey, folders: list[Path], declared: list[str] | None, partial: bool) -> None:
    """TableError unless the recordings are what tabulate may turn into one table:
    - no folder's simulate run is still being written (its lock is held);
    - every run is complete (all its chunks present), unless `partial`;
    - at most one simulation run, unless the runs are `declared` (names PROFILE/sSEED): then
      exactly the declared runs, one each.
    """
    for folder in folders:
        if holder := lock_holder(folder):
            raise TableError(
                f"{folder}: a whyfail simulate ({holder}) is still writing this folder (lock file "
                f"{folder / LOCK_FILE}); wait for it to finish"
            )
    if not partial:
        for r in found.runs:
            if missing := r.missing():
                shown = "; ".join(r.chunk_range(i) for i in missing[:10])
                more = f"; and {len(missing) - 10} more" if len(missing) > 10 else ""
                raise TableError(
                    f"{', '.join(sorted(r.folders))}: {r.describe()} is incomplete: {len(missing)} of {r.n_chunks} "
                    f"chunks missing: {shown}{more}. Run the same simulate command again to finish it, or "
                    "tabulate --partial to make a table that says it is partial"
                )
    names = [r.name for r in found.runs]
    if declared:
        if sorted(names) != sorted(declared):
            raise TableError(
                f"the recordings hold the simulate runs {names or 'none'}, but the declared mix is {list(declared)} "
                "(tabulate.mix in params.yaml, or --mix): each declared run once, nothing else"
            )
    elif len(found.runs) > 1:
        listed = "; ".join(f"{r.describe()} in {', '.join(sorted(r.folders))}" for r in found.runs)
        raise TableError(
            f"the recordings hold {len(found.runs)} simulate runs: {listed}. A table is one physics and one "
            "seed unless the mix is declared: tabulate.mix.<task> in params.yaml (or --mix PROFILE/sSEED ...), "
            "and each row keeps its run in the profile, seed and run columns"
        )


def parse_declared(items: list[str], where: str) -> list[str]:
    """Declared runs as PROFILE/sSEED strings; TableError naming `where` for a malformed one."""
    out = []
    for item in items:
        profile, sep, seed = str(item).rpartition("/")
        with contextlib.suppress(ValueError):
            if sep and profile and seed.startswith("s") and int(seed[1:]) >= 0:
                out.append(f"{profile}/s{int(seed[1:])}")
                continue
        raise TableError(f"{where}: {item!r} is not a run name of the form PROFILE/sSEED (e.g. default/s0)")
    if len(set(out)) != len(out):
        raise TableError(f"{where}: a run is declared twice: {out}")
    return out
