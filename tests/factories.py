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


def cube_and_adapted_models(root, robot: str = "ur3"):
    """A cube model learned on planted simulated trials (models/cube_stacking under `root`)
    and the same model adapted by `whyfail adapt` to `robot` with 240 planted real trials of
    the operator-sheet form, worse than the simulation at high drops (models/cube_stacking@ROBOT).
    Returns (model folder, adapted folder)."""
    from pathlib import Path

    import numpy as np

    from pipeline.causal.model import fit_model
    from pipeline.causal.params import LearnParams
    from pipeline.cli import main
    from tests.planted import cube_frame, write_trials

    root = Path(root)
    spec = load_task("cube_stacking")
    sim_dir, adapted_dir = root / "models" / "cube_stacking", root / "models" / f"cube_stacking@{robot}"
    fit_model(cube_frame(12000, seed=2), spec, LearnParams(labels={"dropOff": "z"}, cv={"folds": 0})).save(sim_dir)
    real = cube_frame(240, seed=11)
    rng = np.random.default_rng(12)
    # The robot fails more often from high drops than the simulation says.
    real["onTop"] = real["onTop"] & ~((real["dropOff"] > 0.05) & (rng.uniform(0, 1, len(real)) < 0.6))
    real = real.assign(source="real", robot=robot, operator="op", profile=None,
                       trial_id=[f"{robot}-{k:03d}" for k in range(len(real))],
                       timestamp=[f"2026-12-01T09:{k // 60:02d}:{k % 60:02d}Z" for k in range(len(real))])
    sheet = root / f"{robot}.parquet"
    write_trials(sheet, real, spec)
    code = main(["adapt", str(sim_dir), str(sheet), "--robot", robot, "--out", str(adapted_dir)])
    if code != 0:
        raise RuntimeError(f"whyfail adapt exited {code}")
    return sim_dir, adapted_dir
