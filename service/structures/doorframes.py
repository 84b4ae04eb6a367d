"""Closed doors: no gap in the wall, but a door frame's two jambs standing proud of it."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .order import median


@dataclass
class Ridge:
    """A vertical strip of a wall standing out toward the camera (a jamb, a pilaster).

    Attributes:
        t0: start along the wall, metres.
        t1: end along the wall, metres.
        proud_m: median protrusion, metres.
    """

    t0: float
    t1: float
    proud_m: float


def bin_index(values: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """`np.digitize(values, edges) - 1` for evenly spaced increasing `edges` (B + 1,): the bin
    j with edges[j] <= v < edges[j + 1], -1 below the first edge, B from the last one on (and
    for NaN). Estimated from the spacing, then corrected by one step against the edges
    themselves (rounding moves the estimate by less than a bin): the same bins, without
    digitize's binary search per value."""
    n = edges.size
    v = np.asarray(values, dtype=np.float64)
    if n < 2 or v.size == 0:
        return np.digitize(v, edges) - 1
    step = (float(edges[-1]) - float(edges[0])) / (n - 1)
    est = np.floor((v - edges[0]) / step)
    nan = np.isnan(est)
    has_nan = bool(nan.any())
    if has_nan:
        est[nan] = 0.0
    np.clip(est, 0, n - 2, out=est)
    j = est.astype(np.intp)
    j -= edges[j] > v
    j += edges[j + 1] <= v
    if has_nan:
        j[np.isnan(v)] = n - 1
    return j


def _bin_medians(t: np.ndarray, d: np.ndarray, edges: np.ndarray, min_count: int) -> np.ndarray:
    """Median of `d` in each bin of `t` (NaN where a bin has fewer than min_count samples)."""
    idx = bin_index(t, edges)
    ok = (idx >= 0) & (idx < edges.size - 1)
    idx, dd = idx[ok], d[ok]
    # One sort by bin, then by value inside the bin: |d| < 1 m, so bin + (d + 1) / 4 orders
    # both. The keys are sorted themselves (three times faster than sorting their indices)
    # and each median is read back from its key (to ~1e-13 m).
    n_bins = edges.size - 1
    counts = np.bincount(idx, minlength=n_bins)
    key = np.sort(idx + (np.clip(dd, -1.0, 1.0) + 1.0) * 0.25)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    out = np.full(n_bins, np.nan)
    have = np.flatnonzero(counts >= min_count)
    out[have] = (key[starts[have] + counts[have] // 2] - have) * 4.0 - 1.0
    return out


def _nanmean0(x: np.ndarray) -> np.ndarray:
    """np.nanmean(x, axis=0) without its warnings machinery (NaN where a column has none)."""
    fin = np.isfinite(x)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.asarray(np.where(fin, x, 0.0).sum(axis=0) / fin.sum(axis=0))


def _finite_median(x: np.ndarray, axis: int) -> np.ndarray:
    """Median over `axis` of the finite values (NaN where none); numpy's nanmedian goes through
    masked arrays on small inputs and costs milliseconds."""
    rows = np.moveaxis(x, axis, 0).reshape(x.shape[axis], -1).T
    return np.asarray([median(row[np.isfinite(row)]) for row in rows])


def protrusion_profile(
    t: np.ndarray,
    d: np.ndarray,
    thr: np.ndarray,
    h: np.ndarray,
    t_range: tuple[float, float],
    *,
    band_m: tuple[float, float],
    bin_m: float = 0.02,
    max_proud_m: float = 0.05,
    min_count: int = 4,
    band: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """How far a wall stands out toward the camera along its length, in two height halves.

    Args:
        t: (N,) samples' positions along the wall, metres.
        d: (N,) their distances behind the wall line (negative: in front), metres.
        thr: (N,) the wall's inlier distance at each sample's range, metres.
        h: (N,) their heights, metres.
        t_range: the wall's extent along its length, metres.
        band_m: the heights used (split at the middle), metres.
        bin_m: bin width along the wall, metres.
        max_proud_m: samples up to this far in front of the wall line are taken, metres.
        min_count: a bin's median needs this many samples.
        band: (N,) the samples within `band_m`, when the caller has it already.

    Returns:
        (edges (B + 1,), protrusion (2, B) metres toward the camera, NaN where unseen) for the
        lower and upper half of the band.
    """
    lo, hi = band_m
    t0, t1 = t_range
    edges = np.arange(t0, t1 + bin_m, bin_m)
    if edges.size < 4:
        return edges, np.full((2, max(0, edges.size - 1)), np.nan)
    if band is None:
        band = (h >= lo) & (h <= hi)
    on = np.flatnonzero(band & (d <= thr) & (d >= -(thr + max_proud_m)))
    t_on, d_on = t[on], d[on]
    low = h[on] < 0.5 * (lo + hi)
    prof = np.vstack([_bin_medians(t_on[sel], d_on[sel], edges, min_count) for sel in (low, ~low)])
    return edges, _finite_median(prof, 1)[:, None] - prof


def find_ridges(
    edges: np.ndarray,
    prof: np.ndarray,
    *,
    min_proud_m: float = 0.005,
    width_m: tuple[float, float] = (0.025, 0.16),
    flank_m: float = 0.15,
    view_t: tuple[float, float] = (-math.inf, math.inf),
) -> list[Ridge]:
    """Strips that stand out: in the mean of both height halves by 3 robust sigmas of the
    profile (and `min_proud_m`), and in each half (seen) by at least half of that; with the
    wall seen back in its plane on both sides within `flank_m` (a room's corner, where the
    wall ends against a side wall, stands out too, but has no wall beyond it) unless that side
    lies outside the field of view (`view_t`, metres along the wall). A 6 cm jamb 1 cm proud
    stands out in one bin only from about 3 m on (the bins widen with range): one bin of
    `width_m[0]` or more counts."""
    if prof.shape[1] == 0:
        return []
    both = _nanmean0(prof)  # NaN in a bin with no samples
    seen = both[np.isfinite(both)]
    noise = median(np.abs(seen - median(seen))) if seen.size else 0.0
    need = max(min_proud_m, 3.0 * 1.4826 * (noise if math.isfinite(noise) else 0.0))
    with np.errstate(invalid="ignore"):
        up = both >= need
    out: list[Ridge] = []
    i, n = 0, up.size
    while i < n:
        if not up[i]:
            i += 1
            continue
        j = i
        while j + 1 < n and up[j + 1]:
            j += 1
        t0, t1 = float(edges[i]), float(edges[j + 1])
        # In both halves: a door frame runs from the floor past the top of the band (a desk's
        # legs standing out of its modesty panel do not). Judged over the strip, not per bin:
        # at 3 m and more one bin's half holds a few noisy samples.
        halves = np.nan_to_num(prof[:, i : j + 1], nan=-np.inf)
        tall = bool(np.all(np.median(halves, axis=1) >= 0.5 * need))
        if (
            tall
            and width_m[0] <= t1 - t0 <= width_m[1]
            and _flanked(edges, both, i, j, need, flank_m, view_t)
        ):
            out.append(Ridge(t0, t1, median(both[i : j + 1])))  # all seen: `up`
        i = j + 1
    return out


def _flanked(
    edges: np.ndarray,
    both: np.ndarray,
    i: int,
    j: int,
    need: float,
    flank_m: float,
    view_t: tuple[float, float],
) -> bool:
    """Bins i..j have the wall in its plane beside them on both sides: within `flank_m`, at
    least two seen bins, their median less than half of `need` proud; a side that runs out of
    the field of view within `flank_m` needs only that what is seen of it is wall."""
    t0, t1 = float(edges[i]), float(edges[j + 1])
    left = (edges[1:] <= t0) & (edges[1:] > t0 - flank_m)
    right = (edges[:-1] >= t1) & (edges[:-1] < t1 + flank_m)
    out_of_view = (t0 - flank_m < view_t[0], t1 + flank_m > view_t[1])
    for side, unseen in zip((left, right), out_of_view, strict=True):
        v = both[side]
        v = v[np.isfinite(v)]
        if v.size >= 2 and median(v) >= 0.5 * need:
            return False  # something else stands beside it
        if v.size < 2 and not unseen:
            return False  # in view, yet no wall beside it: the wall ends there
    return True


def closed_frames(
    edges: np.ndarray,
    prof: np.ndarray,
    ridges: list[Ridge],
    *,
    width_m: tuple[float, float],
    max_leaf_offset_m: float = 0.02,
    min_leaf_seen: float = 0.7,
) -> list[tuple[float, float]]:
    """Pairs of ridges that frame a closed leaf: their inner edges (start, end), metres.

    Between the two jambs the leaf is seen (in `min_leaf_seen` of the bins) within
    `max_leaf_offset_m` of the wall plane: a door closes the opening.
    """
    centres = 0.5 * (edges[:-1] + edges[1:])
    out: list[tuple[float, float]] = []
    for k, left in enumerate(ridges):
        for right in ridges[k + 1 :]:
            a, b = left.t1, right.t0
            if not width_m[0] <= b - a <= width_m[1]:
                continue
            inside = (centres > a + 0.02) & (centres < b - 0.02)
            leaf = prof[:, inside]
            seen = np.isfinite(leaf)
            if seen.mean(axis=1).min() < min_leaf_seen:  # the leaf in both halves
                continue
            if median(np.abs(leaf[seen])) > max_leaf_offset_m:
                continue
            out.append((a, b))
            break
    return out
