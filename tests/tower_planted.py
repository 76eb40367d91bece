"""Planted-truth trials of the tower: a known network over the tower's model nodes, with the
task's not-attempted semantics (an action after a failed one has null values)."""

from __future__ import annotations

import numpy as np
import pandas as pd

from pipeline.tasks import ACTION_STATES, load_task
from tests.planted import _choice, _frame, _in_bins

# Over the model nodes, as in the physics: an action's outcome is decided by its own offset
# over the cube below (the overhang) and by where that cube rests; where the cube comes to rest
# (towerX_i) follows from its offset, the cube below and whether it fell (a cube that fell
# lies far out, on the table: towerX_i is a near-copy of the outcome, never its cause).
# Whether action i+1 happens at all is its gate (onTop_i -> each node of action i+1, from the
# spec).
TOWER_GATES = {
    ("onTop_1", "xOff_2"), ("onTop_1", "towerX_2"), ("onTop_1", "onTop_2"),
    ("onTop_2", "xOff_3"), ("onTop_2", "towerStands"),
}
TOWER_TRUTH = {
    ("xOff_1", "onTop_1"), ("xOff_1", "towerX_1"), ("onTop_1", "towerX_1"),
    ("xOff_2", "onTop_2"), ("towerX_1", "onTop_2"),
    ("xOff_2", "towerX_2"), ("towerX_1", "towerX_2"), ("onTop_2", "towerX_2"),
    ("xOff_3", "towerStands"), ("towerX_2", "towerStands"), ("towerX_1", "towerStands"),
} | TOWER_GATES
SUCCESS, FAILURE, NOT_ATTEMPTED = ACTION_STATES
_K = 5
# P(the cube stays) by its offset's bin over the cube below (the overhang decides).
_P_OVER = np.array([0.35, 0.9, 0.98, 0.9, 0.35])
# P(the second cube stays) by where the first rests (a leaning base tips it too).
_P_BASE = np.array([0.6, 0.95, 1.0, 0.95, 0.6])
# P(the third cube stands) by its offset, and by how far the tower under it leans.
_P_STAND = np.array([0.25, 0.85, 0.97, 0.85, 0.25])
_P_LEAN = np.array([0.1, 0.6, 1.0, 0.6, 0.1])


def _near(rng, b: np.ndarray, p_same: float) -> np.ndarray:
    """The bin b with probability p_same, else a uniform bin."""
    return np.where(rng.uniform(size=len(b)) < p_same, b, rng.integers(0, _K, len(b)))


def _fallen(rng, b: np.ndarray) -> np.ndarray:
    """Where a cube that fell lies: an end bin, on the side it was offset to (either side
    from the middle)."""
    side = np.where(b == (_K - 1) // 2, rng.integers(0, 2, len(b)), (b > (_K - 1) // 2).astype(int))
    return np.where(side == 1, _K - 1, 0)


def tower_frame(n: int, seed: int = 0) -> pd.DataFrame:
    """Trials of TOWER_TRUTH; every other spec variable is filled like the scene fills it."""
    spec = load_task("cube_tower")
    rng = np.random.default_rng(seed)
    x1 = rng.integers(0, _K, n)
    ok1 = rng.uniform(size=n) < _P_OVER[x1]
    t1 = np.where(ok1, _near(rng, x1, 0.8), _fallen(rng, x1))
    x2 = rng.integers(0, _K, n)
    ok2 = ok1 & (rng.uniform(size=n) < _P_OVER[x2] * _P_BASE[t1])
    # Where the second cube rests: its offset, or (a mixture) leaning with the first cube.
    stood2 = np.where(rng.uniform(size=n) < 0.5, x2, _near(rng, t1, 0.7))
    t2 = np.where(ok2, stood2, _fallen(rng, x2))
    x3 = rng.integers(0, _K, n)
    # The third cube stands if it is placed well on a tower that does not lean (at the second
    # cube, nor at the first: the timely-shifted cause).
    ok3 = ok2 & (rng.uniform(size=n) < _P_STAND[x3] * _P_LEAN[t2] * _P_BASE[t1])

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
