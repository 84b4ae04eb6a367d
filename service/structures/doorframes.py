"""Closed doors: no gap in the wall, but a door frame's two jambs standing proud of it."""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np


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


def _bin_medians(t: np.ndarray, d: np.ndarray, edges: np.ndarray, min_count: int) -> np.ndarray:
    """Median of `d` in each bin of `t` (NaN where a bin has fewer than min_count samples)."""
    idx = np.digitize(t, edges) - 1
    ok = (idx >= 0) & (idx < edges.size - 1)
    idx, dd = idx[ok], d[ok]
    # One sort by bin, then by value inside the bin: |d| < 1 m, so bin + (d + 1) / 4 orders both.
    order = np.argsort(idx + (np.clip(dd, -1.0, 1.0) + 1.0) * 0.25)
    idx, dd = idx[order], dd[order]
    n_bins = edges.size - 1
    counts = np.bincount(idx, minlength=n_bins)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    out = np.full(n_bins, np.nan)
    have = counts >= min_count
    out[have] = dd[starts[have] + counts[have] // 2]
    return out


def _finite_median(x: np.ndarray, axis: int) -> np.ndarray:
    """Median over `axis` of the finite values (NaN where none); numpy's nanmedian goes through
    masked arrays on small inputs and costs milliseconds."""
    out = []
    for row in np.moveaxis(x, axis, 0).reshape(x.shape[axis], -1).T:
        v = row[np.isfinite(row)]
        out.append(float(np.median(v)) if v.size else math.nan)
    return np.asarray(out)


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

    Returns:
        (edges (B + 1,), protrusion (2, B) metres toward the camera, NaN where unseen) for the
        lower and upper half of the band.
    """
    lo, hi = band_m
    on = (h >= lo) & (h <= hi) & (d <= thr) & (d >= -(thr + max_proud_m))
    t0, t1 = t_range
    edges = np.arange(t0, t1 + bin_m, bin_m)
    if edges.size < 4:
        return edges, np.full((2, max(0, edges.size - 1)), np.nan)
    mid = 0.5 * (lo + hi)
    halves = [
        _bin_medians(t[on & sel], d[on & sel], edges, min_count) for sel in (h < mid, h >= mid)
    ]
    prof = np.vstack(halves)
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
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # a bin with no samples: all NaN
        both = np.nanmean(prof, axis=0)
    seen = both[np.isfinite(both)]
    noise = float(np.median(np.abs(seen - np.median(seen)))) if seen.size else 0.0
    need = max(min_proud_m, 3.0 * 1.4826 * (noise if math.isfinite(noise) else 0.0))
    with np.errstate(invalid="ignore"):
        # In both halves: a door frame runs from the floor past the top of the band (a desk's
        # legs standing out of its modesty panel do not).
        up = (both >= need) & (np.nan_to_num(prof, nan=-np.inf) >= 0.5 * need).all(axis=0)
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
        if width_m[0] <= t1 - t0 <= width_m[1] and _flanked(
            edges, both, i, j, need, flank_m, view_t
        ):
            out.append(Ridge(t0, t1, float(np.nanmedian(both[i : j + 1]))))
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
        if v.size >= 2 and float(np.median(v)) >= 0.5 * need:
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
            if float(np.median(np.abs(leaf[seen]))) > max_leaf_offset_m:
                continue
            out.append((a, b))
            break
    return out
