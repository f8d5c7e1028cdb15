"""Small statistics shared by the evaluations: proportions' intervals and two-sample tests."""

from __future__ import annotations

import math

import numpy as np


def wilson_interval(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % (z = 1.96) Wilson score interval of a proportion k / n; (0, 1) when n = 0."""
    if n == 0:
        return 0.0, 1.0
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    # exact ends at k = 0 and k = n, and the interval always holds p (in floating point the
    # formula's upper end for 6/6 is 0.9999999999999999, which a plot's error bar rejects)
    lo = 0.0 if k == 0 else min(p, max(0.0, c - h))
    hi = 1.0 if k == n else max(p, min(1.0, c + h))
    return lo, hi


def unpaired_t_test(a, b) -> dict:
    """Welch's unpaired t-test of two samples (scipy); {"t", "p", "n_a", "n_b"}, NaN when a
    sample has fewer than 2 values."""
    from scipy import stats

    a, b = np.asarray(a, float), np.asarray(b, float)
    if len(a) < 2 or len(b) < 2:
        return {"t": math.nan, "p": math.nan, "n_a": int(len(a)), "n_b": int(len(b))}
    r = stats.ttest_ind(a, b, equal_var=False)
    return {"t": float(r.statistic), "p": float(r.pvalue), "n_a": int(len(a)), "n_b": int(len(b))}


def mean_ci95(x, seed: int = 0, resamples: int = 10_000) -> tuple[float, float]:
    """95 % percentile-bootstrap interval of the mean of ``x`` (scipy.stats.bootstrap, seeded:
    the same sample always gives the same interval); (x, x) for one value, NaNs for none."""
    from scipy import stats

    x = np.asarray(x, float)
    if len(x) == 0:
        return math.nan, math.nan
    if len(x) == 1 or np.all(x == x[0]):
        return float(x[0]), float(x[0])
    r = stats.bootstrap((x,), np.mean, n_resamples=resamples, confidence_level=0.95, method="percentile",
                        rng=np.random.default_rng(seed))
    return float(r.confidence_interval.low), float(r.confidence_interval.high)


def pooled_percentile_ci95(groups, q: float = 95.0, seed: int = 0, resamples: int = 10_000) -> tuple[float, float]:
    """95 % percentile-bootstrap interval of the ``q``-th percentile of the values of ``groups``
    pooled, resampling whole groups (e.g. the replica errors of each trial's world: the worlds
    are the independent units, a world's rings are not); seeded. NaNs with no values, the point
    value itself with one group."""
    groups = [np.asarray(g, float) for g in groups if len(g)]
    if not groups:
        return math.nan, math.nan
    if len(groups) == 1:
        v = float(np.percentile(groups[0], q))
        return v, v
    rng = np.random.default_rng(seed)
    picks = rng.integers(0, len(groups), (resamples, len(groups)))
    values = np.array([np.percentile(np.concatenate([groups[i] for i in row]), q) for row in picks])
    lo, hi = np.percentile(values, [2.5, 97.5])
    return float(lo), float(hi)
