"""Statistics of closed-loop runs: Wilson intervals for rates, Student-t intervals for means and the exact
McNemar test on paired failures, all from scipy."""
from __future__ import annotations

import math

import numpy as np


def wilson(k: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """Wilson score interval for k successes out of n (scipy's ``binomtest(...).proportion_ci``)."""
    from scipy.stats import binomtest

    if n == 0:
        return (0.0, 1.0)
    ci = binomtest(int(k), int(n)).proportion_ci(level, method="wilson")
    return (max(0.0, float(ci.low)), min(1.0, float(ci.high)))


def mcnemar_exact(b: int, c: int) -> float:
    """Two-sided exact McNemar p-value from the discordant pair counts b and c (a binomial test of b
    against b + c at 1/2); 1 when no pair is discordant."""
    from scipy.stats import binomtest

    return 1.0 if b + c == 0 else float(binomtest(int(c), int(b + c), 0.5).pvalue)


def mean_ci(x, level: float = 0.95, floor: float | None = None) -> tuple[float, float, float]:
    """(mean, low, high) with a Student-t interval (right at the small n of closed-loop runs); one value
    has no interval: (mean, nan, nan). ``floor``: the quantity's lower bound (0 for a duration or a
    distance), below which the interval is cut.

    >>> mean_ci([1.0, 2.0, 30.0], floor=0.0)[1]
    0.0
    """
    from scipy import stats

    x = np.asarray(x, dtype=np.float64)
    if x.size == 0:
        return (math.nan, math.nan, math.nan)
    m = float(x.mean())
    if x.size == 1:
        return (m, math.nan, math.nan)
    h = float(stats.t.ppf(0.5 + level / 2, x.size - 1)) * float(x.std(ddof=1)) / math.sqrt(x.size)
    return (m, m - h if floor is None else max(floor, m - h), m + h)
