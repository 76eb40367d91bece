"""Provenance of a run (host, wall time, git commit, Python, timings), kept out of the outputs.

Every output a stage writes is a function of its inputs and params alone, so two runs (two
clones, two machines) write the same bytes and `dvc.lock` does not change. What does differ
between runs goes to a side log beside the output, `<output>.provenance.json` (e.g.
`recordings/sim/<task>.provenance.json` beside the chunk folder,
`explanations/<task>.provenance.json` beside the explanation files): not a DVC
output, not hashed, git-ignored (`*.provenance.json`). It is rewritten by each run.

The code versions that can change results (whyfail, pybullet) stay in the outputs (MCAP
metadata): they are the same in every clone of a commit.
"""

from __future__ import annotations

import json
import platform
import subprocess
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from pipeline.atomic import atomic_path

SUFFIX = ".provenance.json"


def provenance_path(output: str | Path) -> Path:
    """The side log of an output file or folder: `<output>.provenance.json` beside it."""
    p = Path(output)
    return p.with_name(p.name + SUFFIX)


def git_commit() -> str:
    """The git commit of the checkout holding this package, or "unknown"."""
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=Path(__file__).resolve().parent,
            capture_output=True,
            text=True,
            timeout=10,
        )
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return out.stdout.strip() if out.returncode == 0 and out.stdout.strip() else "unknown"


def run_context() -> dict[str, str]:
    """What differs between two runs of the same commit: host, Python, git commit, wall time."""
    return {
        "host": platform.node(),
        "python_version": platform.python_version(),
        "platform": platform.platform(),
        "git_commit": git_commit(),
        "created_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
    }


def write_provenance(output: str | Path, stage: str, record: dict[str, Any]) -> Path:
    """Write `<output>.provenance.json` (atomically): the stage, the run context and `record`
    (timings and counts). Returns its path."""
    path = provenance_path(output)
    path.parent.mkdir(parents=True, exist_ok=True)
    body = {"stage": stage, "output": str(output), **run_context(), **record}
    with atomic_path(path, SUFFIX) as tmp:
        tmp.write_text(json.dumps(body, indent=2, sort_keys=True, default=str) + "\n")
    return path
