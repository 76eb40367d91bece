"""pipeline.fixedorder: small linear algebra in a fixed order, checked by hand and against
numpy, and the adaptation's fit the same bytes under other numpy and OpenBLAS kernels."""

import subprocess
import sys

import numpy as np
import pytest

from pipeline.fixedorder import matvec, rmatvec, solve, weighted_gram
from tests.factories import other_kernels as _other_kernels, subprocess_env as _env

A = np.array([[1.0, 2.0], [3.0, -1.0], [0.5, 4.0]])


def test_products_by_hand():
    assert matvec(A, np.array([2.0, 1.0])).tolist() == [4.0, 5.0, 5.0]
    assert rmatvec(A, np.array([1.0, 0.0, 2.0])).tolist() == [2.0, 10.0]
    # A^T diag(1, 2, 0) A = [[1 + 18, 2 - 6], [2 - 6, 4 + 2]]
    assert weighted_gram(A, np.array([1.0, 2.0, 0.0])).tolist() == [[19.0, -4.0], [-4.0, 6.0]]


def test_products_agree_with_numpy_on_random_inputs():
    rng = np.random.default_rng(3)
    a, x, r, w = rng.normal(size=(60, 7)), rng.normal(size=7), rng.normal(size=60), rng.random(60)
    assert np.allclose(matvec(a, x), a @ x, rtol=1e-13, atol=1e-13)
    assert np.allclose(rmatvec(a, r), a.T @ r, rtol=1e-13, atol=1e-13)
    assert np.allclose(weighted_gram(a, w), (a * w[:, None]).T @ a, rtol=1e-13, atol=1e-13)


def test_solve_by_hand_with_a_zero_first_pivot():
    # 2y = 4, x + y = 5, 3z + x = 9: x = 3, y = 2, z = 2 (row 1 must be swapped up)
    h = np.array([[0.0, 2.0, 0.0], [1.0, 1.0, 0.0], [1.0, 0.0, 3.0]])
    assert solve(h, np.array([4.0, 5.0, 9.0])).tolist() == [3.0, 2.0, 2.0]


def test_solve_agrees_with_numpy_and_refuses_a_singular_matrix():
    rng = np.random.default_rng(4)
    m = rng.normal(size=(6, 6))
    h, g = m @ m.T + np.eye(6), rng.normal(size=6)
    assert np.allclose(solve(h, g), np.linalg.solve(h, g), rtol=1e-10)
    with pytest.raises(np.linalg.LinAlgError):
        solve(np.array([[1.0, 2.0], [2.0, 4.0]]), np.array([1.0, 2.0]))
    with pytest.raises(ValueError, match="an \\(n, n\\) matrix"):
        solve(np.ones((2, 3)), np.ones(2))


FIT = """
import numpy as np
from pipeline.adapt import fit_recalibration
rng = np.random.default_rng(5)
design = np.column_stack([np.ones(40), rng.normal(size=40), rng.normal(size=(40, 3))])
n = rng.integers(0, 6, size=40).astype(float)
k = np.floor(n * rng.random(40))
print(fit_recalibration(design, k, n, 0.3).tobytes().hex())
"""


def test_the_adaptation_fit_is_the_same_bytes_with_other_kernels():
    other = _other_kernels()
    if not other:
        pytest.skip("this CPU offers numpy and OpenBLAS no other kernels to run")
    runs = [subprocess.run([sys.executable, "-c", FIT], env=e, capture_output=True, text=True, timeout=120)
            for e in (_env(), {**_env(), **other})]
    assert all(r.returncode == 0 for r in runs), [r.stderr for r in runs]
    assert runs[0].stdout == runs[1].stdout and len(runs[0].stdout) > 20, other
