"""Summary statistics of the experiment tables: percentiles, medians with quartiles, paired differences.

Quantiles interpolate linearly between order statistics (numpy's default, Hyndman–Fan type 7): with n sorted
values x_0..x_{n-1}, the p-quantile is x at the fractional rank (n − 1)·p.
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from hfmpc.common.errors import InputError


def _finite_values(name: str, values: Sequence[float] | np.ndarray) -> np.ndarray:
    try:
        a = np.asarray(values, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise InputError(name, values, "must be a sequence of numbers") from None
    if not np.isfinite(a).all():
        raise InputError(name, a.tolist(), "must be finite numbers")
    return a


def percentiles(values: Sequence[float] | np.ndarray) -> dict[str, float]:
    """median, p95, p99 and max of a non-empty sample."""
    a = _finite_values("values", values)
    if len(a) == 0:
        raise InputError("values", [], "need at least one value")
    return {"median": float(np.median(a)), "p95": float(np.percentile(a, 95)),
            "p99": float(np.percentile(a, 99)), "max": float(a.max())}


def quartiles(values: Sequence[float] | np.ndarray) -> dict[str, float | int | None]:
    """n, median, q1, q3 of a sample; the three are None for an empty sample (a table cell with no data)."""
    a = _finite_values("values", values)
    if len(a) == 0:
        return {"n": 0, "median": None, "q1": None, "q3": None}
    q1, median, q3 = np.percentile(a, [25.0, 50.0, 75.0])
    return {"n": int(len(a)), "median": float(median), "q1": float(q1), "q3": float(q3)}


def paired_differences(a: Sequence[float] | np.ndarray, b: Sequence[float] | np.ndarray) -> dict:
    """Δ_i = a_i − b_i over matched pairs: median [Q1, Q3] of Δ and the fraction of pairs with Δ > 0, < 0, = 0."""
    x, y = _finite_values("a", a), _finite_values("b", b)
    if x.shape != y.shape:
        raise InputError("b", len(y), f"needs as many values as a ({len(x)}) to pair them")
    delta = x - y
    n = len(delta)
    fractions = {"positive": math.nan, "negative": math.nan, "zero": math.nan} if n == 0 else {
        "positive": float(np.count_nonzero(delta > 0.0) / n), "negative": float(np.count_nonzero(delta < 0.0) / n),
        "zero": float(np.count_nonzero(delta == 0.0) / n)}
    return {**quartiles(delta), "fraction": fractions, "differences": delta.tolist()}
