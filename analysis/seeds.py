"""Statistics whose unit is the training seed: one recipe's spread over seeds, and two recipes compared.

Two training runs of one recipe differ here by 15-20 points, far more than the episodes of one evaluation vary, so
a test over one checkpoint's episodes (McNemar) measures evaluation noise only. Here each training seed is one
sample: its average success over the 400 episodes.

- `interval`: the mean over seeds and its 95 % Student t interval (n - 1 degrees of freedom), None below 2 seeds.
- `permutation_p`: the exact two-sided permutation test of a difference in means, every split of the pooled seeds
  into the two sizes counted once; `permutation_floor` is the smallest p it can give (3 seeds a side: 0.1, so
  such a test never reaches 0.05 whatever the data).
- `welch_p`: Welch's t test (unequal variances), scipy's.
- `detectable`: the smallest true difference a two-sided pooled-variance t test at alpha 0.05 finds with power 0.8,
  from the noncentral t distribution, given the seed-to-seed standard deviation.

analysis.results applies them to the ablation's rows (results/ablation.json, RESULTS.md's seed table).
"""
from __future__ import annotations

import itertools
import math
import statistics

import numpy as np
from scipy import optimize, stats

ALPHA, POWER = 0.05, 0.8


def interval(values: list[float]) -> tuple[float, float, float] | None:
    """(mean, lo, hi): the 95 % t interval of the mean over seeds, clipped to [0, 1] (success rates); None with
    fewer than two seeds."""
    if len(values) < 2:
        return None
    n, m = len(values), statistics.fmean(values)
    half = float(stats.t.ppf(1 - ALPHA / 2, n - 1)) * statistics.stdev(values) / math.sqrt(n)
    return m, max(0.0, m - half), min(1.0, m + half)


def permutation_p(a: list[float], b: list[float]) -> float | None:
    """Exact two-sided p of mean(a) - mean(b): the share of the splits of a + b into groups of len(a) and len(b)
    whose |difference of means| is at least the observed one; None where a side is empty."""
    if not a or not b:
        return None
    pooled, k = [*a, *b], len(a)
    observed = abs(statistics.fmean(a) - statistics.fmean(b))
    hits = total = 0
    for idx in itertools.combinations(range(len(pooled)), k):
        chosen = set(idx)
        x = [pooled[i] for i in idx]
        y = [v for i, v in enumerate(pooled) if i not in chosen]
        hits += abs(statistics.fmean(x) - statistics.fmean(y)) >= observed - 1e-12
        total += 1
    return hits / total


def permutation_floor(n_a: int, n_b: int) -> float:
    """The smallest p `permutation_p` can return for these sizes (all values distinct): the observed split and, where
    the sizes are equal, its mirror, out of C(n_a + n_b, n_a)."""
    return (2 if n_a == n_b else 1) / math.comb(n_a + n_b, n_a)


def welch_p(a: list[float], b: list[float]) -> float | None:
    """Welch's two-sided t test p-value; None below two seeds a side or with no spread at all."""
    if len(a) < 2 or len(b) < 2 or (statistics.stdev(a) == 0 and statistics.stdev(b) == 0):
        return None
    return float(stats.ttest_ind(a, b, equal_var=False).pvalue)


def pooled_sd(groups: list[list[float]]) -> float | None:
    """The within-recipe standard deviation pooled over every group of at least two seeds (ddof 1 each)."""
    used = [g for g in groups if len(g) >= 2]
    dof = sum(len(g) - 1 for g in used)
    return math.sqrt(sum((len(g) - 1) * statistics.variance(g) for g in used) / dof) if dof else None


def detectable(sd: float, n_a: int, n_b: int) -> float | None:
    """Smallest difference of means a pooled-variance t test (alpha 0.05 two-sided) detects with power 0.8, with
    n_a and n_b seeds and seed-to-seed standard deviation sd; None below three seeds in all (no degrees of freedom)."""
    dof = n_a + n_b - 2
    if dof < 1 or sd <= 0:
        return None
    crit, scale = stats.t.ppf(1 - ALPHA / 2, dof), sd * math.sqrt(1 / n_a + 1 / n_b)
    # the far tail is negligible wherever power nears 0.8, and scipy's nct returns NaN for some of it
    power = lambda d: stats.nct.sf(crit, dof, d / scale) + float(np.nan_to_num(stats.nct.cdf(-crit, dof, d / scale)))
    hi = scale
    while power(hi) < POWER:  # widen the bracket step by step (nct is unstable at huge noncentralities)
        hi *= 2
    return float(optimize.brentq(lambda d: power(d) - POWER, 1e-9 * scale, hi))
