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
    return max(0.0, c - h), min(1.0, c + h)


def unpaired_t_test(a, b) -> dict:
    """Welch's unpaired t-test of two samples (scipy); {"t", "p", "n_a", "n_b"}, NaN when a
    sample has fewer than 2 values."""
    from scipy import stats

    a, b = np.asarray(a, float), np.asarray(b, float)
    if len(a) < 2 or len(b) < 2:
        return {"t": math.nan, "p": math.nan, "n_a": int(len(a)), "n_b": int(len(b))}
    r = stats.ttest_ind(a, b, equal_var=False)
    return {"t": float(r.statistic), "p": float(r.pvalue), "n_a": int(len(a)), "n_b": int(len(b))}
