"""`whyfail adapt` end to end vs refitting from scratch with pgmpy, side by side.

    python benchmarks/adapt.py [--model models/cube_stacking] [--trials data/cube_stacking/trials.parquet]
                               [--real recordings/real/cube_stacking/tiago.mcap] [--robot tiago] [--rounds 3]

Both run as fresh processes, from process start to the model folder written:
- whyfail: `whyfail adapt MODEL REAL --robot R --out DIR` (load the simulation model, read
  the robot's ingested recording, choose ess and l2 by cross-validation, fit, save);
- baseline: read the same trials table, discretize its sim rows and the robot's real rows
  with the model's intervals, and fit every CPT of the same DAG from scratch with pgmpy's
  DiscreteBayesianEstimator (BDeu, equivalent sample size 10), then save the XMLBIF. It
  chooses nothing by cross-validation (one fit, where adapt makes hundreds of small ones).
Wall time and CPU time (user + system of the child) are printed; the machine is shared, so
CPU time is the steadier figure. Ends with one JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

WHYFAIL = "import sys; from pipeline.cli import main; sys.exit(main(sys.argv[1:]))"
BASELINE = r'''
import sys
import numpy as np, pandas as pd
from pipeline.causal.model import CausalModel
model = CausalModel.load(sys.argv[1])
trials = pd.read_parquet(sys.argv[2])
robot = sys.argv[3]
rows = trials[(trials["source"] == "sim") | ((trials["source"] == "real") & (trials["robot"] == robot))]
rows = rows[model.nodes].dropna()
data = {}
for v in model.nodes:
    if v in model.intervals:
        idx, _ = model.intervals[v].codes(rows[v].to_numpy(np.float64))
        data[v] = np.asarray(model.states(v), dtype=object)[idx]
    elif v == model.outcome:
        data[v] = np.where(rows[v].to_numpy(bool), "True", "False")
    else:
        data[v] = rows[v].astype(str).to_numpy()
df = pd.DataFrame(data)
import pgmpy
from pgmpy.models import DiscreteBayesianNetwork
from pgmpy.parameter_estimator import DiscreteBayesianEstimator
pgmpy.config.set_show_progress(False)
bn = DiscreteBayesianNetwork()
bn.add_nodes_from(model.nodes)
bn.add_edges_from(model.edges)
states = {v: model.states(v) for v in model.nodes}
bn.fit(df, estimator=DiscreteBayesianEstimator(prior_type="BDeu", equivalent_sample_size=10, state_names=states))
bn.save(sys.argv[4], filetype="xmlbif")
'''


def timed(cmd: list[str], env: dict) -> tuple[float, float]:
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, env=env, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", default="models/cube_stacking")
    ap.add_argument("--trials", default="data/cube_stacking/trials.parquet")
    ap.add_argument("--real", default="recordings/real/cube_stacking/tiago.mcap")
    ap.add_argument("--robot", default="tiago")
    ap.add_argument("--rounds", type=int, default=3)
    a = ap.parse_args()
    env = {**os.environ, "PYTHONPATH": str(ROOT), "DVC_NO_ANALYTICS": "1", "MPLBACKEND": "Agg"}
    ours, base = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(a.rounds):
            ours.append(timed([sys.executable, "-c", WHYFAIL, "adapt", a.model, a.real, "--robot", a.robot,
                               "--out", f"{tmp}/adapted-{i}"], env))
            base.append(timed([sys.executable, "-c", BASELINE, a.model, a.trials, a.robot, f"{tmp}/base-{i}.xmlbif"], env))
    # The kernels in this process (imports and file reading excluded): the adaptation with its
    # cross-validation vs pgmpy's fit of every CPT on the discretized rows.
    sys.path.insert(0, str(ROOT))
    import pandas as pd

    from pipeline import adapt as adapt_mod
    from pipeline.causal.model import CausalModel
    from pipeline.cli.adapt import read_real_trials

    model = CausalModel.load(a.model)
    real = read_real_trials(Path(a.real), model.spec)
    k_ours, k_base = [], []
    ns: dict = {}
    exec(BASELINE.split("import pgmpy")[0].replace("model = CausalModel.load(sys.argv[1])", "")
         .replace("trials = pd.read_parquet(sys.argv[2])", "").replace("robot = sys.argv[3]", ""),
         {"np": __import__("numpy"), "pd": pd, "model": model, "trials": pd.read_parquet(a.trials), "robot": a.robot,
          "sys": sys, "CausalModel": CausalModel}, ns)
    import pgmpy
    from pgmpy.models import DiscreteBayesianNetwork
    from pgmpy.parameter_estimator import DiscreteBayesianEstimator

    pgmpy.config.set_show_progress(False)
    states = {v: model.states(v) for v in model.nodes}
    for _ in range(a.rounds):
        t0 = time.process_time()
        adapt_mod.adapt(model, real, a.robot, adapt_mod.AdaptSettings(), a.real, a.model)
        k_ours.append(time.process_time() - t0)
        t0 = time.process_time()
        bn = DiscreteBayesianNetwork()
        bn.add_nodes_from(model.nodes)
        bn.add_edges_from(model.edges)
        bn.fit(ns["df"], estimator=DiscreteBayesianEstimator(prior_type="BDeu", equivalent_sample_size=10, state_names=states))
        k_base.append(time.process_time() - t0)
    ko, kb = statistics.median(k_ours), statistics.median(k_base)
    print(f"kernels, CPU: adapt (CV + fit + structure tests) {ko:.3f} s; pgmpy fit {kb:.3f} s; ratio {kb / ko:.2f}")
    med = lambda xs, j: statistics.median(x[j] for x in xs)  # noqa: E731
    ow, oc, bw, bc = med(ours, 0), med(ours, 1), med(base, 0), med(base, 1)
    print(f"whyfail adapt end to end: {ow:.2f} s wall, {oc:.2f} CPU-s (median of {a.rounds})")
    print(f"pgmpy DiscreteBayesianEstimator refit from scratch: {bw:.2f} s wall, {bc:.2f} CPU-s")
    print(f"ratio (baseline / whyfail): {bw / ow:.2f} wall, {bc / oc:.2f} CPU")
    print(json.dumps({"benchmark": "adapt", "model": a.model, "robot": a.robot, "rounds": a.rounds,
                      "whyfail_wall_s": round(ow, 3), "whyfail_cpu_s": round(oc, 3),
                      "pgmpy_refit_wall_s": round(bw, 3), "pgmpy_refit_cpu_s": round(bc, 3),
                      "ratio_cpu": round(bc / oc, 3), "kernel_adapt_cpu_s": round(ko, 4),
                      "kernel_pgmpy_fit_cpu_s": round(kb, 4), "kernel_ratio": round(kb / ko, 3), "goal": "seconds, no slower than a from-scratch refit"}))


if __name__ == "__main__":
    main()
