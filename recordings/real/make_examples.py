"""Make the example real-robot logs in recordings/real/<task>/: operator sheets and a few
ROS 2 bags at the paper's real evaluation points.

No real robot is available, so every trial is run by the `reality-gap` simulation profile
(pybullet physics deliberately different from the default profile) and the sheets say so:
operator = "reality-gap" and a note on every row. Replace them with your own sheets and bags.

    .venv/bin/python recordings/real/make_examples.py        # rewrites the sheets and bags

Deterministic: the same code gives the same files.
"""

from __future__ import annotations

import csv
import io
import itertools
from datetime import datetime, timedelta, timezone
from pathlib import Path

from pipeline.atomic import atomic_path, write_text
from pipeline.rosbag import write_tf_bag
from pipeline.sim import Simulator, resolve_profile
from pipeline.tasks import load_task, sample_values, trial_rng

HERE = Path(__file__).resolve().parent
PROFILE = "reality-gap"
NOTE = "made by the reality-gap simulation profile, not a real robot"
TRIALS_PER_SETUP = 5
BAGS_PER_SHEET = 3  # the first trials of a sheet get a bag
CM = 0.01
START = datetime(2026, 11, 30, 9, 0, tzinfo=timezone.utc)


def cube_setups():
    """xOff, yOff in {0, 1, 2} cm x dropOff in {0.5, 2, 3.5, 5} cm (paper, section V)."""
    for x, y, d in itertools.product((0, 1, 2), (0, 1, 2), (0.5, 2, 3.5, 5)):
        yield {"xOff": x * CM, "yOff": y * CM, "dropOff": d * CM}


def sphere_setups():
    """xOff, yOff in {0, 3, 6} cm x a glass, a bowl and a plate of one size each."""
    # scalingFactor within the sampled range [0.4, 1.0], so sizes lie inside the model's range.
    scale = {"Glass": 1.0, "Bowl": 1.0, "Plate": 0.8}
    for cont, x, y in itertools.product(("Glass", "Bowl", "Plate"), (0, 3, 6), (0, 3, 6)):
        yield {"xOff": x * CM, "yOff": y * CM, "contType": cont, "scalingFactor": scale[cont]}


def tower_setups():
    """xOff_1 in {0, 0.5, 1} cm x xOff_2 in {0, 1, 2} cm, the third cube centred, y centred,
    every cube released 0.5 cm above the one below."""
    for x1, x2 in itertools.product((0, 0.5, 1), (0, 1, 2)):
        setup = {"xOff_1": x1 * CM, "xOff_2": x2 * CM, "xOff_3": 0.0}
        for i in (1, 2, 3):
            setup.update({f"yOff_{i}": 0.0, f"dropOff_{i}": 0.5 * CM})
        yield setup


# What the operator writes down: the setup and the measured container, not scalingFactor.
SHEET_VARIABLES = {
    "cube_stacking": ["xOff", "yOff", "dropOff", "colorUp", "colorDown"],
    "sphere_dropping": ["xOff", "yOff", "contType", "contSize", "contHeight", "contCurvature", "contColor"],
    # Each action's placement and outcome; an action not attempted is left empty.
    # and where the cube came to rest (towerX_i, measured by the robot's camera; a model variable).
    "cube_tower": [f"{n}_{i}" for i in (1, 2, 3) for n in ("xOff", "yOff", "dropOff", "onTop")] + ["towerX_1", "towerX_2"],
}


def make_sheet(task: str, robot: str, seed: int, setups) -> None:
    spec = load_task(task)
    sim = Simulator(spec, resolve_profile(PROFILE, task), record_hz=30.0)
    out = HERE / task
    (out / "bags").mkdir(parents=True, exist_ok=True)
    columns = ["trial_id", "task", "robot", "operator", "timestamp", *SHEET_VARIABLES[task], spec.outcome.name, "recording", "notes"]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns)
    k = 0
    for setup in setups:
        for _ in range(TRIALS_PER_SETUP):
            rng = trial_rng(seed, k)
            values = {**sample_values(spec, rng), **setup}  # colours drawn, the setup fixed
            result = sim.run_trial(values, rng, record=k < BAGS_PER_SHEET)
            tid = f"{robot}-{task}-{k:03d}"
            bag = ""
            if result.trajectory is not None:
                bag = f"bags/{tid}.mcap"
                with atomic_path(out / bag) as tmp, open(tmp, "wb") as f:
                    start_ns = int((START + timedelta(seconds=90 * k)).timestamp()) * 1_000_000_000
                    write_tf_bag(f, result.trajectory, {b: b for b in spec.bodies}, start_ns=start_ns)
            row = {
                "trial_id": tid,
                "task": task,
                "robot": robot,
                "operator": PROFILE,
                "timestamp": (START + timedelta(seconds=90 * k)).isoformat().replace("+00:00", "Z"),
                spec.outcome.name: "success" if result.outcome else "failure",
                "recording": bag,
                "notes": NOTE,
            }
            for name in SHEET_VARIABLES[task]:
                v = result.values[name]
                row[name] = f"{v:.4f}" if isinstance(v, float) else "" if v is None else v
            w.writerow([row[c] for c in columns])
            k += 1
    sim.close()
    # <robot>-<date>.csv: a sheet per robot and day, so a new sheet never replaces another.
    sheet = out / f"{robot}-{START.date().isoformat()}.csv"
    write_text(sheet, buf.getvalue())
    print(f"{sheet}: {k} trials")


def main(tasks=None) -> None:
    make_sheet("cube_stacking", "tiago", 101, list(cube_setups()))
    make_sheet("cube_stacking", "ur3", 102, list(cube_setups()))
    make_sheet("sphere_dropping", "tiago", 103, list(sphere_setups()))
    make_sheet("cube_tower", "tiago", 104, list(tower_setups()))


if __name__ == "__main__":
    main()
