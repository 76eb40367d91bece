"""Task specs and test doubles shared by several test files (a factory module, so that no
test file imports another)."""

from __future__ import annotations

import dataclasses

from pipeline.tasks import TaskSpec, load_task


def two_action_spec() -> TaskSpec:
    """A pretend two-action cube task: the x offset is decided (and executed) first."""
    cube = load_task("cube_stacking")
    acts = {"xOff": 0, "yOff": 1, "dropOff": 1, "colorUp": 1, "colorDown": 1}
    return dataclasses.replace(cube, variables=tuple(dataclasses.replace(v, action=acts[v.name]) for v in cube.variables))


def kill_a_ray_chunk_worker(killed: list[int], seconds: float = 120.0) -> None:
    """SIGKILL one Ray worker seen running `simulate_chunk` twice, 50 ms apart (well inside its
    chunk, not at its end: a worker killed just as its task returned fails nothing); its pid is
    appended to `killed`. Gives up after `seconds`. Run it on a thread beside the run."""
    import os
    import signal
    import time
    from pathlib import Path

    def running() -> set[int]:
        out = set()
        for p in Path("/proc").iterdir():
            try:
                if p.name.isdigit() and (p / "cmdline").read_bytes().startswith(b"ray::simulate_chunk"):
                    out.add(int(p.name))
            except OSError:
                continue
        return out

    deadline = time.monotonic() + seconds
    while not killed and time.monotonic() < deadline:
        first = running()
        time.sleep(0.05)
        both = first & running()
        if both:
            pid = min(both)
            os.kill(pid, signal.SIGKILL)
            killed.append(pid)
            return
        time.sleep(0.01)
