"""Sweep the Advisor's epsilon and margin on the prevention experiment (pipeline/prevent.py).

The planned episodes are simulated once and shared by every setting (common random numbers);
each setting re-simulates only the episodes it changes. Prints a table and ends with one JSON
line: per setting the error reduction, its interval, the share changed, and the best setting
(among the settings not measurably worse than the top one, the one changing the fewest plans).

    python benchmarks/advise_sweep.py --model models/cube_stacking --episodes 600 \
        --epsilon 0.8 0.9 0.95 --margin 0.1 0.25 0.5 [--profile default]
"""

from __future__ import annotations

import argparse
import json
import time

from pipeline.causal.model import CausalModel
from pipeline.cli.predict import Params, make_advisor
from pipeline.prevent import prevention_metrics, run_advised, run_planned
from pipeline.sim import Simulator, resolve_profile
from pipeline.sim.simulator import load_scene_module


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="models/cube_stacking")
    ap.add_argument("--episodes", type=int, default=600)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--profile", default="default")
    ap.add_argument("--epsilon", type=float, nargs="+", default=[0.8, 0.9, 0.95])
    ap.add_argument("--margin", type=float, nargs="+", default=[0.1, 0.25, 0.5])
    ap.add_argument("--min-support", type=int, default=20)
    args = ap.parse_args()

    m = CausalModel.load(args.model)
    spec = m.spec
    scene = load_scene_module(spec.scene)
    t0 = time.process_time()
    rows = []
    with Simulator(spec, resolve_profile(args.profile, spec.name)) as sim:
        planned = [run_planned(sim, k, args.seed) for k in range(args.episodes)]
        t_plan = time.process_time() - t0
        for eps in args.epsilon:
            for margin in args.margin:
                adv = make_advisor(m, Params(epsilon=eps, margin=margin, min_support=args.min_support))
                t1 = time.process_time()
                episodes = [run_advised(sim, adv, k, args.seed, r, ok, scene) for k, (r, ok) in enumerate(planned)]
                f = prevention_metrics(episodes, thin_support=100, resamples=1000, seed=0)
                rows.append({
                    "epsilon": eps, "margin": margin, "error_reduction": f["error_reduction"],
                    "interval": f["error_reduction_interval"], "failures_planned": f["failures_planned"],
                    "failures_advised": f["failures_advised"], "changed_share": f["changed_share"],
                    "success_rate_left_alone": f["success_rate_left_alone"],
                    "remaining": f["remaining_failures"], "cpu_s": round(time.process_time() - t1, 2),
                })
                r = rows[-1]
                print(f"eps {eps:<5g} margin {margin:<5g} reduction {100 * r['error_reduction']:5.1f} % "
                      f"[{100 * r['interval'][0]:.1f}, {100 * r['interval'][1]:.1f}]  failures {r['failures_planned']} -> "
                      f"{r['failures_advised']}  changed {100 * r['changed_share']:.1f} %  left alone ok "
                      f"{100 * (r['success_rate_left_alone'] or 0):.1f} %  {r['remaining']}", flush=True)
    # Best: among the settings whose reduction lies inside the top one's interval (not
    # measurably worse), the one that changes the fewest plans, then the higher reduction.
    top = max(rows, key=lambda r: r["error_reduction"])
    near = [r for r in rows if r["error_reduction"] >= top["interval"][0]]
    best = min(near, key=lambda r: (r["changed_share"], -r["error_reduction"]))
    print(json.dumps({"model": args.model, "profile": args.profile, "episodes": args.episodes,
                      "planned_cpu_s": round(t_plan, 2), "settings": rows,
                      "best": {"epsilon": best["epsilon"], "margin": best["margin"],
                               "error_reduction": best["error_reduction"]}, "goal_reduction": 0.97}))


if __name__ == "__main__":
    main()
