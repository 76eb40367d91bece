"""Planted-truth trials of the tower: a known network over the tower's model nodes, with the
task's not-attempted semantics (an action after a failed one has null values)."""

from __future__ import annotations

import numpy as np
import pandas as pd

from pipeline.tasks import ACTION_STATES, load_task
from tests.planted import _choice, _frame, _in_bins

# Over the model nodes (the onTop_i are recorded, not modelled): where cube i rests
# decides whether action i+1 happens (the `na` state of xOff_{i+1}).
TOWER_TRUTH = {
    ("xOff_1", "towerX_1"), ("towerX_1", "xOff_2"),
    ("xOff_2", "towerX_2"), ("towerX_1", "towerX_2"), ("towerX_2", "xOff_3"),
    ("xOff_3", "towerStands"), ("towerX_2", "towerStands"),
}
SUCCESS, FAILURE, NOT_ATTEMPTED = ACTION_STATES
_K = 5
# P(success) of an action by the bin of the tower top it lands on (a leaning tower fails).
_P_STAND = np.array([0.25, 0.85, 0.97, 0.85, 0.25])
# P(success) of actions 1 and 2 by where their cube rests (mild, so that every top is seen).
_P_FIRST = np.array([0.7, 0.9, 0.95, 0.9, 0.7])
# P(the third cube stands) by how far the tower under it leans.
_P_LEAN = np.array([0.1, 0.6, 1.0, 0.6, 0.1])


def _near(rng, b: np.ndarray, p_same: float) -> np.ndarray:
    """The bin b with probability p_same, else a uniform bin (keeps a uniform marginal)."""
    return np.where(rng.uniform(size=len(b)) < p_same, b, rng.integers(0, _K, len(b)))


def tower_frame(n: int, seed: int = 0) -> pd.DataFrame:
    """Trials of TOWER_TRUTH; every other spec variable is filled like the scene fills it."""
    spec = load_task("cube_tower")
    rng = np.random.default_rng(seed)
    x1 = rng.integers(0, _K, n)
    t1 = _near(rng, x1, 0.8)
    ok1 = rng.uniform(size=n) < _P_FIRST[t1]
    x2 = rng.integers(0, _K, n)
    # The top after action 2 follows the first cube's rest or the second's offset (a uniform mixture).
    t2 = _near(rng, np.where(rng.uniform(size=n) < 0.5, t1, x2), 0.9)
    ok2 = ok1 & (rng.uniform(size=n) < _P_FIRST[t2])
    x3 = rng.integers(0, _K, n)
    # The third cube stands if it is placed well on a tower that does not lean.
    ok3 = ok2 & (rng.uniform(size=n) < _P_STAND[x3] * _P_LEAN[t2])

    def state(ok, attempted):
        return np.where(~attempted, NOT_ATTEMPTED, np.where(ok, SUCCESS, FAILURE))

    def cont(bins, lo, hi, attempted):
        v = _in_bins(rng, bins, lo, hi, _K)
        return np.where(attempted, v, np.nan)

    every = np.ones(n, dtype=bool)
    values = {
        "xOff_1": cont(x1, -0.03, 0.03, every), "towerX_1": cont(t1, -0.05, 0.05, every),
        "onTop_1": state(ok1, every),
        "xOff_2": cont(x2, -0.03, 0.03, ok1), "towerX_2": cont(t2, -0.05, 0.05, ok1),
        "onTop_2": state(ok2, ok1),
        "xOff_3": cont(x3, -0.03, 0.03, ok2), "onTop_3": state(ok3, ok2),
        "towerStands": ok3,
    }
    for v in spec.variables:
        if v.name not in values:
            attempted = every if v.action == 1 else (ok1 if v.action == 2 else ok2)
            values[v.name] = np.where(attempted, rng.uniform(0.0, 0.01, n), np.nan)
    _ = _choice  # the shared helpers of tests.planted
    return _frame(spec, n, values, rng)
