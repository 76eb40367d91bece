"""Ray against the process pool: the whole `whyfail simulate` command on the same cores.

Side by side in one run, the same plan (task, trials, chunk size, seed) from the same start
(an empty output folder, a fresh process), rounds alternating pool and Ray so both see the
same load on a shared machine:
  pool: `whyfail simulate TASK --workers W` (W spawned processes);
  ray:  `whyfail simulate TASK --workers W --executor ray`, a local Ray of W CPUs started by
        the command (or the cluster in RAY_ADDRESS), its start-up and shut-down included.
Each side's time is the process's wall time, start to exit (the chunks written); the ratio is
the pool's time over Ray's (Ray's share of the pool's trials per second). The two folders'
chunks are compared byte for byte.

Then the per-task overhead of each executor, measured on empty jobs (a job that returns
`--payload` bytes at once), and its extrapolation to a cluster: with C cores and chunks of
T seconds, the driver must hand out C / T chunks a second; it keeps up while C / T x overhead
is well below 1.

    .venv/bin/python benchmarks/simulate.py --executor ray [--task sphere_dropping]
        [--trials 40000] [--chunk-size 10000] [--workers 2] [--rounds 2]

Ends with one JSON line of the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

WHYFAIL = [sys.executable, "-c", "import sys; from pipeline.cli import main; sys.exit(main(sys.argv[1:]))"]


def run_command(task: str, trials: int, chunk: int, workers: int, executor: str, out: Path) -> float:
    """Wall seconds of one whole `whyfail simulate` process (start to exit)."""
    shutil.rmtree(out, ignore_errors=True)
    env = {**os.environ, "CI": "true"}
    cmd = [*WHYFAIL, "simulate", task, "--trials", str(trials), "--chunk-size", str(chunk), "--workers",
           str(workers), "--executor", executor, "--out", str(out)]
    t0 = time.perf_counter()
    done = subprocess.run(cmd, env=env, capture_output=True, text=True)
    seconds = time.perf_counter() - t0
    if done.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({done.returncode}):\n{done.stderr[-2000:]}")
    return seconds


def _empty_job(payload: int) -> bytes:
    return b"x" * payload


def pool_overhead(jobs: int, workers: int, payload: int) -> float:
    """Seconds per empty job on the spawned pool, the pool's start-up excluded."""
    from pipeline.workers import Pool

    with Pool(workers, keep_idle=True) as pool:
        list(pool.run(_empty_job, [(payload,)] * workers))  # the workers started
        t0 = time.perf_counter()
        list(pool.run(_empty_job, [(payload,)] * jobs))
        seconds = time.perf_counter() - t0
    return seconds / jobs


def ray_overhead(jobs: int, workers: int, payload: int) -> float:
    """Seconds per empty job as Ray tasks (the window of pipeline.cluster), Ray's start-up excluded."""
    from pipeline import cluster

    with cluster.connected(workers) as ray:
        task = ray.remote(num_cpus=1)(_empty_job)
        ray.get([task.remote(payload) for _ in range(workers)])  # workers started
        t0 = time.perf_counter()
        list(cluster.map_in_order(_empty_job, [(payload,)] * jobs, workers))
        seconds = time.perf_counter() - t0
    return seconds / jobs


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--executor", choices=["ray"], default="ray")
    ap.add_argument("--task", default="sphere_dropping")
    ap.add_argument("--trials", type=int, default=40_000)
    ap.add_argument("--chunk-size", type=int, default=10_000)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--overhead-jobs", type=int, default=400)
    ap.add_argument("--payload", type=int, default=1_000_000, help="bytes an empty job returns (a chunk's size)")
    args = ap.parse_args(argv)

    root = Path(tempfile.mkdtemp(prefix="whyfail-bench-ray-"))
    try:
        times: dict[str, list[float]] = {"process": [], "ray": []}
        for r in range(args.rounds):
            for executor in ("process", "ray") if r % 2 == 0 else ("ray", "process"):
                s = run_command(args.task, args.trials, args.chunk_size, args.workers, executor, root / executor)
                times[executor].append(s)
                print(f"round {r + 1}: {executor:7s} {s:8.1f} s  {args.trials / s:7.0f} trials/s", flush=True)
        same = sorted((root / "process").iterdir()) and all(
            (root / "ray" / p.name).read_bytes() == p.read_bytes() for p in (root / "process").glob("chunk-*.mcap"))
        best = {k: min(v) for k, v in times.items()}
        ratios = [p / r for p, r in zip(times["process"], times["ray"])]
        ratio = best["process"] / best["ray"]
        print(f"Ray / pool trials per second: best {ratio:.2f}, per round {', '.join(f'{x:.2f}' for x in ratios)}; "
              f"chunks byte-identical: {bool(same)}")
        po = pool_overhead(args.overhead_jobs, args.workers, args.payload)
        ro = ray_overhead(args.overhead_jobs, args.workers, args.payload)
        chunk_s = best["process"] * args.workers / (args.trials / args.chunk_size)
        print(f"per-task overhead (empty jobs returning {args.payload} bytes): pool {po * 1e3:.2f} ms, "
              f"Ray {ro * 1e3:.2f} ms; one chunk of {args.chunk_size} takes ~{chunk_s:.1f} core-s")
        for cores in (2, 16, 100):
            load = cores / chunk_s * ro
            print(f"  {cores:3d} cores: the driver hands out {cores / chunk_s:.1f} chunks/s, "
                  f"{load * 100:.1f} % of its time in Ray's per-task overhead")
        print(json.dumps({
            "benchmark": "simulate_ray", "task": args.task, "trials": args.trials, "chunk_size": args.chunk_size,
            "workers": args.workers, "seconds_pool": times["process"], "seconds_ray": times["ray"],
            "ratio_best": round(ratio, 3), "ratios": [round(x, 3) for x in ratios], "identical": bool(same),
            "overhead_ms_pool": round(po * 1e3, 3), "overhead_ms_ray": round(ro * 1e3, 3),
            "chunk_core_seconds": round(chunk_s, 2),
            "driver_load_100_cores": round(100 / chunk_s * ro, 4),
        }))
    finally:
        shutil.rmtree(root, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
