"""The explain stage on several worker processes writes the same bytes as on one, and a part
that fails leaves nothing behind (pipeline/explain/parts.py)."""

from __future__ import annotations

import json
import logging

import numpy as np
import pyarrow.parquet as pq
import pytest

from pipeline.cli.explain import MIN_PARTS
from tests.factories import planted_cube_trials

# Parts (and Parquet row groups) of 150 records: the 2000-trial table's failures make several.
BATCH = 150


@pytest.fixture
def small_batches(monkeypatch):
    import pipeline.cli.explain as cli

    monkeypatch.setattr(cli, "BATCH_ROWS", BATCH)


def run_stage(model_dir, trials, out, workers, capsys, *extra):
    from pipeline.cli import main

    code = main(["explain", str(model_dir), "--trials", str(trials), "--out", str(out),
                 "--metrics", str(out.parent / "metrics"), "--workers", str(workers), *extra])
    return code, capsys.readouterr().err


def test_outputs_are_the_same_bytes_whatever_the_number_of_workers(cube_model_dir, small_batches, tmp_path, capsys,
                                                                     monkeypatch, caplog):
    trials = cube_model_dir.parent / "trials.parquet"
    monkeypatch.setenv("WHYFAIL_PROGRESS", "1")  # the bar, drawn to stderr, counts every failure
    caplog.set_level(logging.INFO, logger="whyfail.explain")
    outs = {}
    for w in (1, 2, 3):
        out = tmp_path / f"w{w}" / "cube_stacking.parquet"
        code, err = run_stage(cube_model_dir, trials, out, w, capsys)
        assert code == 0, err
        outs[w] = out
        n = len(out.with_suffix(".jsonl").read_text().splitlines())
        assert f"{n}/{n} failure" in err
        parts = -(-n // BATCH)
        assert (f"{n} failures in {parts} parts on {w} worker processes" in caplog.text) == (w > 1)
        caplog.clear()
    n = pq.ParquetFile(outs[1]).metadata.num_rows
    assert n > MIN_PARTS * BATCH and n % BATCH  # enough parts for the workers, the last one short
    for w in (2, 3):
        for name in ("cube_stacking.parquet", "cube_stacking.jsonl", "metrics/explain_cube_stacking.json"):
            assert (outs[w].parent / name).read_bytes() == (outs[1].parent / name).read_bytes(), (w, name)
        # only the outputs and the side log: no part files left
        assert sorted(p.name for p in outs[w].parent.iterdir()) == [
            "cube_stacking.jsonl", "cube_stacking.parquet", "cube_stacking.provenance.json", "metrics"]
    meta = pq.ParquetFile(outs[2]).metadata
    assert [meta.row_group(i).num_rows for i in range(meta.num_row_groups)] == [
        min(BATCH, n - lo) for lo in range(0, n, BATCH)]
    # in trial_id order, every failure once, trees where the one-process run has them
    t = pq.read_table(outs[2], columns=["trial_id", "tree"]).to_pylist()
    ids = [r["trial_id"] for r in t]
    assert ids == sorted(ids) and len(set(ids)) == n
    assert any(r["tree"] for r in t) and not all(r["tree"] for r in t)
    counts = json.loads((outs[2].parent / "metrics/explain_cube_stacking.json").read_text())
    assert counts["failures"] == n


def test_a_part_that_fails_leaves_no_output_and_keeps_the_old_one(cube_model_dir, small_batches, tmp_path, capsys):
    df = planted_cube_trials(n=2000, seed=4)
    failed = df.index[~df["onTop"]]
    bad = failed[3 * BATCH + 7]  # in the fourth part
    # a robot column of numbers: null (None) for simulated trials fits, a number does not
    df["robot"] = np.nan
    df.loc[bad, "robot"] = 3.0
    trials = tmp_path / "trials.parquet"
    df.to_parquet(trials)
    for w in (1, 2):
        out = tmp_path / f"w{w}" / "cube_stacking.parquet"
        out.parent.mkdir()
        out.write_bytes(b"an earlier run's output")
        code, err = run_stage(cube_model_dir, trials, out, w, capsys)
        assert code == 2, err
        assert f"{trials}: trial {df.loc[bad, 'trial_id']!r}: its explanation does not fit" in err
        # the earlier output is kept, and nothing else is left (no jsonl, no part files)
        assert [p.name for p in out.parent.iterdir()] == ["cube_stacking.parquet"]
        assert out.read_bytes() == b"an earlier run's output"


def test_workers_must_not_be_negative(cube_model_dir, tmp_path, capsys):
    code, err = run_stage(cube_model_dir, cube_model_dir.parent / "trials.parquet", tmp_path / "e.parquet", -1, capsys)
    assert code == 2 and "--workers -1" in err and not (tmp_path / "e.parquet").exists()


def test_a_line_from_shared_parts_is_the_full_encoding(cube_model_dir):
    """Records of failures with the same states share their fields' JSON; each line is still
    exactly record_json of the record, and a record whose shared field is replaced is written
    as it now is."""
    from pipeline.causal.model import CausalModel
    from pipeline.explain.records import WRITTEN_FIELDS, _written_line, explanation_record, record_json
    from pipeline.explain.search import Explainer, SearchSettings

    ex = Explainer(CausalModel.load(cube_model_dir), SearchSettings())
    a = explanation_record(ex, {"xOff": 0.015, "yOff": 0.0, "dropOff": 0.05, "colorUp": "Red"}, trial_id="t1",
                           source="sim")
    # dropOff beyond the trained range: the end interval, flagged
    b = explanation_record(ex, {"xOff": 0.0151, "yOff": 0.0001, "dropOff": 0.5, "colorUp": "Red"}, trial_id="t2",
                           source="real", robot="tiago", with_tree=True)
    for r in (a, b, explanation_record(ex, {"xOff": 0.015, "yOff": 0.0, "dropOff": 0.05}, with_tree=False)):
        assert _written_line(r) == record_json({k: r[k] for k in WRITTEN_FIELDS})
    assert b["outside_range"] == ["dropOff"] and '"outside_range":["dropOff"]' in _written_line(b)
    c = explanation_record(ex, {"xOff": 0.015, "yOff": 0.0, "dropOff": 0.05, "colorUp": "Red"}, trial_id="t3")
    assert c.shared is a.shared and c["other_solutions"] is a["other_solutions"]
    c["sentence"] = "changed after the search"
    c["p_now"] = float("nan")
    assert _written_line(c) == record_json({k: c[k] for k in WRITTEN_FIELDS})
    assert '"sentence":"changed after the search"' in _written_line(c) and '"p_now":null' in _written_line(c)
    assert '"sentence":"changed after the search"' not in _written_line(a)


def test_a_worker_that_dies_is_a_named_error_and_leaves_no_output(cube_model_dir, small_batches, tmp_path, capsys,
                                                                   monkeypatch):
    """Worker processes that die (here: every one at start-up, as under SIGKILL or the OOM
    killer) are replaced and the part retried; once a part's retries are spent, the stage ends
    with exit 2 and WorkerDiedError's message, not a traceback."""
    import os

    import pipeline.cli.explain as cli
    from pipeline.workers import RETRIES, Pool

    monkeypatch.setattr(cli, "_pool", lambda n: Pool(n, keep_idle=True, initializer=os._exit, initargs=(9,)))
    trials = cube_model_dir.parent / "trials.parquet"
    out = tmp_path / "dead" / "cube_stacking.parquet"
    code, err = run_stage(cube_model_dir, trials, out, 2, capsys)
    assert code == 2, err
    assert "a worker process died" in err and "jobs unfinished" in err and "Traceback" not in err
    assert f"died (killed by a signal, or out of memory) {RETRIES + 1} time(s) running job " in err
    assert f"gave up after {RETRIES} retries" in err
    assert not out.exists() and not out.with_suffix(".jsonl").exists()
    # no part folder left beside the outputs
    assert not [p for p in out.parent.glob("*") if ".parts." in p.name]
