"""Summary statistics of experiment cells: means with standard errors and paired intervals.

An experiment repeats every cell (method × setting) over independent repetitions; its tables
report, over the repetitions ``x_1 … x_n`` of a cell,

* the mean ``x̄`` and its standard error ``s / √n`` (:func:`mean_se`), where
  ``s² = Σ (x_i − x̄)² / (n − 1)``;
* for two methods run on the same repetitions (the same data and seeds), the mean of the
  paired differences ``d_i = x_i − y_i`` and its two-sided 95 % Student-t interval
  ``d̄ ± t_{0.975, n−1} s_d / √n`` (:func:`paired_interval`), which is narrower than the
  difference of two unpaired intervals whenever the methods' errors move together.

Non-finite entries (a repetition without unvisited states, say) are left out of both.

Example:
  >>> mean_se([1.0, 2.0, 3.0])
  (2.0, 0.5773502691896258)
  >>> round(t_quantile(0.975, 4), 4)
  2.7764
"""

from __future__ import annotations

import numpy as np
from jax.scipy.special import betainc


def mean_se(values) -> tuple[float, float]:
    """Mean and standard error of the finite ``values`` (NaN, NaN if none; the error is NaN
    for a single value)."""
    v = np.asarray([x for x in values if np.isfinite(x)], float)
    if v.size == 0:
        return float("nan"), float("nan")
    se = v.std(ddof=1) / np.sqrt(v.size) if v.size > 1 else float("nan")
    return float(v.mean()), float(se)


def t_quantile(p: float, df: int) -> float:
    """Quantile of Student's t with ``df`` degrees of freedom (``p > 0.5``), by bisection on
    ``F(t) = 1 − I_{df/(df+t²)}(df/2, 1/2) / 2`` (the regularised incomplete beta ``I``).

    Sixty halvings of a bracket ``[0, 2^k]`` that holds the quantile give it to about
    ``2^(k − 60)``, far below the printed precision of any table."""

    def cdf(t):
        return 1.0 - 0.5 * float(betainc(0.5 * df, 0.5, df / (df + t * t)))

    lo, hi = 0.0, 1.0
    while cdf(hi) < p:
        hi *= 2.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if cdf(mid) < p else (lo, mid)
    return 0.5 * (lo + hi)


def paired_interval(diff) -> tuple[float, float, float]:
    """Mean of paired differences and its 95 % t-interval ``(mean, low, high)`` (finite
    entries only; NaN bounds with fewer than two, all NaN with none)."""
    d = np.asarray([x for x in diff if np.isfinite(x)], float)
    if d.size == 0:
        return float("nan"), float("nan"), float("nan")
    if d.size < 2:
        return float(d.mean()), float("nan"), float("nan")
    half = t_quantile(0.975, d.size - 1) * d.std(ddof=1) / np.sqrt(d.size)
    return float(d.mean()), float(d.mean() - half), float(d.mean() + half)
