"""Picking and joining the reviewed trials (pipeline.review.content)."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

os.environ.setdefault("RERUN_ANALYTICS", "0")

from review_helpers import CUBE  # noqa: E402 (tests/review/review_helpers.py)

from pipeline.review.content import ReviewError, build_review, downsample, select_trials  # noqa: E402


def test_downsample_keeps_the_last_pose():
    from pipeline.trajectory import Trajectory

    t = np.arange(0, 1.0001, 1 / 240)
    traj = Trajectory(("a",), t, np.zeros((1, len(t), 3)), np.tile([0, 0, 0, 1.0], (1, len(t), 1)))
    d = downsample(traj, 30)
    assert len(d) == 31 and d.t[-1] == t[-1]
    assert np.allclose(np.diff(d.t), 1 / 30)


def test_select_trials():
    recs = [{"trial_id": "a", "source": "sim"}, {"trial_id": "b", "source": "real"}, {"trial_id": "c", "source": "sim"}]
    assert select_trials(recs, failures=2) == ["a", "b"]
    assert select_trials(recs, failures=5, sources=["sim"]) == ["a", "c"]
    assert select_trials(recs, trial_ids=["c", "c", "z"]) == ["c", "z"]
    recs[2]["tree"] = [{"id": 0, "parent": None}]
    assert select_trials(recs, failures=2) == ["c", "a"]  # a trial with a tree first


def test_bad_explanations_file_names_the_line(tmp_path):
    p = tmp_path / "e.jsonl"
    p.write_text('{"trial_id": "a", "task": "cube_stacking"}\n{"trial_id": "b", \n')
    from pipeline.errors import TableError
    from pipeline.explain.records import read_explanations_jsonl

    with pytest.raises(TableError, match=r"e\.jsonl, line 2: not valid JSON"):
        read_explanations_jsonl(p, "cube_stacking")
    p.write_text('{"trial_id": "a", "task": "sphere_dropping"}\n')
    with pytest.raises(TableError, match=r"line 1: record of task 'sphere_dropping'"):
        read_explanations_jsonl(p, "cube_stacking")
    with pytest.raises(TableError, match="not found"):
        read_explanations_jsonl(tmp_path / "missing.jsonl")


def test_unknown_trial_is_named(cube_data):
    _, trials, _ = cube_data
    with pytest.raises(ReviewError, match="'nope' is in neither"):
        build_review(CUBE, ["nope"], trials, {}, [])


def test_parquet_records_equal_the_json_lines(cube_explained):
    from pipeline.cli.review import read_records

    parquet, jsonl = cube_explained
    lines = {r["trial_id"]: r for r in (json.loads(x) for x in jsonl.read_text().splitlines())}
    sel = read_records(parquet, "cube_stacking", select_only=True)
    assert [r["trial_id"] for r in sel] == list(lines)
    assert [r["tree"] for r in sel] == [len(r["tree"]) for r in lines.values()]
    ids = select_trials(sel, None, 4)
    assert ids == select_trials(list(lines.values()), None, 4)
    got = read_records(parquet, "cube_stacking", ids)
    assert sorted(r["trial_id"] for r in got) == sorted(ids)
    for r in got:
        assert {k: v for k, v in r.items() if k != "search_ms"} == {k: v for k, v in lines[r["trial_id"]].items() if k != "search_ms"}
