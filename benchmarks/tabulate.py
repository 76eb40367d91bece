"""Benchmark: `whyfail tabulate` against the read limit, side by side in one run.

The read limit is a loop that only iterates the same MCAP files with the mcap reader
(CRCs validated, as the stage does) and json-decodes every message. Both run as child
processes, so their wall time and peak RSS are measured the same way.

    .venv/bin/python benchmarks/tabulate.py                      # 100k and 800k trials
    .venv/bin/python benchmarks/tabulate.py --trials 100000 --traj-trials 5000

Inputs are synthetic trials written with TrialWriter (10,000 trials a file, like simulate's
chunks), cached under --work. Two sets: trials only (the ratio for trial rows) and trials
that all carry a 30-sample, 2-body trajectory (the ratio for trajectory rows).
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
PER_FILE = 10_000

BASELINE = r"""
import json, sys
from pathlib import Path
from mcap.reader import make_reader
n = 0
for d in sys.argv[1:]:
    for p in sorted(Path(d).glob("*.mcap")):
        with open(p, "rb") as f:
            for _s, _c, m in make_reader(f, validate_crcs=True).iter_messages(log_time_order=False):
                json.loads(m.data)
                n += 1
print(n)
"""


# The stage's own work without the CLI's start-up (which imports every stage's module).
BARE = r"""
import sys
from pipeline.tables import ParquetSink, find_recordings, tabulate
sink = ParquetSink(sys.argv[2] + "/t.parquet", sys.argv[2] + "/j.parquet")
tabulate(find_recordings([sys.argv[1]]), sink, batch_rows=int(sys.argv[3]))
sink.close()
"""


def make_files(folder: Path, trials: int, with_traj: bool) -> None:
    """Synthetic cube_stacking trials, PER_FILE a file (cached: skipped if already there)."""
    from pipeline import schema
    from pipeline.recording.writer import TrialWriter
    from pipeline.tasks import load_task
    from pipeline.trajectory import Trajectory

    done = folder / "DONE"
    if done.exists():
        return
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir(parents=True)
    spec = load_task("cube_stacking")
    rng = np.random.default_rng(0)
    t = np.arange(30) / 30.0
    colors = spec.variable("colorUp").categories
    for i, start in enumerate(range(0, trials, PER_FILE)):
        with open(folder / schema.chunk_name(i), "wb") as f:
            w = TrialWriter(f, spec, {"benchmark": True})
            for k in range(start, min(start + PER_FILE, trials)):
                x, y, d = rng.uniform(-0.03, 0.03), rng.uniform(-0.03, 0.03), rng.uniform(0.004, 0.1)
                trial = {
                    "trial_id": f"cube_stacking-bench-s0-{k:07d}", "task": "cube_stacking", "source": "sim",
                    "robot": None, "operator": None, "seed": 0, "profile": "bench", "timestamp": None,
                    "notes": None, "steps": 88, "sim_seconds": 0.37, "capped": False,
                    "xOff": x, "yOff": y, "dropOff": d,
                    "colorUp": colors[k % 4], "colorDown": colors[(k // 4) % 4],
                    "onTop": bool(abs(x) < 0.02 and abs(y) < 0.02),
                }
                traj = None
                if with_traj:
                    pos = np.stack([np.zeros((30, 3)), np.c_[np.full(30, x), np.full(30, y), 0.05 + d * (1 - t)]])
                    traj = Trajectory(spec.bodies, t, pos, np.tile([0.0, 0.0, 0.0, 1.0], (2, 30, 1)))
                w.write_trial(trial, traj)
            w.finish()
    done.write_text("ok\n")


def measure(cmd: list[str]) -> tuple[float, float, float, str]:
    """Wall seconds, CPU seconds, peak RSS (MB, from wait4) and stdout of a child process."""
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, cwd=ROOT)
    out = p.stdout.read()
    _, status, ru = os.wait4(p.pid, 0)
    p.returncode = os.waitstatus_to_exitcode(status)
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise SystemExit(f"{' '.join(cmd[:4])} failed with exit code {p.returncode}")
    return wall, ru.ru_utime + ru.ru_stime, ru.ru_maxrss / 1024.0, out.decode()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, nargs="+", default=[100_000, 800_000])
    ap.add_argument("--traj-trials", type=int, default=20_000, help="trials with trajectories in the second set")
    ap.add_argument("--work", default="/tmp/whyfail-bench-tabulate")
    ap.add_argument("--batch-rows", type=int, default=65536)
    args = ap.parse_args()
    work = Path(args.work)
    py = sys.executable
    whyfail = [py, "-c", "import sys; from pipeline.cli import main; sys.exit(main())"]
    sets = [(f"trials-{n}", n, False) for n in args.trials] + [(f"traj-{args.traj_trials}", args.traj_trials, True)]
    rows = []
    for name, n, with_traj in sets:
        folder = work / name
        t0 = time.perf_counter()
        make_files(folder, n, with_traj)
        print(f"{name}: inputs ready ({time.perf_counter() - t0:.1f} s; {sum(f.stat().st_size for f in folder.glob('*.mcap')) / 1e6:.1f} MB)", flush=True)
        params = work / "params.yaml"
        params.write_text(f"tabulate:\n  batch_rows: {args.batch_rows}\n")
        base_s, base_cpu, base_mb, base_out = measure([py, "-c", BASELINE, str(folder)])
        out = work / f"out-{name}"
        stage_s, stage_cpu, stage_mb, _ = measure([*whyfail, "tabulate", "--params", str(params), str(folder), "--out", str(out)])
        out.mkdir(parents=True, exist_ok=True)
        bare_s, bare_cpu, bare_mb, _ = measure([py, "-c", BARE, str(folder), str(out), str(args.batch_rows)])
        import pyarrow.parquet as pq

        n_trials = pq.ParquetFile(out / "trials.parquet").metadata.num_rows
        n_traj = pq.ParquetFile(out / "trajectories.parquet").metadata.num_rows
        unit, count = ("trajectory rows", n_traj) if with_traj else ("trial rows", n_trials)
        rows.append((name, unit, count, base_cpu, base_s, stage_s, base_mb, stage_mb, stage_cpu, bare_s, bare_cpu, bare_mb))
        print(
            f"{name}: {count:,} {unit} ({n_trials:,} trials), {int(base_out):,} messages | read limit {base_s:.2f} s wall, "
            f"{base_cpu:.2f} s CPU, {base_mb:.0f} MB peak RSS | tabulate {stage_s:.2f} s wall, {stage_cpu:.2f} s CPU, "
            f"{stage_mb:.0f} MB | ratio stage/limit wall {stage_s / base_s:.2f}, CPU {stage_cpu / base_cpu:.2f} | "
            f"without the CLI start-up {bare_s:.2f} s wall, {bare_cpu:.2f} s CPU, {bare_mb:.0f} MB "
            f"(ratio wall {bare_s / base_s:.2f}, CPU {bare_cpu / base_cpu:.2f})",
            flush=True,
        )
        shutil.rmtree(out, ignore_errors=True)
    print("\nset | rows | read limit wall/CPU s | whyfail tabulate wall/CPU s | ratio wall/CPU | "
          "tables.tabulate alone wall/CPU s | ratio wall/CPU | peak RSS limit/CLI/alone MB")
    for name, unit, count, bc, b, s, bm, sm, sc, xs, xc, xm in rows:
        print(f"{name} | {count:,} {unit} | {b:.2f}/{bc:.2f} | {s:.2f}/{sc:.2f} | {s / b:.2f}/{sc / bc:.2f} | "
              f"{xs:.2f}/{xc:.2f} | {xs / b:.2f}/{xc / bc:.2f} | {bm:.0f}/{sm:.0f}/{xm:.0f}")


if __name__ == "__main__":
    main()
