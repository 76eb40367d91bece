"""The paper run, timed: 20,000 cubes and 800,000 spheres through every stage, as documented.

    .venv/bin/python benchmarks/paper_run.py                 # the full run (20+ min on 2 cores)
    .venv/bin/python benchmarks/paper_run.py --scale 0.005   # 100 cubes, 4,000 spheres: a check

In a temporary copy of the repository (the files git tracks, a fresh git repository, no DVC
cache) it runs the README's command,

    dvc exp run -S simulate.trials.cube_stacking=20000 -S simulate.trials.sphere_dropping=800000

with the counts multiplied by --scale, and times each stage from DVC's "Running stage" lines
(wall time from one stage's start to the next's; the last stage ends when the command
exits), the whole command (wall, and the CPU time of all its child processes), and reports
the simulate rates (trials per second of wall time) and the disk size of the recordings and
tables. Every other parameter is params.yaml's. Ends with one JSON line of the figures and
the goals (20,000 cubes simulated in < 1 min, 800,000 spheres in < 45 min; judged only at
--scale 1).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PAPER = {"cube_stacking": 20_000, "sphere_dropping": 800_000}
STAGE = re.compile(r"Running stage '([^']+)'")


def copy_repo(dest: Path) -> None:
    """The files git tracks, into a fresh git repository at `dest` (one commit)."""
    files = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout
    for rel in filter(None, files.decode().split("\0")):
        src = ROOT / rel
        if src.is_file():
            (dest / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / rel)
    env = git_env()
    for cmd in (["git", "init", "-q"], ["git", "add", "-A"], ["git", "commit", "-qm", "paper run"]):
        subprocess.run(cmd, cwd=dest, check=True, env=env, capture_output=True)


def git_env() -> dict[str, str]:
    env = dict(os.environ)
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    env.update(DVC_NO_ANALYTICS="1", RERUN_ANALYTICS="0", MPLBACKEND="Agg", CI="true",
               GIT_AUTHOR_NAME="whyfail", GIT_AUTHOR_EMAIL="bench@whyfail.invalid",
               GIT_COMMITTER_NAME="whyfail", GIT_COMMITTER_EMAIL="bench@whyfail.invalid")
    return env


def size_mb(path: Path) -> float:
    return round(sum(f.stat().st_size for f in path.rglob("*") if f.is_file()) / 1e6, 2) if path.exists() else 0.0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scale", type=float, default=1.0, help="fraction of the paper's trial counts (1 = the paper run)")
    ap.add_argument("--keep", metavar="DIR", help="run in DIR (kept) instead of a temporary folder")
    args = ap.parse_args()
    trials = {t: max(1, int(round(n * args.scale))) for t, n in PAPER.items()}
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="whyfail-paper-run-"))
    work.mkdir(parents=True, exist_ok=True)
    copy_repo(work)
    cmd = ["dvc", "exp", "run", *[x for t, n in trials.items() for x in ("-S", f"simulate.trials.{t}={n}")]]
    print(f"{' '.join(cmd)}   (in {work})", flush=True)
    marks: list[tuple[str, float]] = []
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, cwd=work, env=git_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    tail: list[str] = []
    for line in p.stdout:
        tail = (tail + [line])[-40:]
        m = STAGE.search(line)
        if m:
            marks.append((m.group(1), time.perf_counter() - t0))
            print(f"{marks[-1][1]:8.1f} s  {m.group(1)}", flush=True)
    _, status, ru = os.wait4(p.pid, 0)
    total = time.perf_counter() - t0
    if os.waitstatus_to_exitcode(status) != 0:
        print("".join(tail), file=sys.stderr)
        raise SystemExit(f"dvc exp run failed (exit {os.waitstatus_to_exitcode(status)})")
    ends = [t for _, t in marks[1:]] + [total]
    stages = {name: round(end - start, 2) for (name, start), end in zip(marks, ends)}
    sim = {t: stages.get(f"simulate@{t}") for t in trials}
    rates = {t: round(trials[t] / s, 1) if s else None for t, s in sim.items()}
    for name, s in stages.items():
        print(f"{name:<28} {s:9.1f} s")
    print(f"total {total:.1f} s wall ({total / 60:.1f} min), {ru.ru_utime + ru.ru_stime:.1f} s CPU of its processes; "
          f"simulate rates {rates} trials/s")
    full = args.scale == 1.0
    goals = {
        "cube_20000_simulate_s": {"goal": 60.0, "value": sim["cube_stacking"] if full else None,
                                  "met": bool(full and sim["cube_stacking"] and sim["cube_stacking"] < 60.0)},
        "sphere_800000_simulate_s": {"goal": 2700.0, "value": sim["sphere_dropping"] if full else None,
                                     "met": bool(full and sim["sphere_dropping"] and sim["sphere_dropping"] < 2700.0)},
    }
    print(json.dumps({
        "benchmark": "paper_run", "scale": args.scale, "trials": trials, "command": " ".join(cmd),
        "stages_s": stages, "total_wall_s": round(total, 1), "total_cpu_s": round(ru.ru_utime + ru.ru_stime, 1),
        "simulate_trials_per_s": rates,
        "disk_mb": {"recordings_sim": size_mb(work / "recordings" / "sim"), "data": size_mb(work / "data")},
        "goals": goals,
    }))
    if not args.keep:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
