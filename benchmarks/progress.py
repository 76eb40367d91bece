"""Which stages need a progress bar, and what a bar costs.

    python benchmarks/progress.py [--root .] [--stages ingest,adapt,...] [--episodes 200]

1. Every command a user waits for, on the default params and the default run's outputs in
   `--root` (after `dvc repro`: models/, data/, explanations/, recordings/real/), writing into
   a temporary folder: its time from process start to exit (wall, and CPU of the process and
   its workers), with stderr on a pseudo-terminal, and whether it drew a bar there.
   Goal: every command over GOAL_S seconds draws one.
2. The same work with the bar on and off, side by side: `whyfail prevent` of `--episodes`
   episodes per profile on the cube model in one process, stderr on a pseudo-terminal (bar)
   and on a pipe (no bar), alternating, best of `--repeat`. Goal: ratio <= GOAL_OVERHEAD.

Timings are noisy on a shared machine: the CPU figures are the steadier ones. Ends with one
JSON line of the figures and the goals.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import select
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# This checkout's code first, also when the command runs in another project folder.
WHYFAIL = [sys.executable, "-c", f"import sys; sys.path.insert(0, {str(ROOT)!r}); from pipeline.cli import main; sys.exit(main())"]
GOAL_S = 5.0
GOAL_OVERHEAD = 1.05


def commands(out: Path) -> dict[str, list[str]]:
    """The stages' commands as dvc.yaml runs them (one of each foreach), outputs into `out`."""
    p = ["--params", "params.yaml"]
    real = "recordings/real/cube_stacking"
    return {
        "ingest": ["ingest", f"{real}/tiago-2026-11-30.csv", f"{real}/ur3-2026-11-30.csv", "--out", str(out / "real"), *p],
        "adapt": ["adapt", "models/cube_stacking", f"{real}/tiago-2026-11-30.mcap", "--robot", "tiago",
                  "--out", str(out / "cube_stacking@tiago"), *p],
        "suggest": ["suggest", "models/cube_stacking@tiago", "--robot", "tiago", "--budget", "10",
                    "--out", str(out / "sheet.csv"), *p],
        "report": ["report", "--metrics", "metrics"],
        **{f"review {t}": ["review", f"models/{t}", "--save", str(out / f"{t}.rrd"), *p]
           for t in ("cube_stacking", "sphere_dropping", "cube_tower")},
        "sim2real": ["sim2real", *[x for t in ("cube_stacking", "sphere_dropping", "cube_tower")
                                   for x in (f"models/{t}", f"data/{t}/trials.parquet")],
                     "--out", str(out / "metrics"), "--plots", str(out / "plots"), *p],
        "prevent": ["prevent", "cube_stacking", "sphere_dropping", "cube_tower", "--out", str(out / "prevention.json"), *p],
    }


def _env(**extra) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("CI", "WHYFAIL_PROGRESS")}
    return {**env, "PYTHONPATH": str(ROOT), "DVC_NO_ANALYTICS": "1", "RERUN_ANALYTICS": "0", "MPLBACKEND": "Agg", **extra}


def run(cmd: list[str], cwd: Path, pty: bool) -> tuple[float, float, str]:
    """Run `cmd` (stdout discarded; stderr on a new pseudo-terminal or a pipe): wall seconds,
    CPU seconds of it and its workers, what stderr received."""
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    if pty:
        master, slave = os.openpty()
        proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=slave, cwd=cwd, env=_env())
        os.close(slave)
        err = b""
        while True:
            ready, _, _ = select.select([master], [], [], 1.0)
            if ready:
                try:
                    data = os.read(master, 65536)
                except OSError:  # EIO: the child closed the terminal
                    break
                if not data:
                    break
                err += data
            elif proc.poll() is not None:
                break
        rc = proc.wait()
        os.close(master)
    else:
        r = subprocess.run(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, cwd=cwd, env=_env())
        rc, err = r.returncode, r.stderr
    wall = time.perf_counter() - t
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    text = err.decode("utf-8", "replace")
    if rc != 0:
        raise SystemExit(f"{' '.join(cmd[3:])}: exit {rc}\n{text[-2000:]}")
    return wall, r1.ru_utime - r0.ru_utime + r1.ru_stime - r0.ru_stime, text


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", type=Path, default=Path.cwd(), help="project folder holding the default run's outputs")
    ap.add_argument("--stages", help="comma-separated subset of the commands (default: all)")
    ap.add_argument("--episodes", type=int, default=200, help="episodes per profile of the overhead run")
    ap.add_argument("--repeat", type=int, default=2)
    args = ap.parse_args()
    root = args.root.resolve()
    if not (root / "models" / "cube_stacking").is_dir():
        raise SystemExit(f"{root}: no models/cube_stacking; run `dvc repro` there first (or give --root)")
    figures: dict[str, dict] = {}
    with tempfile.TemporaryDirectory(prefix="whyfail-progress-") as tmp:
        cmds = commands(Path(tmp))
        chosen = args.stages.split(",") if args.stages else list(cmds)
        for name in chosen:
            wall, cpu, err = run([*WHYFAIL, *cmds[name]], root, pty=True)
            bar = "%|" in err
            figures[name] = {"seconds": round(wall, 2), "cpu_seconds": round(cpu, 2), "bar": bar}
            print(f"{name:24s} {wall:7.2f} s wall {cpu:7.2f} s CPU  bar: {'yes' if bar else 'no'}", flush=True)
        over = [*WHYFAIL, "prevent",
                str(root / "models" / "cube_stacking"), "--episodes", str(args.episodes), "--workers", "1",
                "--params", str(root / "params.yaml"), "--out"]
        on, off = [], []
        for i in range(args.repeat):
            for pty, into in ((True, on), (False, off)) if i % 2 == 0 else ((False, off), (True, on)):
                wall, cpu, err = run([*over, str(Path(tmp) / f"p{i}{pty}.json")], root, pty=pty)
                assert ("%|" in err) == pty, "the bar should show on the terminal only"
                into.append((wall, cpu))
    ratio = min(c for _, c in on) / min(c for _, c in off)
    print(f"prevent, {2 * args.episodes} episodes in one process: bar on {min(w for w, _ in on):.2f} s wall "
          f"{min(c for _, c in on):.2f} s CPU, off {min(w for w, _ in off):.2f} s wall {min(c for _, c in off):.2f} s CPU: "
          f"ratio (CPU) {ratio:.3f}")
    slow_without = sorted(n for n, f in figures.items() if f["seconds"] > GOAL_S and not f["bar"])
    print(json.dumps({
        "stages": figures,
        "bar_overhead_ratio_cpu": round(ratio, 3),
        "goals": {
            f"every command over {GOAL_S:g} s draws a bar": not slow_without,
            "commands over it without a bar": slow_without,
            f"bar overhead ratio <= {GOAL_OVERHEAD}": ratio <= GOAL_OVERHEAD,
        },
    }))


if __name__ == "__main__":
    main()
