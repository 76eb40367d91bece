"""The mutual-information (G) test of conditional independence, from counts.

bnlearn's default discrete test `mi`: G = 2 N MI(X; Y | Z) = 2 sum n_xyz log(n_xyz n_z / (n_xz n_yz)),
asymptotically chi-square with (r_X - 1)(r_Y - 1) prod_{Z} r_Z degrees of freedom.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import chdtrc  # chi-square survival function, a plain ufunc (fast)


@dataclass(frozen=True)
class TestResult:
    statistic: float
    dof: int
    p_value: float


def g_test(table: np.ndarray) -> TestResult:
    """G test of X independent of Y given Z for counts with axes (X, Y, Z1, Z2, ...)."""
    rx, ry = table.shape[0], table.shape[1]
    qz = int(np.prod(table.shape[2:], dtype=np.int64))
    t = table.reshape(rx, ry, qz).astype(np.float64)
    n_xz = t.sum(axis=1, keepdims=True)
    n_yz = t.sum(axis=0, keepdims=True)
    n_z = n_xz.sum(axis=0, keepdims=True)
    nz = t > 0
    expected = (n_xz * n_yz)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(nz, t * n_z / np.where(expected > 0, expected, 1.0), 1.0)
    g = 2.0 * float(np.sum(t[nz] * np.log(ratio[nz])))
    g = max(g, 0.0)
    dof = (rx - 1) * (ry - 1) * qz
    return TestResult(statistic=g, dof=dof, p_value=float(chdtrc(dof, g)))
