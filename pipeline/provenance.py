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
import os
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


# What decides a simulated trial's bytes, relative to the package: the physics and scenes, the
# task registry's generic modules, the recording writer and the run logic. A task's own folder
# is added by `simulating_code`; other tasks' folders are not (adding a task changes no run).
_SIMULATING_CODE = ("sim", "recording", "simulate", "schema.py", "trajectory.py", "cluster.py")


def _files(root: Path) -> list[Path]:
    if root.is_file():
        return [root]
    return sorted(p for p in root.rglob("*") if p.is_file() and "__pycache__" not in p.parts
                  and p.suffix not in (".pyc", ".pyo"))


def code_hash(paths: list[Path], base: Path) -> str:
    """SHA-256 (first 16 hex digits) of the files under `paths`, each named by its path
    relative to `base`, in sorted order: the same in every clone of a commit."""
    import hashlib

    h = hashlib.sha256()
    for f in sorted({f for p in paths for f in _files(p)}):
        h.update(f.relative_to(base).as_posix().encode() + b"\0")
        h.update(f.read_bytes() + b"\0")
    return h.hexdigest()[:16]


def simulating_code(task_package: str) -> dict[str, str]:
    """The versions and the content hash of the code that simulates task `task_package`
    (whyfail, pybullet, numpy, and the hash of whyfail's simulating source and the task's
    folder): a run's chunks carry it, and a resume with other code is refused."""
    import importlib.util

    import numpy

    from pipeline import __version__
    from pipeline.sim.bullet import pybullet_version

    base = Path(__file__).resolve().parent
    paths = [base / p for p in _SIMULATING_CODE]
    tasks = base / "tasks"
    paths += [p for p in tasks.iterdir() if p.is_file()]
    spec = importlib.util.find_spec(task_package)
    if spec is not None and spec.submodule_search_locations:
        folder = Path(next(iter(spec.submodule_search_locations))).resolve()
        paths.append(folder)
        if not folder.is_relative_to(base):  # a lab's own task package
            base = Path(os.path.commonpath([base, folder]))
    return {
        "whyfail": __version__,
        "pybullet": pybullet_version(),
        "numpy": numpy.__version__,
        "sha256": code_hash([p for p in paths if p.exists()], base),
    }
