"""Start-up of the `whyfail` command: `whyfail --help` and `whyfail STAGE --help`, from process
start to exit, against two baselines of the same interpreter: a bare `python -c pass` (the
floor) and an argparse-only command printing its help (`import argparse`, a parser with a
subcommand and a few options, `--help`: the least a help of any argparse tool costs).

    python benchmarks/startup.py [--repeat 5]

Each command runs `--repeat` times in a fresh process; the best wall time and the best CPU
time (user + system of the child) are printed. Under load the CPU time is the steadier figure.
Goal: every line <= 0.3 s. Prints each command's ratio to the argparse baseline (CPU). Ends
with one JSON line.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipeline.cli import COMMANDS  # noqa: E402

GOAL_S = 0.3
# The baseline: argparse alone, a parser like a stage's, printing its help.
ARGPARSE_ONLY = (
    "import argparse, sys\n"
    "p = argparse.ArgumentParser(prog='tool')\n"
    "s = p.add_subparsers(dest='cmd').add_parser('stage', help='a stage')\n"
    "s.add_argument('--params', metavar='FILE', help='params file')\n"
    "s.add_argument('--out', metavar='DIR', help='output folder')\n"
    "s.add_argument('inputs', nargs='+', help='input files')\n"
    "p.parse_args(['stage', '--help'])\n"
)


def timed(cmd: list[str], repeat: int) -> tuple[float, float]:
    """Best wall and best CPU seconds of `repeat` runs of `cmd`."""
    walls, cpus = [], []
    for _ in range(repeat):
        r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        t = time.perf_counter()
        subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=True)
        walls.append(time.perf_counter() - t)
        r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpus.append(r1.ru_utime - r0.ru_utime + r1.ru_stime - r0.ru_stime)
    return min(walls), min(cpus)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    whyfail = [sys.executable, "-c", "import sys; from pipeline.cli import main; sys.exit(main())"]
    runs = {
        "python -c pass (floor)": [sys.executable, "-c", "pass"],
        "argparse --help (baseline)": [sys.executable, "-c", ARGPARSE_ONLY],
        "whyfail --help": [*whyfail, "--help"],
    }
    runs |= {f"whyfail {s} --help": [*whyfail, s, "--help"] for s in COMMANDS}
    figures = {}
    print(f"{'command':32} {'wall s':>8} {'CPU s':>8} {'x argparse':>10}")
    base_cpu = None
    for name, cmd in runs.items():
        wall, cpu = timed(cmd, args.repeat)
        figures[name] = {"wall_s": round(wall, 3), "cpu_s": round(cpu, 3)}
        if name.startswith("argparse"):
            base_cpu = cpu
        ratio = f"{cpu / base_cpu:10.2f}" if base_cpu and name.startswith("whyfail") else ""
        if ratio:
            figures[name]["cpu_ratio_to_argparse"] = round(cpu / base_cpu, 2)
        print(f"{name:32} {wall:8.3f} {cpu:8.3f} {ratio}")
    stages = [v for k, v in figures.items() if k.startswith("whyfail")]
    worst_wall = max(v["wall_s"] for v in stages)
    worst_cpu = max(v["cpu_s"] for v in stages)
    print(f"slowest: wall {worst_wall:.3f} s, CPU {worst_cpu:.3f} s (goal <= {GOAL_S} s)")
    print(json.dumps({"benchmark": "startup", "figures": figures, "worst_wall_s": worst_wall, "worst_cpu_s": worst_cpu,
                      "worst_cpu_ratio_to_argparse": round(worst_cpu / base_cpu, 2) if base_cpu else None,
                      "goal_s": GOAL_S, "goal_met_wall": worst_wall <= GOAL_S, "goal_met_cpu": worst_cpu <= GOAL_S}))


if __name__ == "__main__":
    main()
