"""Order statistics of small 1-D arrays: numpy's numbers, without numpy's per-call overhead.

`np.percentile` and `np.median` spend 30–150 µs a call on argument handling, whatever the
array's size; the detectors call them tens of times a frame on arrays of a few hundred values.
These give the same float (linear interpolation, numpy's default, with numpy's own formula)
from one partition, and fall back on numpy for an empty array or one with a NaN or an inf.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np


def percentiles(values: np.ndarray, qs: Sequence[float]) -> list[float]:
    """`np.percentile(values, qs)` (method 'linear') as floats.

    Args:
        values: a 1-D array (any float or int dtype).
        qs: the percentiles, 0-100.

    Returns:
        One float per percentile, equal to numpy's.
    """
    a = np.asarray(values, dtype=np.float64).ravel()
    n = a.size
    if n == 0 or not np.isfinite(a).all():
        return [float(x) for x in np.atleast_1d(np.percentile(a, list(qs)))]
    plan: list[tuple[int, float]] = []
    kth: set[int] = set()
    for q in qs:
        vi = (n - 1) * (q / 100.0)
        if vi >= n - 1:
            plan.append((n - 1, -1.0))  # the largest value
            kth.add(n - 1)
        elif vi < 0:
            plan.append((0, -1.0))
            kth.add(0)
        else:
            prev = math.floor(vi)
            plan.append((prev, vi - prev))
            kth.update((prev, prev + 1))
    s = np.partition(a, sorted(kth))
    out = []
    for i, gamma in plan:
        if gamma < 0:
            out.append(float(s[i]))
            continue
        lo, hi = s[i], s[i + 1]
        diff = hi - lo
        # numpy's _lerp: from the nearer end.
        out.append(float(hi - diff * (1 - gamma) if gamma >= 0.5 else lo + diff * gamma))
    return out


def percentile(values: np.ndarray, q: float) -> float:
    """`float(np.percentile(values, q))`."""
    return percentiles(values, (q,))[0]


def median(values: np.ndarray) -> float:
    """`float(np.median(values))` (NaN for an empty array)."""
    a = np.asarray(values, dtype=np.float64).ravel()
    n = a.size
    if n == 0:
        return math.nan
    if not np.isfinite(a).all():
        return float(np.median(a))
    half = n // 2
    if n % 2:
        return float(np.partition(a, half)[half])
    s = np.partition(a, (half - 1, half))
    return float((s[half - 1] + s[half]) / 2.0)
