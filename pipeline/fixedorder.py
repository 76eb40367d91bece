"""Small dense linear algebra in a fixed order of operations: the same bits on every CPU.

numpy hands `@`, `np.dot`, `np.linalg.norm` and `np.linalg.solve` to OpenBLAS and LAPACK,
which pick their kernels by the CPU they run on (Haswell, SkylakeX, Zen, ...); the kernels
sum in different orders and fuse multiply-adds differently, so the same inputs give results
that differ in the last bits from one machine to another. These functions use numpy's
elementwise products (exact IEEE operations) and its reductions (the same order whatever
the CPU's vector extensions), so a model fitted with them is the same bytes anywhere.
Meant for the small systems whyfail solves (a few to a few hundred rows, a handful of
columns), not for speed.
"""

from __future__ import annotations

import numpy as np


def matvec(a: np.ndarray, x: np.ndarray) -> np.ndarray:
    """a @ x for a (m, d) matrix and a (d,) vector."""
    return np.add.reduce(np.asarray(a, np.float64) * np.asarray(x, np.float64), axis=1)


def rmatvec(a: np.ndarray, r: np.ndarray) -> np.ndarray:
    """a.T @ r for a (m, d) matrix and an (m,) vector."""
    return np.add.reduce(np.asarray(a, np.float64) * np.asarray(r, np.float64)[:, None], axis=0)


def weighted_gram(a: np.ndarray, w: np.ndarray) -> np.ndarray:
    """a.T @ diag(w) @ a for a (m, d) matrix and (m,) weights: (d, d)."""
    a = np.asarray(a, np.float64)
    aw = a * np.asarray(w, np.float64)[:, None]
    return np.add.reduce(aw[:, :, None] * a[:, None, :], axis=0)


def solve(h: np.ndarray, g: np.ndarray) -> np.ndarray:
    """x with h @ x = g for a square, non-singular h: Gaussian elimination with partial
    pivoting (the first largest pivot), then back substitution. LinAlgError when singular."""
    a = np.array(h, np.float64)
    b = np.array(g, np.float64)
    n = a.shape[0]
    if a.shape != (n, n) or b.shape != (n,):
        raise ValueError(f"solve needs an (n, n) matrix and an (n,) vector, got {a.shape} and {b.shape}")
    for k in range(n):
        pivot = k + int(np.argmax(np.abs(a[k:, k])))
        if a[pivot, k] == 0.0 or not np.isfinite(a[pivot, k]):
            raise np.linalg.LinAlgError("singular matrix")
        if pivot != k:
            a[[k, pivot]] = a[[pivot, k]]
            b[[k, pivot]] = b[[pivot, k]]
        f = a[k + 1 :, k] / a[k, k]
        a[k + 1 :, k:] -= f[:, None] * a[k, k:]
        b[k + 1 :] -= f * b[k]
    x = np.zeros(n)
    for i in range(n - 1, -1, -1):
        x[i] = (b[i] - np.add.reduce(a[i, i + 1 :] * x[i + 1 :])) / a[i, i]
    return x
