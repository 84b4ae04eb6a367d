"""A jamb's edge in a wall's samples: where the wall ends in every image row, straight and
vertical (the side of a person standing before the wall is neither)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .order import median, percentiles


@dataclass(frozen=True)
class JambRule:
    """What makes a wall's edge a jamb (`DoorwayConfig`'s fields of the same meaning).

    Attributes:
        min_rows: sampled rows in which the edge is seen.
        max_spread_m: the edge is within this of one place in 80 % of the rows (p10-p90)...
        max_scatter_m: ... or within this when it is straight (`max_bend_m`).
        max_bend_m: a straight edge's medians over four bands of rows lie within this.
    """

    min_rows: int
    max_spread_m: float
    max_scatter_m: float
    max_bend_m: float


def jamb_edge(
    t: np.ndarray, rows: np.ndarray, wall_before: bool, rule: JambRule
) -> tuple[float, float] | None:
    """The edge of a wall's samples near one of its ends, and its spread.

    Args:
        t: (M,) the wall's samples near the edge (on its line, in the band), along it, m.
        rows: (M,) their sampled rows.
        wall_before: the wall lies before the edge (smaller t: per row its last sample is the
            edge), else after it (its first sample).
        rule: what makes the edge a jamb.

    Returns:
        (the median over rows of the per-row edge, its p10-p90 spread) in metres, or None
        when it is no jamb: seen in too few rows, or wandering (a jamb is straight and
        vertical, so its edge is at the same place in every row, or scatters about one
        place at every height).
    """
    per_row = _per_row(t, rows, np.maximum if wall_before else np.minimum)
    if per_row.size < rule.min_rows:
        return None
    p10, p50, p90 = percentiles(per_row, (10, 50, 90))
    spread = float(p90 - p10)
    if spread > rule.max_spread_m and not (
        spread <= rule.max_scatter_m and bend_m(per_row) <= rule.max_bend_m
    ):
        return None
    return float(p50), spread


def jamb_edges(
    t: np.ndarray, rows: np.ndarray, gap: tuple[float, float], reach: float, rule: JambRule
) -> tuple[float, float, float] | None:
    """The jambs' inner edges on each side of a gap in a wall's samples, and their spread:
    per image row, the wall's last sample before the gap and first after it; the median over
    rows (a coarse bin edge is refined).

    Args:
        t: (M,) the wall's own samples (on its line, in the band): along the wall, metres.
        rows: (M,) their sampled rows.
        gap: the gap's (start, end) along the wall, metres.
        reach: the edges are looked for this far outside the gap, metres.
        rule: what makes an edge a jamb.

    Returns:
        (left edge, right edge, the worse side's spread) in metres; None when either edge is
        not a jamb (`jamb_edge`).
    """
    a, b = gap
    left = (t < a + 1e-6) & (t > a - reach)
    right = (t > b - 1e-6) & (t < b + reach)
    found = []
    for side, before in ((left, True), (right, False)):
        edge = jamb_edge(t[side], rows[side], before, rule)
        if edge is None:
            return None
        found.append(edge)
    (e0, s0), (e1, s1) = found
    return e0, e1, max(s0, s1)


def bend_m(per_row: np.ndarray) -> float:
    """How far an edge's medians over four bands of its rows (in row order: heights) lie
    apart, metres: about 0 for a straight vertical edge, however noisy its rows."""
    meds = [median(band) for band in np.array_split(per_row, 4)]
    return float(max(meds) - min(meds))


def _per_row(t: np.ndarray, rows: np.ndarray, reduce: np.ufunc) -> np.ndarray:
    """(R,) `reduce` (np.maximum or np.minimum) of t in each sampled row, in row order."""
    if t.size == 0:
        return t
    order = np.argsort(rows, kind="stable")
    r, tt = rows[order], t[order]
    starts = np.flatnonzero(np.r_[True, r[1:] != r[:-1]])
    return reduce.reduceat(tt, starts)
