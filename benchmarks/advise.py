"""Advice latency: in process and through `whyfail serve`, next to the same advice with
pgmpy's VariableElimination answering every probability.

    python benchmarks/advise.py [--model models/cube_stacking --trials data/cube_stacking/trials.parquet]
                                [--plans 2000] [--baseline-plans 100]

The plans are the model variables of the first --plans rows of the trials table (successes
and failures as they come; a fresh Advisor, so the searches of first-seen cells are in the
percentiles). In process: wall and CPU time of `Advisor.advise` per plan. Through serve: a
`whyfail serve` subprocess on a free loopback port and one keep-alive HTTP client posting the
same plans (round trip, JSON both ways). Baseline: the same Advisor (same search, same
answers, checked) whose model answers each P with pgmpy VariableElimination on the
mutilated network and nothing cached (benchmarks/explain.py's VariableEliminationModel).
Ends with one JSON line of the figures and goals (p99 <= 5 ms in process, <= 10 ms serve).
"""

from __future__ import annotations

import argparse
import http.client
import importlib.util
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[1]


def _ve_model_class():
    spec = importlib.util.spec_from_file_location("_bench_explain", ROOT / "benchmarks" / "explain.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.VariableEliminationModel


def timed(advisor, plans):
    wall, cpu, out = np.empty(len(plans)), np.empty(len(plans)), []
    for i, p in enumerate(plans):
        t, c = time.perf_counter(), time.thread_time()
        out.append(advisor.advise(p))
        wall[i], cpu[i] = time.perf_counter() - t, time.thread_time() - c
    return wall * 1e3, cpu * 1e3, out


def through_serve(model: str, plans: list[dict]) -> tuple[np.ndarray, list[dict]]:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "PYTHONUNBUFFERED": "1"}
    cmd = [sys.executable, "-c", "import sys; from pipeline.cli import main; sys.exit(main())", "serve", model, "--port", "0"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=env, cwd=ROOT)
    try:
        line = proc.stdout.readline()
        port = int(line.split("http://127.0.0.1:")[1].split()[0])
        conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
        lat, answers = np.empty(len(plans)), []
        for i, p in enumerate(plans):
            body = json.dumps({"plan": p}).encode()
            t = time.perf_counter()
            conn.request("POST", "/advise", body=body, headers={"Content-Type": "application/json"})
            r = conn.getresponse()
            answers.append(json.loads(r.read()))
            lat[i] = time.perf_counter() - t
        # Transport alone (a loaded machine adds scheduling delays to every round trip).
        health = np.empty(len(plans))
        for i in range(len(plans)):
            t = time.perf_counter()
            conn.request("GET", "/health")
            conn.getresponse().read()
            health[i] = time.perf_counter() - t
        conn.close()
    finally:
        proc.terminate()
        proc.wait(30)
    return lat * 1e3, answers, health * 1e3


def line(name, wall, cpu=None):
    s = f"{name:<22} {len(wall):>5} plans  wall p50 {np.median(wall):8.3f} ms  p99 {np.percentile(wall, 99):8.3f} ms"
    if cpu is not None:
        s += f"  (cpu p50 {np.median(cpu):7.3f} ms, p99 {np.percentile(cpu, 99):7.3f} ms)"
    print(s, flush=True)


def main() -> int:
    from pipeline.advise import Advisor
    from pipeline.causal.model import CausalModel
    from pipeline.cli.predict import Params, make_advisor

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="models/cube_stacking")
    ap.add_argument("--trials", default=None, help="default: data/<task>/trials.parquet")
    ap.add_argument("--plans", type=int, default=2000)
    ap.add_argument("--baseline-plans", type=int, default=100)
    args = ap.parse_args()

    m = CausalModel.load(args.model)
    trials = args.trials or f"data/{m.spec.name}/trials.parquet"
    names = [v.name for v in m.spec.model_variables]
    df = pd.read_parquet(trials, columns=names).dropna().iloc[: args.plans]
    plans = [{k: (v.item() if hasattr(v, "item") else v) for k, v in r.items()} for r in df.to_dict("records")]
    params = Params()
    print(f"model {args.model}, {len(plans)} plans from {trials}; epsilon {params.epsilon}, margin {params.margin}")

    ours = make_advisor(m, params)
    wall, cpu, answers = timed(ours, plans)
    line("in process", wall, cpu)
    changed = sum(bool(a.changed) for a in answers)
    print(f"  {changed} of {len(plans)} plans corrected")

    # The server's own work per request (route, JSON in, advice, JSON out), in process.
    from pipeline.explain.records import record_json
    from pipeline.serve import AdviceService, ServedModel

    svc = AdviceService([ServedModel(Path(args.model).name, make_advisor(m, params))])
    h_cpu = np.empty(len(plans))
    for i, p in enumerate(plans):
        body = json.dumps({"plan": p}).encode()
        c = time.thread_time()
        record_json(svc.handle("POST", "/advise", body)[1])
        h_cpu[i] = time.thread_time() - c
    h_cpu *= 1e3
    print(f"server work per request  cpu p50 {np.median(h_cpu):.3f} ms, p99 {np.percentile(h_cpu, 99):.3f} ms", flush=True)
    s_wall, s_answers, h_wall = through_serve(args.model, plans)
    line("through serve", s_wall)
    line("GET /health round trip", h_wall)
    same_serve = all(json.loads(json.dumps(a.to_json())) == {k: v for k, v in b.items() if k != "model"}
                     for a, b in zip(answers, s_answers))

    VE = _ve_model_class()
    s = ours.settings_
    base = Advisor(VE(m), epsilon=s.epsilon, min_support=s.min_support, margin=ours.margin,
                   max_changes=s.max_changes, max_nodes=s.max_nodes, priority=s.priority, cache=False)
    nb = min(args.baseline_plans, len(plans))
    b_wall, b_cpu, b_answers = timed(base, plans[:nb])
    line("baseline (pgmpy VE)", b_wall, b_cpu)
    same_base = all(a.changed == b.changed and a.advised == b.advised and abs(a.p_success - b.p_success) < 1e-9
                    for a, b in zip(answers[:nb], b_answers))
    print(f"same advice: serve {same_serve}, baseline {same_base} (first {nb} plans)")
    ratio = np.percentile(b_wall, 99) / np.percentile(wall[:nb], 99)
    ratio_cpu = np.percentile(b_cpu, 99) / np.percentile(cpu[:nb], 99)
    print(f"ratio baseline / ours, p99 on the same {nb} plans: {ratio:.0f}x wall, {ratio_cpu:.0f}x cpu")
    print(json.dumps({
        "model": args.model, "plans": len(plans), "corrected": changed,
        "in_process_p50_ms": round(float(np.median(wall)), 4), "in_process_p99_ms": round(float(np.percentile(wall, 99)), 4),
        "in_process_cpu_p99_ms": round(float(np.percentile(cpu, 99)), 4),
        "serve_p50_ms": round(float(np.median(s_wall)), 4), "serve_p99_ms": round(float(np.percentile(s_wall, 99)), 4),
        "server_work_cpu_p50_ms": round(float(np.median(h_cpu)), 4), "server_work_cpu_p99_ms": round(float(np.percentile(h_cpu, 99)), 4),
        "health_round_trip_p50_ms": round(float(np.median(h_wall)), 4), "health_round_trip_p99_ms": round(float(np.percentile(h_wall, 99)), 4),
        "baseline_p99_ms": round(float(np.percentile(b_wall, 99)), 3), "baseline_cpu_p99_ms": round(float(np.percentile(b_cpu, 99)), 3),
        "ratio_p99_wall": round(float(ratio), 1), "ratio_p99_cpu": round(float(ratio_cpu), 1),
        "same_advice_serve": same_serve, "same_advice_baseline": same_base,
        "goal_in_process_p99_ms": 5.0, "goal_serve_p99_ms": 10.0,
    }))
    return 0


if __name__ == "__main__":
    sys.exit(main())
