"""What the commands print: no pybullet banner, and learn's CV line as a sentence."""

from __future__ import annotations

import logging
import os
import subprocess
import sys

import pyarrow.parquet as pq
import yaml

from pipeline.cli import main
from pipeline.tasks import load_task
from planted import cube_frame, to_arrow


def test_importing_the_physics_prints_nothing():
    """pybullet's C extension prints "pybullet build time: ..." on import unless silenced."""
    code = "import pipeline.sim.bullet as b; print('after', b.p.getAPIVersion() > 0); import sys; print('err', file=sys.stderr)"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                          env={**os.environ})
    assert done.returncode == 0, done.stderr
    # Output written after the import still arrives, on the right stream.
    assert done.stdout == "after True\n"
    assert done.stderr == "err\n"


def test_learn_says_infinite_log_loss_in_words(tmp_path, caplog):
    # 600 rows over 175 parent configurations, MLE, 3 folds: some held-out trial falls in a
    # configuration whose training rows all had the other outcome (probability 0).
    spec = load_task("cube_stacking")
    path = tmp_path / "trials.parquet"
    pq.write_table(to_arrow(cube_frame(600, seed=4), spec), path)
    params = tmp_path / "params.yaml"
    params.write_text(yaml.safe_dump({"learn": {"tasks": {"cube_stacking": {"cv": {"folds": 3, "seed": 1}}}}}))
    with caplog.at_level(logging.INFO, logger="whyfail"):
        assert main(["learn", str(path), "--params", str(params), "--out", str(tmp_path / "m")]) == 0
    line = next(r.getMessage() for r in caplog.records if "-fold CV" in r.getMessage())
    assert "infinite in some folds nats/row" not in line
    assert "the MLE log loss is infinite in some folds (a held-out trial had probability 0), " \
           "the BDeu log loss is " in line and line.endswith(" nats/row."), line
