"""`whyfail review` end to end: simulate, tabulate, learn, explain, review; real trials with and without a bag."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import urllib.request
from pathlib import Path

import pandas as pd
import pytest

os.environ.setdefault("RERUN_ANALYTICS", "0")

from review_helpers import column, free_port, read_rrd  # noqa: E402 (tests/review/review_helpers.py)

from pipeline.cli import main as whyfail  # noqa: E402
from pipeline.review.log import trial_root  # noqa: E402


def test_review_command_end_to_end(cube_data, cube_model, tmp_path, capsys):
    import yaml

    root, trials, _ = cube_data
    models = cube_model
    params = tmp_path / "params.yaml"
    params.write_text(yaml.safe_dump({
        "explain": {"epsilon": 0.5, "min_support": 1, "trees": "all"},
        "review": {"failures": 3, "rate_hz": 15, "replay_hz": None},
    }))
    expl = tmp_path / "explanations" / "cube_stacking.parquet"
    assert whyfail(["explain", str(models), "--trials", str(root / "data" / "trials.parquet"), "--out", str(expl),
                    "--no-closed-loop", "--params", str(params)]) == 0
    jsonl = expl.with_suffix(".jsonl")
    records = [json.loads(line) for line in jsonl.read_text().splitlines()]
    out = tmp_path / "review" / "cube.rrd"
    capsys.readouterr()
    assert whyfail(["review", str(models), "--data", str(root / "data"), "--explanations", str(jsonl),
                    "--save", str(out), "--params", str(params)]) == 0
    assert f"wrote {out} (3 trial(s))" in capsys.readouterr().out
    ents = read_rrd(out)
    for rec in records[:3]:
        base = "/" + trial_root(rec["trial_id"])
        text = column(ents[f"{base}/explanation"], "TextDocument:text")[0][0]
        assert rec["sentence"] in text
        assert f"P(success) now: **{rec['p_now']:.3f}**" in text
        labels = column(ents[f"{base}/tree/nodes"], "Points2D:labels")[0]
        # every node drawn, or counted in a "+k more" / "(+k)" label of a folded tree
        folded = sum(int(x.split()[0][1:]) for x in labels if x.endswith(" more"))
        folded += sum(int(x.rsplit("(+", 1)[1][:-1]) for x in labels if x.endswith(")"))
        drawn = sum(1 for x in labels if not x.endswith(" more"))
        assert drawn + folded == len(rec["tree"]) and labels[0].startswith("failure ")
        # 15 Hz: at most one pose per 1/15 s, plus the last one.
        rows = [r for r in ents[f"{base}/world/cube_up"] if not r["_static"]]
        t = [r["sim_time"].total_seconds() for r in rows]
        assert len(rows) >= 2 and len(t) <= int(t[-1] * 15) + 2
        if rec["found"]:
            assert any(k.startswith(f"{base}/world/ghost/") for k in ents)
    assert len([k for k in ents if k.endswith("/explanation")]) == 3
    from pipeline.causal.model import CausalModel

    m = CausalModel.load(models)
    parents = m.parents("onTop")
    data = column(ents["/model/cpt"], "Tensor:data")[0][0]
    assert data["shape"] == ([len(m.states(v)) for v in parents] or [1])
    assert data["names"] == (parents or ["onTop"])
    # A trial that does not exist is named, exit 2, nothing written.
    bad = tmp_path / "review" / "bad.rrd"
    assert whyfail(["review", str(models), "--data", str(root / "data"), "--explanations", str(jsonl),
                    "--trial", "no-such-trial", "--save", str(bad)]) == 2
    assert "no-such-trial" in capsys.readouterr().err and not bad.exists()
    assert whyfail(["review", str(models), "--failures", "-1", "--save", str(bad)]) == 2
    assert "--failures must be 0 or more" in capsys.readouterr().err and not bad.exists()
    # --serve: the command prints the loopback address, serves, and stops its server on SIGINT.
    web = free_port()
    cmd = [str(Path(sys.executable).with_name("whyfail")), "review", str(models), "--data", str(root / "data"),
           "--explanations", str(jsonl), "--failures", "2", "--serve", "--web-port", str(web)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, start_new_session=True)
    try:
        line = proc.stdout.readline()
        assert line.strip() == (f"serving 2 trial(s) at http://127.0.0.1:{web}/"
                                f"?url=http%3A%2F%2F127.0.0.1%3A{web}%2Fcube_stacking.rrd&persist=0&notebook=0&hide_welcome_screen")
        with urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=10) as r:
            assert r.status == 200
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=30) == 0
        with pytest.raises(OSError):
            socket.create_connection(("127.0.0.1", web), timeout=1).close()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def test_real_trials_with_and_without_a_bag(cube_model, tmp_path, capsys):
    """Real trials (the shipped operator sheet, ingested with its ROS 2 bags): a trial with a bag
    replays its recorded trajectory, one without shows its setup."""
    sheet = Path(__file__).resolve().parents[2] / "recordings" / "real" / "cube_stacking" / "tiago-2026-11-30.csv"
    if not sheet.exists():
        pytest.skip("no shipped real cube sheet")
    assert whyfail(["ingest", str(sheet), "--out", str(tmp_path / "rec")]) == 0
    assert whyfail(["tabulate", str(tmp_path / "rec"), "--out", str(tmp_path / "data")]) == 0
    trials = pd.read_parquet(tmp_path / "data" / "trials.parquet")
    traj = pd.read_parquet(tmp_path / "data" / "trajectories.parquet")
    with_bag = trials[trials["has_trajectory"]].iloc[0]
    without = trials[~trials["has_trajectory"]].iloc[0]
    empty = tmp_path / "none.jsonl"
    empty.write_text("")
    out = tmp_path / "real.rrd"
    assert whyfail(["review", str(cube_model), "--data", str(tmp_path / "data"), "--explanations", str(empty),
                    "--trial", with_bag["trial_id"], "--trial", without["trial_id"], "--save", str(out)]) == 0
    ents = read_rrd(out)
    bag = "/" + trial_root(with_bag["trial_id"])
    rows = [r for r in ents[f"{bag}/world/cube_up"] if not r["_static"]]
    n = int(((traj["trial_id"] == with_bag["trial_id"]) & (traj["body"] == "cube_up")).sum())
    assert len(rows) == n > 1
    text = column(ents[f"{bag}/explanation"], "TextDocument:text")[0][0]
    assert f"(real, robot {with_bag['robot']})" in text and "No recorded trajectory" not in text
    setup = "/" + trial_root(without["trial_id"])
    assert [r for r in ents[f"{setup}/world/cube_up"] if not r["_static"]] == []
    assert column(ents[f"{setup}/world/cube_up"], "Transform3D:translation")[0][0][0] == pytest.approx(without["xOff"], abs=1e-6)
