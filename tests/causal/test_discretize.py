"""Equal-frequency intervals: breaks as R's quantile type 7, cut include.lowest, paper labels."""

import numpy as np
import pytest

from pipeline.causal.discretize import Intervals, equal_frequency_breaks, exact_breaks, make_intervals
from pipeline.errors import ModelError


def test_breaks_match_r_quantile_type7():
    # R: quantile(1:10, seq(0, 1, length.out = 4)) -> 1, 4, 7, 10
    assert equal_frequency_breaks(np.arange(1, 11), 3).tolist() == [1.0, 4.0, 7.0, 10.0]
    # R: quantile(c(1, 2, 3, 4), c(0, .5, 1)) -> 1, 2.5, 4
    assert equal_frequency_breaks(np.array([4.0, 1.0, 3.0, 2.0]), 2).tolist() == [1.0, 2.5, 4.0]


def test_intervals_are_right_closed_first_closed_and_flag_outside():
    iv = make_intervals("v", np.array([1.0, 4.0, 7.0, 10.0]), "z")
    assert iv.labels == ("z1", "z2", "z3")
    assert iv.index(1.0) == (0, False)
    assert iv.index(4.0) == (0, False)  # (4, 7] starts after 4
    assert iv.index(4.0001) == (1, False)
    assert iv.index(10.0) == (2, False)
    assert iv.index(0.5) == (0, True)
    assert iv.index(12.0) == (2, True)
    codes, outside = iv.codes(np.array([0.0, 1.0, 5.0, 7.0, 7.5, 11.0]))
    assert codes.tolist() == [0, 0, 1, 1, 2, 2]
    assert outside.tolist() == [True, False, False, False, False, True]
    assert iv.bounds(1) == (4.0, 7.0)
    assert iv.midpoint(1) == 5.5


def test_describe_prints_cm_like_the_paper():
    iv = make_intervals("xOff", np.array([-0.03, -0.018, -0.006, 0.006, 0.018, 0.03]), "x")
    assert iv.describe() == "x1: [-3, -1.8], x2: (-1.8, -0.6], x3: (-0.6, 0.6], x4: (0.6, 1.8], x5: (1.8, 3]"
    z = make_intervals("dropOff", np.array([0.004, 0.018, 0.032]), "z")
    assert z.describe() == "z1: [0.4, 1.8], z2: (1.8, 3.2]"
    assert Intervals.from_json(z.to_json()) == z


def test_equal_frequency_puts_equal_counts_in_each_interval():
    v = np.random.default_rng(3).normal(size=10_000)
    iv = make_intervals("v", equal_frequency_breaks(v, 5), "v")
    assert np.bincount(iv.codes(v)[0]).tolist() == [2000] * 5


@pytest.mark.parametrize("n", [1, 2, 7, 23_501])
def test_exact_breaks_are_r_type7_quantiles(n):
    rng = np.random.default_rng(n)
    v = np.concatenate([rng.uniform(-1, 1, n), np.full(n // 40, 0.25), rng.exponential(1.0, n // 7)])
    rng.shuffle(v)
    got = exact_breaks(v, 7)
    np.testing.assert_allclose(got, equal_frequency_breaks(v, 7), rtol=0, atol=1e-15)
    # R's type 7 by hand: h = (n - 1) p, x[floor h] + (h - floor h) (x[floor h + 1] - x[floor h]).
    x = np.sort(v)
    for i, p in enumerate(np.linspace(0, 1, 8)):
        h = (len(x) - 1) * p
        lo = int(np.floor(h))
        assert got[i] == x[lo] + (h - lo) * (x[min(lo + 1, len(x) - 1)] - x[lo])


def test_exact_breaks_by_hand():
    # n = 5, k = 2: h = 0, 2, 4 -> the minimum, the median, the maximum; k = 4: h = 1 at p = 1/4.
    v = np.array([4.0, 0.0, 10.0, 2.0, 1.0])
    assert exact_breaks(v, 2).tolist() == [0.0, 2.0, 10.0]
    assert exact_breaks(v, 4).tolist() == [0.0, 1.0, 2.0, 4.0, 10.0]
    # n = 4, k = 3: h = 0, 1, 2, 3 ... n = 6, k = 4: h = 1.25 -> x1 + 0.25 (x2 - x1).
    assert exact_breaks(np.array([0.0, 1.0, 3.0, 7.0, 8.0, 9.0]), 4)[1] == 1.0 + 0.25 * 2.0


def test_coinciding_breaks_name_the_column():
    with pytest.raises(ModelError, match="contHeight.*bins"):
        make_intervals("contHeight", equal_frequency_breaks(np.array([1.0] * 90 + [2.0] * 10), 5), "h")
