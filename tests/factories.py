"""Task specs and test doubles shared by several test files (a factory module, so that no
test file imports another)."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline import schema
from pipeline.tasks import TaskSpec, load_task


def two_action_spec() -> TaskSpec:
    """A pretend two-action cube task: the x offset is decided (and executed) first."""
    cube = load_task("cube_stacking")
    acts = {"xOff": 0, "yOff": 1, "dropOff": 1, "colorUp": 1, "colorDown": 1}
    return dataclasses.replace(cube, variables=tuple(dataclasses.replace(v, action=acts[v.name]) for v in cube.variables))


def kill_a_ray_chunk_worker(killed: list[int], seconds: float = 120.0) -> None:
    """SIGKILL one Ray worker early in a `simulate_chunk` task; its pid is appended to
    `killed`. Only a task whose start was seen (the worker's title turned to the task between
    two looks; a worker of this process's own Ray cluster) is killed, 50-400 ms after: far from its end (a chunk of 1,000 cubes takes a
    second or more), since a worker killed as its task returns fails nothing. A start seen
    too late (a loaded host) is passed over for the next. Gives up after `seconds`. Run it on a
    thread beside the run."""
    import os
    import signal
    import time
    from pathlib import Path

    me = os.getpid()

    def ours(pid: int) -> bool:
        """A descendant of this process (the Ray cluster this run started), not a worker of
        another run still shutting down."""
        for _ in range(64):
            try:
                status = Path(f"/proc/{pid}/status").read_text()
            except OSError:
                return False
            pid = int(next(line for line in status.splitlines() if line.startswith("PPid:")).split()[1])
            if pid == me:
                return True
            if pid <= 1:
                return False
        return False

    def running() -> set[int]:
        out = set()
        for p in Path("/proc").iterdir():
            try:
                if p.name.isdigit() and (p / "cmdline").read_bytes().startswith(b"ray::simulate_chunk"):
                    out.add(int(p.name))
            except OSError:
                continue
        return {pid for pid in out if ours(pid)}

    deadline = time.monotonic() + seconds
    before = running()  # already running when the watch began: their start was not seen
    started: dict[int, float] = {}  # pid -> when its task was first seen running
    while not killed and time.monotonic() < deadline:
        now_running, now = running(), time.monotonic()
        for pid in now_running - before:
            started[pid] = now
        for pid in list(started):
            if pid not in now_running:
                del started[pid]
        before = now_running
        for pid, t in sorted(started.items()):
            if 0.05 <= now - t <= 0.4:
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    continue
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


# -- trial tables ----------------------------------------------------------------------------
COLOURS = ["Red", "Blue", "Green", "Orange"]
CM = 0.01


def expit(x):
    return 1.0 / (1.0 + np.exp(-x))


def logit_sim(x, y, d):
    """Planted simulation: success falls with |offset| and drop height (lengths in metres)."""
    return 3.0 - 1.2 * np.abs(x / CM) - 1.2 * np.abs(y / CM) - 0.3 * d / CM


def frame(rows: dict) -> pd.DataFrame:
    """A trial table of `rows` with every base column of the schema (missing ones empty)."""
    df = pd.DataFrame(rows)
    for name, _ in schema.TRIAL_BASE_COLUMNS + [schema.RECORDING_COLUMN]:
        if name not in df:
            df[name] = None
    return df


def sim_rows(n: int, seed: int) -> pd.DataFrame:
    """n simulated cube trials, uniform offsets, success drawn from `logit_sim`."""
    rng = np.random.default_rng(seed)
    x, y, d = rng.uniform(-0.03, 0.03, n), rng.uniform(-0.03, 0.03, n), rng.uniform(0.004, 0.1, n)
    return frame({
        "trial_id": [f"sim-{i}" for i in range(n)], "task": "cube_stacking", "source": "sim",
        "xOff": x, "yOff": y, "dropOff": d, "colorUp": rng.choice(COLOURS, n), "colorDown": rng.choice(COLOURS, n),
        "onTop": rng.random(n) < expit(logit_sim(x, y, d)),
    })


def planted_cube_trials(n=60000, seed=0):
    """Cube trials whose success follows a known rule: P = a(x) a(y) c(z) with
    a = 1 inside 0.6 cm, 0.88 inside 1.8 cm, else 0.05; c = 1 below 4.5 cm, 0.88 below 5.9, else 0.4
    (the equal-frequency intervals of uniform offsets are the paper's: x3 = (-0.6, 0.6] cm ...)."""
    rng = np.random.default_rng(seed)
    x, y = rng.uniform(-0.03, 0.03, n), rng.uniform(-0.03, 0.03, n)
    z = rng.uniform(0.004, 0.1, n)
    a = lambda v: np.select([np.abs(v) <= 0.006, np.abs(v) <= 0.018], [1.0, 0.88], 0.05)  # noqa: E731
    p = a(x) * a(y) * np.select([z <= 0.045, z <= 0.059], [1.0, 0.88], 0.4)
    colors = np.array(["Red", "Blue", "Green", "Orange"])
    return pd.DataFrame(
        {
            "trial_id": [f"cube_stacking-default-s0-{i:07d}" for i in range(n)],
            "task": "cube_stacking",
            "source": np.where(np.arange(n) % 50 == 0, "real", "sim"),
            "robot": np.where(np.arange(n) % 50 == 0, "tiago", None),
            "has_trajectory": np.arange(n) % 10 == 0,
            "xOff": x, "yOff": y, "dropOff": z,
            "colorUp": colors[rng.integers(4, size=n)], "colorDown": colors[rng.integers(4, size=n)],
            "onTop": rng.random(n) < p,
        }
    )


def planted_cube_model_dir(root: Path) -> Path:
    """A CausalModel fitted on `planted_cube_trials()`, saved under root/cube_stacking, with the
    first 2000 trials beside it (root/trials.parquet)."""
    from pipeline.causal.model import fit_model
    from pipeline.causal.params import LearnParams

    df = planted_cube_trials()
    m = fit_model(df, load_task("cube_stacking"), LearnParams(labels={"dropOff": "z"}, cv={"folds": 0}))
    d = root / "cube_stacking"
    m.save(d)
    df.iloc[:2000].to_parquet(d.parent / "trials.parquet")
    return d


# -- subprocesses and other CPUs' kernels ---------------------------------------------------
def subprocess_env() -> dict[str, str]:
    """The environment of a command the tests run: this venv first on PATH, no telemetry, git's author."""
    env = dict(os.environ)
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    env.update(
        DVC_NO_ANALYTICS="1", CI="true", MPLBACKEND="Agg",
        GIT_AUTHOR_NAME="whyfail", GIT_AUTHOR_EMAIL="test@whyfail.invalid",
        GIT_COMMITTER_NAME="whyfail", GIT_COMMITTER_EMAIL="test@whyfail.invalid",
    )
    return env


# OpenBLAS kernels, newest first, with the CPU flags each needs (/proc/cpuinfo names).
CORETYPES = (
    ("SkylakeX", {"avx512f", "avx512cd", "avx512bw", "avx512dq", "avx512vl"}),
    ("Haswell", {"avx2", "fma"}),
    ("Sandybridge", {"avx"}),
    ("Nehalem", {"sse4_2"}),
)

PROBE = """
import json, numpy as np, threadpoolctl
from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__
rng = np.random.default_rng(0)
x = rng.normal(size=(200, 3))
a = rng.normal(size=(40, 5))
probe = [float(np.linalg.norm(r)) for r in x] + (a.T @ a).ravel().tolist() + np.exp(x[:, 0]).tolist()
blas = [i.get("architecture") for i in threadpoolctl.threadpool_info() if i.get("internal_api") == "openblas"]
print(json.dumps({"found": [f for f in __cpu_dispatch__ if __cpu_features__.get(f)], "blas": blas, "probe": probe}))
"""


def kernel_probe(env: dict[str, str]) -> dict:
    """numpy's dispatch targets, OpenBLAS's kernels and a few rounded results under `env`."""
    r = subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])


def _cpu_flags() -> set[str]:
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return set()
    line = next((ln for ln in text.splitlines() if ln.startswith("flags")), "")
    return set(line.partition(":")[2].split())


def other_kernels() -> dict[str, str]:
    """The environment of a stand-in for another CPU: numpy's newest dispatch targets this
    CPU has switched off (the oldest one kept, or the only one dropped), and an OpenBLAS
    kernel other than the one it picks here that this CPU can still run."""
    here = kernel_probe(subprocess_env())
    found = here["found"]
    env = {"NPY_DISABLE_CPU_FEATURES": " ".join(found[1:] if len(found) > 1 else found)}
    flags = _cpu_flags()
    default = {b.lower() for b in here["blas"] if b}
    for name, needs in CORETYPES:
        if name.lower() not in default and needs <= flags:
            env["OPENBLAS_CORETYPE"] = name
            break
    return {k: v for k, v in env.items() if v}


# -- the tiny pipeline in a temporary copy of the repository --------------------------------
def tiny_params(path: Path, trials: dict[str, int]) -> None:
    """The end-to-end tests' tiny params (minutes, not hours) written over `path`, with these
    trial counts per task."""
    import yaml

    p = yaml.safe_load(path.read_text())
    p["simulate"]["trials"] = dict(trials)
    p["simulate"]["chunk_size"] = 400
    p["simulate"]["workers"] = 2
    for t in p["learn"]["tasks"].values():
        t["cv"]["folds"] = 3
    p["prevent"]["episodes"] = {"cube_stacking": 40, "sphere_dropping": 40, "cube_tower": 40}
    p["prevent"]["resamples"] = 100
    p["advise"]["min_support"] = 3
    # 1,200 cubes put ~7 rows in each of the 175 outcome-parent configurations
    p["explain"]["min_support"] = 3
    # 2,000 family spheres learn xOff, yOff -> inCont only (contSize's arc needs more trials),
    # whose best cell reads 0.80: a threshold the tiny model can reach.
    p["explain"]["task_epsilon"] = {**p["explain"].get("task_epsilon", {}), "sphere_dropping": 0.6}
    p["explain"]["validity"] = {"per_action": 4, "plans": 12, "seed": 0, "profiles": ["default", "reality-gap"]}
    p["sim2real"]["sim_trials_per_point"] = 4
    p["sim2real"]["resamples"] = 100
    p["sim2real"]["curve_repeats"] = 2
    p["review"]["failures"] = 3
    path.write_text(yaml.safe_dump(p, sort_keys=False))


def copy_tracked(repo: Path, work: Path) -> None:
    """Copy the files git tracks in checkout `repo` (as they are in its work tree) into `work`."""
    import shutil

    files = subprocess.run(["git", "ls-files", "-z"], cwd=repo, capture_output=True, check=True).stdout
    for rel in filter(None, files.decode().split("\0")):
        src = repo / rel
        if src.is_file():
            (work / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, work / rel)
