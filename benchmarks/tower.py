"""The tower's timely-shifted cause, measured in the physics: P(onTop_3 | action 3 centred)
by |xOff_1|, among trials whose first stack succeeded.

    python benchmarks/tower.py [--trials 3000] [--seed 0] [--profile default] [--workers 2]

Runs `--trials` tower trials sampled as the simulate stage samples them, except that action
3 is centred (xOff_3 = yOff_3 = 0: an intervention on the third action alone). Prints, per
|xOff_1| interval: the trials whose first cube stayed on top and the share of them in which
the third cube ended on top (95 % Wilson interval): the first stack succeeded, yet its
offset lowers the third's success; then the same among trials whose third action was
attempted (both lower cubes standing), for trials whose first two offsets share a sign, and
P(towerStands). Ends with one JSON line: the table, the fall of the first column from the
first to the last interval, and the goal (a fall whose intervals do not overlap).
"""

from __future__ import annotations

import argparse
import json
import math
from concurrent.futures import ProcessPoolExecutor

import numpy as np
import pandas as pd

from pipeline.sim import Simulator, resolve_profile
from pipeline.tasks import ACTION_SUCCESS, NOT_ATTEMPTED, load_task, sample_values, trial_rng

TASK = "cube_tower"
ABS_EDGES_CM = [0, 0.6, 1.2, 1.8, 2.4, 3.0]


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    if n == 0:
        return (math.nan, math.nan)
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return (c - h, c + h)


def _run(args: tuple[int, range, str]) -> list[dict]:
    seed, ks, profile = args
    spec = load_task(TASK)
    rows = []
    with Simulator(spec, resolve_profile(profile, TASK)) as sim:
        for k in ks:
            rng = trial_rng(seed, k)
            values = sample_values(spec, rng)
            values.update(xOff_3=0.0, yOff_3=0.0)
            r = sim.run_trial(values, rng, record=False)
            rows.append({"xOff_1": values["xOff_1"], "xOff_2": values["xOff_2"], "onTop_1": r.values["onTop_1"],
                         "onTop_3": r.values["onTop_3"],
                         "towerStands": r.outcome})
    return rows


def timely_shift_table(df: pd.DataFrame) -> pd.DataFrame:
    """Per |xOff_1| interval: first stacks that succeeded, the third's success among them with
    its interval; the same among attempted third actions; P(towerStands)."""
    df = df.assign(bin=pd.cut(df["xOff_1"].abs() * 100, ABS_EDGES_CM, include_lowest=True))
    rows = []
    for b, allb in df.groupby("bin", observed=False):
        first = allb[allb["onTop_1"] == ACTION_SUCCESS]
        k, n = int((first["onTop_3"] == ACTION_SUCCESS).sum()), len(first)
        lo, hi = wilson(k, n)
        g = allb[allb["onTop_3"] != NOT_ATTEMPTED]
        ka, na = int((g["onTop_3"] == ACTION_SUCCESS).sum()), len(g)
        same = g[np.sign(g["xOff_1"]) == np.sign(g["xOff_2"])]
        ks, ns = int((same["onTop_3"] == ACTION_SUCCESS).sum()), len(same)
        rows.append({"abs_xOff_1_cm": str(b), "first_on_top": n, "p_onTop_3": k / n if n else math.nan,
                     "ci_low": lo, "ci_high": hi, "attempted": na, "p_onTop_3_attempted": ka / na if na else math.nan,
                     "same_sign_attempted": ns,
                     "p_onTop_3_same_sign": ks / ns if ns else math.nan,
                     "trials": len(allb), "p_towerStands": float(allb["towerStands"].mean()) if len(allb) else math.nan})
    return pd.DataFrame(rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=3000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--profile", default="default")
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args()
    parts = [(a.seed, range(i, a.trials, a.workers), a.profile) for i in range(a.workers)]
    with ProcessPoolExecutor(a.workers) as ex:
        rows = [r for part in ex.map(_run, parts) for r in part]
    table = timely_shift_table(pd.DataFrame(rows))
    with pd.option_context("display.width", 200, "display.precision", 3):
        print(f"{TASK}, profile {a.profile}, {a.trials} trials, seed {a.seed}, action 3 centred (xOff_3 = yOff_3 = 0)")
        print(table.to_string(index=False))
    # The last interval with enough first stacks on top to say anything (>= 30).
    first, last = table.iloc[0], table[table["first_on_top"] >= 30].iloc[-1]
    fall = first["p_onTop_3"] - last["p_onTop_3"]
    print(f"P(onTop_3 | first stack on top, action 3 centred): {first['p_onTop_3']:.3f} at |xOff_1| {first['abs_xOff_1_cm']} cm "
          f"-> {last['p_onTop_3']:.3f} at {last['abs_xOff_1_cm']} cm (fall {fall:.3f})")
    print(json.dumps({"benchmark": "tower_timely_shift", "trials": a.trials, "seed": a.seed, "profile": a.profile,
                      "table": table.to_dict("records"), "fall": fall,
                      "goal": "P(onTop_3 | action 3 centred) falls with |xOff_1|, intervals apart",
                      "met": bool(first["ci_low"] > last["ci_high"])}))


if __name__ == "__main__":
    main()
