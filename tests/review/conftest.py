"""Fixtures of the review tests: real cube trials simulated in pybullet, recorded to MCAP, tabulated to Parquet; a model learned from them, their explanations, a review saved to .rrd."""

from __future__ import annotations

import os

import numpy as np
import pandas as pd
import pytest

os.environ.setdefault("RERUN_ANALYTICS", "0")

from review_helpers import CUBE, cube_intervals, explanation_for  # noqa: E402 (tests/review/review_helpers.py)

from pipeline.cli import main as whyfail  # noqa: E402
from pipeline.review.content import build_review, select_trials, trajectories_from_frame  # noqa: E402
from pipeline.review.cpt import OutcomeCPT  # noqa: E402
from pipeline.review.log import save_review  # noqa: E402


@pytest.fixture(scope="session")
def cube_data(tmp_path_factory):
    """300 real cube trials: simulated in pybullet, recorded to MCAP, tabulated to Parquet."""
    root = tmp_path_factory.mktemp("cube")
    assert whyfail(["simulate", "cube_stacking", "--trials", "300", "--out", str(root / "rec"),
                    "--workers", "1", "--chunk-size", "150", "--trajectories", "failures"]) == 0
    assert whyfail(["tabulate", str(root / "rec"), "--out", str(root / "data")]) == 0
    trials = pd.read_parquet(root / "data" / "trials.parquet")
    traj = pd.read_parquet(root / "data" / "trajectories.parquet")
    return root, trials, traj


@pytest.fixture(scope="session")
def cube_review(cube_data, tmp_path_factory):
    """The review of three failures and one success (which has no trajectory) saved to .rrd."""
    root, trials, traj = cube_data
    ivs = cube_intervals()
    failed = trials[~trials["onTop"]].to_dict("records")
    success = trials[trials["onTop"]].to_dict("records")
    assert len(failed) >= 3 and success, "the simulated sample needs failures and a success"
    records = [explanation_for(failed[0], ivs), explanation_for(failed[1], ivs, found=False), explanation_for(failed[2], ivs)]
    ids = select_trials(records, failures=3) + [success[0]["trial_id"]]
    trajectories = trajectories_from_frame(traj, CUBE.bodies)
    cpt = OutcomeCPT("onTop", ("xOff", "dropOff"), (ivs["xOff"].labels, ivs["dropOff"].labels),
                        np.linspace(0, 1, 35).reshape(5, 7))
    review = build_review(CUBE, ids, trials, trajectories, records, intervals=ivs, cpt=cpt)
    path = tmp_path_factory.mktemp("rrd") / "cube.rrd"
    save_review(path, review)
    return path, review, records, trajectories, success[0]


@pytest.fixture(scope="session")
def cube_model(cube_data):
    """A model learned by the learn command from the simulated trials."""
    root, _, _ = cube_data
    models = root / "models" / "cube_stacking"
    assert whyfail(["learn", str(root / "data" / "trials.parquet"), "--out", str(models)]) == 0
    return models


@pytest.fixture(scope="session")
def cube_explained(cube_data, cube_model, tmp_path_factory):
    """The explain command's records (Parquet and JSON lines) of the simulated failures."""
    import yaml

    root, _, _ = cube_data
    out = tmp_path_factory.mktemp("expl")
    params = out / "params.yaml"
    params.write_text(yaml.safe_dump({"explain": {"epsilon": 0.5, "min_support": 1, "trees": "all"}}))
    expl = out / "cube_stacking.parquet"
    assert whyfail(["explain", str(cube_model), "--trials", str(root / "data" / "trials.parquet"), "--out", str(expl),
                    "--no-closed-loop", "--params", str(params)]) == 0
    return expl, expl.with_suffix(".jsonl")
