"""Coverage of the sim2real bootstrap interval: normal (used) against percentile.

36 points, a model offset from the true rates by +-offset, n trials a point; for each
design, the share of 300 repetitions whose 95 % interval covers the figure's expected value
for that design (exact, summed over the binomial). Every design run is printed and in the
final JSON line, favourable or not; the goal is coverage >= 0.90 of the nominal 95 % interval.

    python benchmarks/sim2real_coverage.py [--reps 300]
"""

from __future__ import annotations

import argparse
import json

import numpy as np
from scipy.stats import binom

from pipeline import sim2real

DESIGNS = [(5, 0.05), (5, 0.20), (5, 0.0), (20, 0.30)]
REPS, RESAMPLES, LEVEL = 300, 500, 0.95


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=REPS, help="repetitions per design")
    reps = ap.parse_args().reps
    rng = np.random.default_rng(0)
    out = []
    print(f"{'trials/pt':>9} {'offset':>6} {'expected':>8} {'percentile':>10} {'normal':>7}")
    for n, off in DESIGNS:
        p_true = np.linspace(0.05, 0.95, 36)
        p_model = np.clip(p_true + np.where(np.arange(36) % 2, off, -off), 0, 1)
        k = np.arange(n + 1)
        expected = 1 - np.mean([np.sum(binom.pmf(k, n, p) * np.abs(m - k / n)) for p, m in zip(p_true, p_model)])
        trials = np.full(36, n)
        pct = nor = 0
        for r in range(reps):
            succ = rng.binomial(trials, p_true)
            boot_rng = np.random.default_rng(1000 + r)
            rates = boot_rng.binomial(trials, succ / trials, size=(RESAMPLES, 36)) / trials
            boots = 1 - np.mean(np.abs(p_model - rates), axis=1)
            lo, hi = np.quantile(boots, [(1 - LEVEL) / 2, (1 + LEVEL) / 2])
            pct += lo <= expected <= hi
            fig = sim2real.bootstrap_agreement(np.random.default_rng(1000 + r), p_model, (succ, trials), RESAMPLES, LEVEL)
            nor += fig.low <= expected <= fig.high
        print(f"{n:>9} {off:>6.2f} {expected:>8.3f} {pct / reps:>10.2f} {nor / reps:>7.2f}")
        out.append({"trials_per_point": n, "offset": off, "expected": round(float(expected), 4),
                    "coverage_percentile": round(float(pct) / reps, 3), "coverage_normal": round(float(nor) / reps, 3),
                    "normal_meets_goal": bool(nor / reps >= 0.90)})
    print(json.dumps({"benchmark": "sim2real_coverage", "points": 36, "reps": reps, "resamples": RESAMPLES,
                      "level": LEVEL, "designs": out,
                      "goals": {"coverage_normal_min": {"goal": 0.90, "value": min(d["coverage_normal"] for d in out),
                                                        "met": all(d["normal_meets_goal"] for d in out)}}}))


if __name__ == "__main__":
    main()
