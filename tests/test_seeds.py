"""analysis/seeds.py: statistics whose unit is the training seed, checked against hand counts and simulation."""
import math

import numpy as np
import pytest
from scipy import stats

from analysis import seeds


def test_permutation_test_counts_every_split_once():
    # a = {3, 10}, b = {0, 1, 2}: of the C(5, 2) = 10 splits only the observed one reaches |6.5 - 1| = 5.5
    assert seeds.permutation_p([3, 10], [0, 1, 2]) == pytest.approx(1 / 10)
    assert seeds.permutation_p([3, 4], [0, 1, 2]) == pytest.approx(2 / 10)  # {0, 1} vs {2, 3, 4} is as far
    assert seeds.permutation_floor(2, 3) == pytest.approx(1 / 10)
    # three seeds a side: the observed split and its mirror of C(6, 3) = 20, so never below 0.1
    assert seeds.permutation_p([0.9, 0.8, 0.7], [0.1, 0.2, 0.3]) == pytest.approx(0.1) == seeds.permutation_floor(3, 3)
    assert seeds.permutation_p([0.5, 0.1], [0.3, 0.3]) == 1.0  # equal means: every split is as far
    assert seeds.permutation_p([], [0.3]) is None


def test_interval_is_students_t_over_seeds():
    m, lo, hi = seeds.interval([0.50, 0.40, 0.30])
    half = stats.t.ppf(0.975, 2) * 0.1 / math.sqrt(3)  # sd of (0.5, 0.4, 0.3) is 0.1
    assert (m, lo, hi) == pytest.approx((0.4, 0.4 - half, 0.4 + half))
    assert seeds.interval([0.5]) is None
    assert seeds.interval([0.9, 0.1]) == pytest.approx((0.5, 0.0, 1.0))  # clipped to what a rate can be


def test_welch_and_pooled_sd():
    assert seeds.welch_p([0.5, 0.4, 0.3], [0.2, 0.1]) == pytest.approx(
        stats.ttest_ind([0.5, 0.4, 0.3], [0.2, 0.1], equal_var=False).pvalue)
    assert seeds.welch_p([0.5], [0.2, 0.1]) is None
    assert seeds.pooled_sd([[0.5, 0.3], [0.2, 0.2, 0.2], [0.9]]) == pytest.approx(math.sqrt(0.02 / 3))


def test_detectable_difference_has_the_stated_power():
    sd, n = 0.1, 3
    d = seeds.detectable(sd, n, n)
    rng = np.random.default_rng(0)  # simulate the t test at that true difference: it rejects 80 % of the time
    a, b = rng.normal(d, sd, (40_000, n)), rng.normal(0, sd, (40_000, n))
    power = np.mean(stats.ttest_ind(a, b, axis=1).pvalue < 0.05)
    assert power == pytest.approx(0.8, abs=0.01)
    # many seeds: the normal approximation (z_0.975 + z_0.8) sd sqrt(2 / n)
    assert seeds.detectable(sd, 2000, 2000) == pytest.approx(2.8016 * sd * math.sqrt(2 / 2000), rel=2e-3)
    assert seeds.detectable(sd, 1, 1) is None
