"""Planted-truth trials of the tower: a known network over the tower's model nodes, with the
task's not-attempted semantics (an action after a failed one has null values)."""

from __future__ import annotations

import numpy as np
import pandas as pd

from pipeline.tasks import ACTION_STATES, load_task
from tests.planted import _choice, _frame, _in_bins

# Over the model nodes: where cube i rests decides whether it stays on top (onTop_i); whether
# action i+1 happens at all is its gate (onTop_i -> each node of action i+1, from the spec).
TOWER_GATES = {
    ("onTop_1", "xOff_2"), ("onTop_1", "towerX_2"), ("onTop_1", "onTop_2"),
    ("onTop_2", "xOff_3"), ("onTop_2", "towerStands"),
}
TOWER_TRUTH = {
    ("xOff_1", "towerX_1"), ("towerX_1", "onTop_1"),
    ("xOff_2", "towerX_2"), ("towerX_1", "towerX_2"), ("towerX_2", "onTop_2"),
    ("xOff_3", "towerStands"), ("towerX_2", "towerStands"),
} | TOWER_GATES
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
    # The top after action 2 follows the second cube's offset or (a mixture) leans with the
    # first cube's rest: K(t2 | t1) = 1/K + a (t1 - 2)(t2 - 2). Where action 2 happens the
    # first cube's rest is symmetric about the middle bin, so t2 stays uniform there and the
    # learner's equal-frequency intervals of towerX_2 are the planted bins.
    c = np.arange(_K) - (_K - 1) / 2
    lean = np.cumsum(1.0 / _K + 0.045 * np.outer(c, c), axis=1)
    from_t1 = np.minimum((rng.uniform(size=n)[:, None] > lean[t1]).sum(axis=1), _K - 1)
    t2 = np.where(rng.uniform(size=n) < 0.5, x2, from_t1)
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
