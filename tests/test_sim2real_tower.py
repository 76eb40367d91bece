"""sim2real on a tower sheet where some first cubes fall: a real sheet (pybullet in the
reality-gap profile) ingested and tabulated by the pipeline's own commands, a model learned
from planted tower trials, and points that follow the spec's actions."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pandas as pd
import pytest
import yaml

import planted
from pipeline.causal.model import fit_model
from pipeline.cli import main
from pipeline.explain.actions import action_model
from pipeline.tasks import load_task, sample_values, trial_rng
from tests.tower_planted import tower_frame

TOWER = load_task("cube_tower")
CM = 0.01
# First offsets: centred (stays), near the edge (falls in some trials), past it (falls).
SETUPS = [(0.0, 0.0), (0.0, 1.5), (2.2, 0.0), (2.7, 0.0)]
PER_SETUP = 3
COLUMNS = [f"{n}_{i}" for i in (1, 2, 3) for n in ("xOff", "yOff", "dropOff", "onTop")] + ["towerX_1", "towerX_2"]


def write_sheet(path) -> list[dict]:
    """A sheet of the tower run in the reality-gap profile, as an operator writes it (an action
    not attempted left empty); returns the trials' values."""
    from pipeline.sim import Simulator, resolve_profile

    rows = []
    with Simulator(TOWER, resolve_profile("reality-gap", TOWER.name)) as sim:
        k = 0
        for x1, x2 in SETUPS:
            for _ in range(PER_SETUP):
                rng = trial_rng(7, k)
                values = {**sample_values(TOWER, rng), "xOff_1": x1 * CM, "xOff_2": x2 * CM, "xOff_3": 0.0}
                r = sim.run_trial(values, rng, record=False)
                rows.append({**r.values, "towerStands": r.outcome, "trial_id": f"lab-cube_tower-{k:03d}"})
                k += 1
    with open(path, "w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        head = ["trial_id", "task", "robot", "operator", "timestamp", *COLUMNS, "towerStands", "recording", "notes"]
        w.writerow(head)
        for i, r in enumerate(rows):
            cells = {"trial_id": r["trial_id"], "task": "cube_tower", "robot": "lab", "operator": "op",
                     "timestamp": f"2026-12-01T09:{i:02d}:00Z", "towerStands": "success" if r["towerStands"] else "failure",
                     "recording": "", "notes": ""}
            for c in COLUMNS:
                v = r[c]
                cells[c] = "" if v is None else f"{v:.4f}" if isinstance(v, float) else v
            w.writerow([cells[c] for c in head])
    return rows


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    root = tmp_path_factory.mktemp("tower_s2r")
    rows = write_sheet(root / "lab-2026-12-01.csv")
    # The premise: some first cubes fell (their later actions were not attempted), some stood.
    fell = [r for r in rows if r["onTop_1"] == "failure"]
    assert 0 < len(fell) < len(rows)
    assert main(["ingest", str(root / "lab-2026-12-01.csv"), "--out", str(root / "real")]) == 0
    assert main(["tabulate", str(root / "real"), "--task", "cube_tower", "--out", str(root / "data")]) == 0
    real = pd.read_parquet(root / "data" / "trials.parquet")
    sim = tower_frame(20000, seed=3)
    model = fit_model(sim, TOWER)
    model.save(root / "model")
    planted.write_trials(root / "trials.parquet", pd.concat([sim, real], ignore_index=True), TOWER)
    params = {"sim2real": {"resamples": 200, "seed": 1, "sim_trials_per_point": 2}}
    (root / "params.yaml").write_text(yaml.safe_dump(params))
    (root / "table.yaml").write_text(yaml.safe_dump({"sim2real": {**params["sim2real"], "sim_reference": "table"}}))
    return root, rows, model


def _run(root, params, out, *extra):
    return main(["sim2real", "--params", str(root / params), str(root / "model"), str(root / "trials.parquet"),
                 "--out", str(root / out), "--workers", "1", *extra])


def test_points_follow_the_actions_and_the_reference_counts_attempted_trials(lab):
    root, rows, model = lab
    assert _run(root, "params.yaml", "m", "--plots", str(root / "plots")) == 0
    table = pd.read_csv(root / "m" / "sim2real_cube_tower.csv", keep_default_na=False)
    # By hand: one scored row per attempted action, grouped by the plan of actions 1..i.
    want: dict[tuple, list[int]] = {}
    for r in rows:
        for i in (1, 2, 3):
            state = r[f"onTop_{i}"]
            if state not in ("success", "failure"):
                break
            plan = tuple(round(r[f"xOff_{j}"], 4) for j in range(1, i + 1))
            c = want.setdefault((i, plan), [0, 0])
            c[0] += 1
            c[1] += state == "success"
    got = {}
    for t in table.itertuples():
        plan = tuple(round(float(getattr(t, f"xOff_{j}")), 4) for j in range(1, t.action + 1))
        got[(t.action, plan)] = [t.trials, t.successes]
        # Later actions' offsets are blank in the point (not pooled, not invented).
        assert all(getattr(t, f"xOff_{j}") == "" for j in range(t.action + 1, 4))
    assert got == want
    # A later action is scored only where it was attempted: the 2.7 cm first cube fell in
    # every trial, so no point of action 2 or 3 starts there.
    assert not [k for k in got if k[0] > 1 and k[1][0] == 0.027]
    # P_model of a point is its action's own outcome given the plan and the earlier successes.
    for t in table.itertuples():
        view = action_model(model, t.action)
        states, _ = model.to_states({f"xOff_{j}": float(getattr(t, f"xOff_{j}")) for j in range(1, t.action + 1)})
        cond = {f"onTop_{j}": "success" for j in range(1, t.action) if f"onTop_{j}" in model.nodes}
        assert t.p_model == pytest.approx(view.p_goal({**states, **cond}), rel=1e-5)
    metrics = json.loads((root / "m" / "sim2real.json").read_text())["tasks"]["cube_tower"]
    fig = metrics["accuracy"]["lab"]
    assert fig["value"] == pytest.approx(1 - np.mean(np.abs(table["p_model"] - table["p_real"])), abs=1e-5)
    assert fig["points"] == len(want)
    # Fresh reference trials: those whose earlier cube fell are discarded, never scored.
    assert ((table["sim_trials"] + table["sim_discarded"]) == 2).all()
    far = table[(table["action"] == 1) & (table["xOff_1"].astype(float) == 0.027)]
    assert len(far) == 1 and far["p_sim"].iloc[0] == 0.0
    assert metrics["point_variables"] == ["xOff_1", "xOff_2", "xOff_3"]  # xOff_3 added to the params' two
    for name in ("sim2real_cube_tower_lab.png", "cpt_cube_tower.png"):
        assert (root / "plots" / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_table_reference_with_plots_has_no_nan(lab):
    root, _, _ = lab
    assert _run(root, "table.yaml", "t", "--plots", str(root / "plots_t")) == 0
    table = pd.read_csv(root / "t" / "sim2real_cube_tower.csv")
    # Every point has simulated rows of its own action in the table, and a finite P_sim.
    assert (table["sim_trials"] > 0).all() and table["p_sim"].map(math.isfinite).all()
    assert (root / "plots_t" / "sim2real_cube_tower_lab.png").exists()
