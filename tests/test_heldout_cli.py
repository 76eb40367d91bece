"""`whyfail heldout` on a real physics-family run: pybullet trials of every variant, MCAP,
Parquet, then one model per left-out variant scored in that variant."""

from __future__ import annotations

import json

import pandas as pd
import pytest
import yaml

from pipeline.cli import main

PARAMS = {
    "learn": {"tasks": {"cube_stacking": {"bins": {"xOff": 3, "yOff": 3, "dropOff": 3}, "cv": {"folds": 0}}}},
    "advise": {"epsilon": 0.8, "min_support": 5},
    "heldout": {"episodes": 40, "seed": 2000, "resamples": 200},
}


@pytest.fixture(scope="module")
def family_table(tmp_path_factory):
    d = tmp_path_factory.mktemp("heldout")
    assert main(["simulate", "cube_stacking", "--profile", "family", "--trials", "1500", "--seed", "3",
                 "--trajectories", "none", "--workers", "1", "--out", str(d / "rec")]) == 0
    assert main(["tabulate", str(d / "rec"), "--task", "cube_stacking", "--out", str(d / "data")]) == 0
    (d / "params.yaml").write_text(yaml.safe_dump(PARAMS))
    return d


def run(d, *extra):
    return main(["heldout", str(d / "data" / "trials.parquet"), "--params", str(d / "params.yaml"), *extra])


def test_each_variant_is_scored_by_a_model_that_never_saw_it(family_table, tmp_path):
    d = family_table
    out = tmp_path / "h.json"
    assert run(d, "--variants", "slippery", "suction", "--out", str(out)) == 0
    body = json.loads(out.read_text())["cube_stacking"]
    trials = pd.read_parquet(d / "data" / "trials.parquet")
    counts = trials["physics_variant"].value_counts()
    assert sorted(body["variants"]) == ["slippery", "suction"] and body["episodes"] == 40
    for v, f in body["variants"].items():
        assert v not in f["trained_on"]["variants"] and len(f["trained_on"]["variants"]) == len(counts) - 1
        assert f["trained_on"]["trials"] == len(trials) - counts[v]
        assert f["sim2real"]["trials"] == counts[v]
        assert f["episodes"] == 40 and f["failures_planned"] > 0
        assert f["failures_planned"] - f["prevented"] + f["caused"] == f["failures_advised"]
        assert f["harm"] == f["caused"]
        assert sum(r["plans"] for r in f["reliability"]) <= 40
    # The advice prevents failures in physics its model never saw.
    assert all(f["failures_advised"] < f["failures_planned"] for f in body["variants"].values())
    # The same params, the same bytes.
    again = tmp_path / "again.json"
    assert run(d, "--variants", "slippery", "suction", "--out", str(again)) == 0
    assert again.read_bytes() == out.read_bytes()
    # The episodes of a variant are the same whichever variants are asked for.
    one = tmp_path / "one.json"
    assert run(d, "--variants", "suction", "--out", str(one)) == 0
    assert json.loads(one.read_text())["cube_stacking"]["variants"]["suction"] == body["variants"]["suction"]


def test_bad_tables_are_named(family_table, tmp_path, capsys):
    d = family_table
    assert run(d, "--variants", "marble", "--out", str(tmp_path / "x.json")) == 2
    err = capsys.readouterr().err
    assert "trials.parquet" in err and "no trials of variant(s) marble" in err
    assert not (tmp_path / "x.json").exists()
    plain = pd.read_parquet(d / "data" / "trials.parquet").drop(columns=["physics_variant"])
    plain.to_parquet(tmp_path / "plain.parquet")
    assert main(["heldout", str(tmp_path / "plain.parquet"), "--params", str(d / "params.yaml"),
                 "--out", str(tmp_path / "y.json")]) == 2
    assert "plain.parquet: trials of cube_stacking: no 'physics_variant' column" in capsys.readouterr().err
    assert main(["heldout", str(tmp_path / "none.parquet")]) == 2
    assert "none.parquet: no such trials table" in capsys.readouterr().err
