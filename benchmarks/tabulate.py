"""Benchmark: `whyfail tabulate` against two read limits, side by side in one run.

Every side runs as a child process over the same MCAP files, so wall time, CPU time and peak
RSS are measured the same way:
- limit 1, decompress: walk the records, zstd-decompress every chunk and check its CRC;
  nothing is parsed (the floor for any reader of these files);
- limit 2, decompress + Arrow JSON: the same, then split the chunk into messages and decode
  each chunk's trial messages (and trajectory messages) with Arrow's JSON reader and the
  stage's explicit schemas: the stage's decoding alone, without its checks, its table
  building and the Parquet writing;
- reference (not a limit): mcap's pure-Python reader with CRCs validated plus json.loads of
  every message, a slower implementation of the same reading;
- whyfail tabulate as a command (process start to Parquet files written), and
  pipeline.tables.tabulate alone (without the CLI's start-up);
- the command of the code before `--workers` (`--baseline`, a commit exported with
  `git archive` into a temporary folder and run with PYTHONPATH there) against this code on
  every core (`--workers 0`), side by side on the same files, the tables compared byte for
  byte (goal: 1.8x faster on 2 cores, the same bytes).

    .venv/bin/python benchmarks/tabulate.py                      # 100k and 800k trials
    .venv/bin/python benchmarks/tabulate.py --trials 100000 --traj-trials 5000
    # only baseline against this code, on given recordings (labels relative to --cwd):
    .venv/bin/python benchmarks/tabulate.py --cwd /work/paperrun --task sphere_dropping \
        --recordings recordings/sim/sphere_dropping recordings/real/sphere_dropping

Inputs are synthetic trials written with TrialWriter (10,000 trials a file, like simulate's
chunks), cached under --work. Two sets: trials only (the ratio for trial rows) and trials
that all carry a 30-sample, 2-body trajectory (the ratio for trajectory rows). Goal: the
command within 1.5x of limit 2 (CPU) and 800,000 trials in under 60 s. Ends with one JSON
line of the figures and goals.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
PER_FILE = 10_000
# The last commit before tabulate ran on worker processes.
BASELINE_REV = "c144a9b9ed73fbc5c79ce3079c2bb144a8974596"
CLI = "import sys; from pipeline.cli import main; sys.exit(main())"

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


# Limit 1: every chunk's bytes read, decompressed and CRC-checked; nothing parsed.
DECOMPRESS = r"""
import struct, sys, zlib
from pathlib import Path
import zstandard
dec = zstandard.ZstdDecompressor()
n = 0
for d in sys.argv[1:]:
    for p in sorted(Path(d).glob("*.mcap")):
        with open(p, "rb") as f:
            f.seek(8)
            while True:
                head = f.read(9)
                if len(head) < 9:
                    break
                op, ln = struct.unpack("<BQ", head)
                if op == 0x0F:  # DataEnd
                    break
                body = f.read(ln)
                if op == 0x06:  # Chunk: start, end, uncompressed size, CRC, compression, records
                    _s, _e, size, crc, clen = struct.unpack_from("<QQQII", body, 0)
                    raw = dec.decompress(body[32 + clen + 8 :], max_output_size=size)
                    if zlib.crc32(raw) != crc:
                        raise SystemExit(f"{p}: chunk CRC mismatch")
                    n += 1
print(n)
"""

# Limit 2: limit 1, then the messages split by channel and decoded by Arrow's JSON reader with
# the stage's explicit schemas, one read per chunk and topic (no checks, no Parquet).
ARROW_JSON = r"""
import io, struct, sys, zlib
from pathlib import Path
import pyarrow.json as pj
import zstandard
from pipeline import schema
from pipeline.tables import _TF_ARROW, _trial_arrow_schema
from pipeline.tasks import load_task
opts = {schema.TRIAL_TOPIC: pj.ParseOptions(explicit_schema=_trial_arrow_schema(load_task("cube_stacking")), unexpected_field_behavior="ignore"),
        schema.TRAJECTORY_TOPIC: pj.ParseOptions(explicit_schema=_TF_ARROW, unexpected_field_behavior="ignore")}
dec = zstandard.ZstdDecompressor()
rows = 0
def channel(buf, s):
    cid, = struct.unpack_from("<H", buf, s)
    n, = struct.unpack_from("<I", buf, s + 4)
    return cid, bytes(buf[s + 8 : s + 8 + n]).decode()
for d in sys.argv[1:]:
    for p in sorted(Path(d).glob("*.mcap")):
        topics = {}
        with open(p, "rb") as f:
            f.seek(8)
            while True:
                head = f.read(9)
                if len(head) < 9:
                    break
                op, ln = struct.unpack("<BQ", head)
                if op == 0x0F:
                    break
                body = f.read(ln)
                if op == 0x04:
                    cid, topic = channel(body, 0)
                    topics[cid] = topic
                if op != 0x06:
                    continue
                _s, _e, size, crc, clen = struct.unpack_from("<QQQII", body, 0)
                raw = dec.decompress(body[32 + clen + 8 :], max_output_size=size)
                if zlib.crc32(raw) != crc:
                    raise SystemExit(f"{p}: chunk CRC mismatch")
                by = {}
                q, end = 0, len(raw)
                while q < end:
                    rop, rln = struct.unpack_from("<BQ", raw, q)
                    s = q + 9
                    if rop == 0x05:
                        cid, = struct.unpack_from("<H", raw, s)
                        by.setdefault(cid, []).append(raw[s + 22 : s + rln])
                    elif rop == 0x04:
                        cid, topic = channel(raw, s)
                        topics[cid] = topic
                    q = s + rln
                for cid, datas in by.items():
                    t = pj.read_json(io.BytesIO(b"\n".join(datas)), parse_options=opts[topics[cid]])
                    rows += t.num_rows
print(rows)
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


def measure(cmd: list[str], cwd: Path = ROOT, env: dict | None = None) -> tuple[float, float, float, str]:
    """Wall seconds, CPU seconds (the child's and its worker processes'), peak RSS (MB, from
    wait4) and stdout of a child process."""
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, cwd=cwd, env=env)
    out = p.stdout.read()
    _, status, ru = os.wait4(p.pid, 0)
    p.returncode = os.waitstatus_to_exitcode(status)
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise SystemExit(f"{' '.join(cmd[:4])} failed with exit code {p.returncode}")
    return wall, ru.ru_utime + ru.ru_stime, ru.ru_maxrss / 1024.0, out.decode()


def export_baseline(rev: str, into: Path) -> Path:
    """The repository at `rev`, exported with `git archive` into `into` (replaced)."""
    shutil.rmtree(into, ignore_errors=True)
    into.mkdir(parents=True)
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", rev], check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive, check=True)
    return into


def compare(name: str, inputs: list[str], cwd: Path, baseline: Path, work: Path, task: str | None,
            workers: list[int], repeat: int, params: Path) -> dict:
    """The baseline's command against this code's (each `workers` count), alternated `repeat`
    times on the same files; the best wall time of each, the tables compared byte for byte."""
    py = sys.executable
    env = {**os.environ, "WHYFAIL_PROGRESS": "0"}
    sides = [("baseline", baseline, [])] + [(f"workers {w}", ROOT, ["--workers", str(w)]) for w in workers]
    extra = ["--task", task] if task else []
    runs: dict[str, list[tuple[float, float, float]]] = {label: [] for label, _, _ in sides}
    outs = {}
    for _ in range(repeat):
        for label, code, flags in sides:
            out = work / f"cmp-{name}-{label.replace(' ', '')}"
            shutil.rmtree(out, ignore_errors=True)
            # -P: a `pipeline` folder in the working folder (a checkout) must not shadow PYTHONPATH
            cmd = [py, "-P", "-c", CLI, "tabulate", "--params", str(params), *inputs, *extra, "--out", str(out), *flags]
            wall, cpu, mb, _ = measure(cmd, cwd=cwd, env={**env, "PYTHONPATH": str(code)})
            runs[label].append((wall, cpu, mb))
            outs[label] = out
    files = ("trials.parquet", "trajectories.parquet")
    ref = [(outs["baseline"] / f).read_bytes() for f in files]
    identical = all([(outs[label] / f).read_bytes() for f in files] == ref for label in outs)
    best = {label: min(r) for label, r in runs.items()}
    b = best["baseline"]
    fig = {"set": name, "identical_bytes": identical, "repeat": repeat,
           "baseline": {"wall_s": round(b[0], 3), "cpu_s": round(b[1], 3), "rss_mb": round(b[2])}}
    for w in workers:
        x = best[f"workers {w}"]
        fig[f"workers_{w}"] = {"wall_s": round(x[0], 3), "cpu_s": round(x[1], 3), "rss_mb": round(x[2]),
                               "speedup_wall": round(b[0] / x[0], 2), "cpu_ratio": round(x[1] / b[1], 2)}
        print(f"{name}: baseline {b[0]:.2f} s wall ({b[1]:.2f} s CPU, {b[2]:.0f} MB) | --workers {w}: {x[0]:.2f} s wall "
              f"({x[1]:.2f} s CPU, {x[2]:.0f} MB) | speed-up {b[0] / x[0]:.2f}x | same bytes: {identical}", flush=True)
    for label in outs.values():
        shutil.rmtree(label, ignore_errors=True)
    return fig


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, nargs="+", default=[100_000, 800_000])
    ap.add_argument("--traj-trials", type=int, default=20_000, help="trials with trajectories in the second set")
    ap.add_argument("--work", default="/tmp/whyfail-bench-tabulate")
    ap.add_argument("--batch-rows", type=int, default=65536)
    ap.add_argument("--baseline", default=BASELINE_REV, help="git revision of the code compared against")
    ap.add_argument("--recordings", nargs="+", help="only compare baseline and this code on these MCAP files/folders")
    ap.add_argument("--cwd", default=str(ROOT), help="working folder of the commands (the recording labels)")
    ap.add_argument("--task", help="--task of the commands")
    ap.add_argument("--workers", type=int, nargs="+", default=[0], help="worker counts of this code to time")
    ap.add_argument("--repeat", type=int, default=1, help="runs of each side (alternated; the best is kept)")
    args = ap.parse_args()
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    baseline = export_baseline(args.baseline, work / "baseline-code")
    params = work / "params.yaml"
    params.write_text(f"tabulate:\n  batch_rows: {args.batch_rows}\n")
    goal = {"speedup_wall_2_cores": 1.8}
    if args.recordings:
        fig = compare("recordings", args.recordings, Path(args.cwd), baseline, work, args.task, args.workers,
                      args.repeat, params)
        key = f"workers_{args.workers[0]}"
        sp = fig[key]["speedup_wall"]
        print(json.dumps({"benchmark": "tabulate", "baseline": args.baseline, "compare": [fig], "goals": {
            "speedup_wall": {"goal": goal["speedup_wall_2_cores"], "value": sp, "met": sp >= 1.8, "cores": os.cpu_count()},
            "identical_bytes": {"goal": True, "value": fig["identical_bytes"], "met": fig["identical_bytes"]}}}))
        return
    py = sys.executable
    whyfail = [py, "-c", "import sys; from pipeline.cli import main; sys.exit(main())"]
    sets = [(f"trials-{n}", n, False) for n in args.trials] + [(f"traj-{args.traj_trials}", args.traj_trials, True)]
    rows = []
    figures: list[dict] = []
    compared: list[dict] = []
    for name, n, with_traj in sets:
        folder = work / name
        t0 = time.perf_counter()
        make_files(folder, n, with_traj)
        print(f"{name}: inputs ready ({time.perf_counter() - t0:.1f} s; {sum(f.stat().st_size for f in folder.glob('*.mcap')) / 1e6:.1f} MB)", flush=True)
        lim1_s, lim1_cpu, lim1_mb, lim1_out = measure([py, "-c", DECOMPRESS, str(folder)])
        lim2_s, lim2_cpu, lim2_mb, lim2_out = measure([py, "-c", ARROW_JSON, str(folder)])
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
        figures.append({
            "set": name, "trials": n_trials, "rows": count, "unit": unit, "chunks": int(lim1_out),
            "limit_decompress": {"wall_s": round(lim1_s, 3), "cpu_s": round(lim1_cpu, 3), "rss_mb": round(lim1_mb)},
            "limit_arrow_json": {"wall_s": round(lim2_s, 3), "cpu_s": round(lim2_cpu, 3), "rss_mb": round(lim2_mb)},
            "reference_mcap_json": {"wall_s": round(base_s, 3), "cpu_s": round(base_cpu, 3), "rss_mb": round(base_mb)},
            "tabulate_command": {"wall_s": round(stage_s, 3), "cpu_s": round(stage_cpu, 3), "rss_mb": round(stage_mb)},
            "tabulate_alone": {"wall_s": round(bare_s, 3), "cpu_s": round(bare_cpu, 3), "rss_mb": round(bare_mb)},
            "ratio_cpu_command_vs_decompress": round(stage_cpu / lim1_cpu, 2),
            "ratio_cpu_command_vs_arrow_json": round(stage_cpu / lim2_cpu, 2),
            "ratio_cpu_alone_vs_arrow_json": round(bare_cpu / lim2_cpu, 2),
        })
        print(
            f"{name}: limit 1 (decompress {int(lim1_out)} chunks) {lim1_s:.2f} s wall, {lim1_cpu:.2f} s CPU | "
            f"limit 2 (+ Arrow JSON, {int(lim2_out):,} rows) {lim2_s:.2f} s wall, {lim2_cpu:.2f} s CPU | "
            f"command / limit 1 CPU {stage_cpu / lim1_cpu:.2f}, / limit 2 CPU {stage_cpu / lim2_cpu:.2f}; "
            f"alone / limit 2 CPU {bare_cpu / lim2_cpu:.2f}",
            flush=True,
        )
        print(
            f"{name}: {count:,} {unit} ({n_trials:,} trials), {int(base_out):,} messages | reference (mcap + json.loads) {base_s:.2f} s wall, "
            f"{base_cpu:.2f} s CPU, {base_mb:.0f} MB peak RSS | tabulate {stage_s:.2f} s wall, {stage_cpu:.2f} s CPU, "
            f"{stage_mb:.0f} MB | ratio stage/reference wall {stage_s / base_s:.2f}, CPU {stage_cpu / base_cpu:.2f} | "
            f"without the CLI start-up {bare_s:.2f} s wall, {bare_cpu:.2f} s CPU, {bare_mb:.0f} MB "
            f"(ratio wall {bare_s / base_s:.2f}, CPU {bare_cpu / base_cpu:.2f})",
            flush=True,
        )
        shutil.rmtree(out, ignore_errors=True)
        compared.append(compare(name, [str(folder)], ROOT, baseline, work, None, args.workers, args.repeat, params))
    print("\nset | rows | reference (mcap + json.loads) wall/CPU s | whyfail tabulate wall/CPU s | ratio wall/CPU | "
          "tables.tabulate alone wall/CPU s | ratio wall/CPU | peak RSS limit/CLI/alone MB")
    for name, unit, count, bc, b, s, bm, sm, sc, xs, xc, xm in rows:
        print(f"{name} | {count:,} {unit} | {b:.2f}/{bc:.2f} | {s:.2f}/{sc:.2f} | {s / b:.2f}/{sc / bc:.2f} | "
              f"{xs:.2f}/{xc:.2f} | {xs / b:.2f}/{xc / bc:.2f} | {bm:.0f}/{sm:.0f}/{xm:.0f}")
    trial_sets = [f for f in figures if f["unit"] == "trial rows"]
    worst = max((f["ratio_cpu_command_vs_arrow_json"] for f in trial_sets), default=None)
    big = max(trial_sets, key=lambda f: f["trials"], default=None)
    goals = {
        "ratio_cpu_command_vs_arrow_json": {"goal": 1.5, "value": worst, "met": worst is not None and worst <= 1.5},
        # Measured only when a set of 800,000 trials or more ran (None otherwise).
        "trials_800000_wall_s": {"goal": 60.0, "value": big["tabulate_command"]["wall_s"] if big and big["trials"] >= 800_000 else None,
                                 "met": bool(big) and big["trials"] >= 800_000 and big["tabulate_command"]["wall_s"] < 60.0},
    }
    key = f"workers_{args.workers[0]}"
    worst_sp = min((c[key]["speedup_wall"] for c in compared), default=None)
    goals["speedup_wall_vs_baseline"] = {"goal": goal["speedup_wall_2_cores"], "value": worst_sp, "cores": os.cpu_count(),
                                         "met": worst_sp is not None and worst_sp >= 1.8}
    goals["identical_bytes"] = {"goal": True, "value": all(c["identical_bytes"] for c in compared),
                                "met": all(c["identical_bytes"] for c in compared)}
    print(json.dumps({"benchmark": "tabulate", "baseline": args.baseline, "sets": figures, "compare": compared,
                      "goals": goals}))


if __name__ == "__main__":
    main()
