"""Summary statistics of the reports over seeds and episodes (rliable's advice: medians,
interquartile means and confidence intervals rather than one lucky run)."""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np

Z_95 = 1.959963984540054  # the standard normal's 97.5 % quantile

__all__ = ["Z_95", "iqm", "median", "wilson_interval"]


def median(values: Iterable[float | None]) -> float:
    """The median of the values that are not None; NaN when none is left."""
    kept = [v for v in values if v is not None]
    return float(np.median(kept)) if kept else math.nan


def iqm(values: Iterable[float]) -> float:
    """Interquartile mean (rliable): the mean of the middle 50 % of the values; NaN for none."""
    v = np.sort(np.asarray(list(values), dtype=float))
    n = len(v)
    if n == 0:
        return math.nan
    lo, hi = int(np.floor(0.25 * n)), int(np.ceil(0.75 * n))
    return float(v[lo:hi].mean()) if hi > lo else float(v.mean())


def wilson_interval(k: int, n: int, z: float = Z_95) -> tuple[float, float]:
    """The Wilson score interval of a proportion ``k / n`` (95 % by default); NaNs for n = 0."""
    if n == 0:
        return (math.nan, math.nan)
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return (max(0.0, centre - half), min(1.0, centre + half))
