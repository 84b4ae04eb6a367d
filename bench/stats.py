"""Summary statistics of a list of figures, as the benches report them."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

_STATS: dict[str, Callable[[np.ndarray], float]] = {
    "min": lambda a: float(a.min()),
    "p5": lambda a: float(np.percentile(a, 5)),
    "median": lambda a: float(np.median(a)),
    "mean": lambda a: float(a.mean()),
    "std": lambda a: float(a.std()),
    "p90": lambda a: float(np.percentile(a, 90)),
    "p95": lambda a: float(np.percentile(a, 95)),
    "max": lambda a: float(a.max()),
}


def describe(values: Sequence[float], keys: Sequence[str]) -> dict[str, float]:
    """``{"n": count, key: statistic, …}`` in the order of `keys`; ``{"n": 0}`` when empty.

    Keys: min, p5, median, mean, std, p90, p95, max.
    """
    if not values:
        return {"n": 0}
    a = np.asarray(values, dtype=np.float64)
    return {"n": int(a.size), **{k: _STATS[k](a) for k in keys}}
