"""The simulate command of this checkout against an earlier commit's, side by side.

    .venv/bin/python benchmarks/simulate_vs_commit.py [--task sphere_dropping] [--trials 10000]
        [--commit 2fb56a9] [--chunk-size 1000] [--new-chunk-size 10000] [--rounds 2]

Checks the baseline commit out into a temporary git worktree and runs, in fresh processes,
alternating round by round, the same user command with each checkout's code on the
PYTHONPATH:

    whyfail simulate TASK --trials N --chunk-size C --workers 1 --out <temporary folder>

(one worker: the CPU time of one core; `CI=true`: no progress bar). Each run is timed from
process start to the last chunk written, as CPU time of the process and its children
(`getrusage`; wall time is also printed). The default baseline, 2fb56a9, is the code of the
21.7-minute paper run; `--new-chunk-size` runs this checkout a second time with the paper
run's sphere chunks (README, the paper run). Ends with one JSON line of the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CLI = "import sys; from pipeline.cli import main; sys.exit(main(sys.argv[1:]))"


def timed_run(code: Path, task: str, trials: int, chunk: int) -> tuple[float, float]:
    """(CPU s, wall s) of one `whyfail simulate` with `code` on the PYTHONPATH."""
    env = {**os.environ, "PYTHONPATH": str(code), "CI": "true", "DVC_NO_ANALYTICS": "1"}
    with tempfile.TemporaryDirectory(prefix="whyfail-bench-") as out:
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        subprocess.run(
            [sys.executable, "-c", CLI, "simulate", task, "--trials", str(trials), "--chunk-size", str(chunk),
             "--workers", "1", "--out", str(Path(out) / "rec")],
            cwd=out, env=env, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )
        wall = time.perf_counter() - t0
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return cpu, wall


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="sphere_dropping")
    ap.add_argument("--trials", type=int, default=10_000)
    ap.add_argument("--commit", default="2fb56a9", help="baseline commit (default: the 21.7-min paper run's code)")
    ap.add_argument("--chunk-size", type=int, default=1000, help="chunk size of both runs")
    ap.add_argument("--new-chunk-size", type=int, default=10_000,
                    help="also run this checkout with this chunk size (0: skip)")
    ap.add_argument("--rounds", type=int, default=2)
    args = ap.parse_args()

    base = Path(tempfile.mkdtemp(prefix="whyfail-baseline-")) / "code"
    subprocess.run(["git", "worktree", "add", "-q", "--detach", str(base), args.commit], cwd=ROOT, check=True)
    runs = {"baseline": (base, args.chunk_size), "this": (ROOT, args.chunk_size)}
    if args.new_chunk_size:
        runs[f"this_chunk_{args.new_chunk_size}"] = (ROOT, args.new_chunk_size)
    cpu: dict[str, list[float]] = {k: [] for k in runs}
    wall: dict[str, list[float]] = {k: [] for k in runs}
    try:
        print(f"{args.task}, {args.trials} trials, one worker; load average {os.getloadavg()[0]:.1f}")
        for r in range(args.rounds):
            for name, (code, chunk) in runs.items():
                c, w = timed_run(code, args.task, args.trials, chunk)
                cpu[name].append(round(c, 2))
                wall[name].append(round(w, 2))
                print(f"round {r + 1}  {name:<22} chunk {chunk:>6}  CPU {c:7.2f} s  wall {w:7.2f} s", flush=True)
    finally:
        subprocess.run(["git", "worktree", "remove", "--force", str(base)], cwd=ROOT, check=False)
        shutil.rmtree(base.parent, ignore_errors=True)
    # each round's runs are back to back: the per-round ratios, and the best of each side
    ratios = {name: sorted(round(b / t, 2) for b, t in zip(cpu["baseline"], cpu[name])) for name in runs if name != "baseline"}
    for name, rs in ratios.items():
        print(f"baseline / {name}: per-round CPU ratios {rs}; best of each {min(cpu['baseline']) / min(cpu[name]):.2f}")
    print(json.dumps({
        "benchmark": "simulate_vs_commit", "task": args.task, "trials": args.trials, "baseline_commit": args.commit,
        "cpu_s": cpu, "wall_s": wall, "baseline_over_this_per_round": ratios,
        "load_average": round(os.getloadavg()[0], 2),
    }))
    return 0


if __name__ == "__main__":
    sys.exit(main())
