"""A horizontal surface in the region: the object's support, its own top, or a neighbour's top.

The support removal (thesis §5.4.1: a table under a mug) takes out a horizontal plane with
enough points above it, and everything below it. That is right when the object stands on
the plane. A neighbour's top is also a horizontal plane with points above it: a box touching
a laptop's side has its top at 9 cm, the laptop's lid rises to 23 cm beside it, and cutting
everything under 11 cm took the lid's lower half off (the laptop measured 0.14 m high).

Seen from above, an object stands over its support: its footprint lies inside the surface's
outline (the table is seen around the mug). A neighbour's top lies beside the object: what
stands above it is outside its outline. A neighbour is then taken out as one thing, its top
and whatever stands under the top's outline up to that height (its sides), and the object
keeps its points below that height. The 2D stage's seeds, where given, say what the object
is: the seeds above the surface are its footprint.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

from .extraction_config import ExtractionConfig

#: What a horizontal surface is to the object: its support (remove it and everything below),
#: the object's own top (keep), or a neighbour's top (remove the neighbour alone).
Role = Literal["support", "own", "neighbour"]

#: Ground-grid cell of the outlines, metres.
_CELL_M = 0.01


@dataclass(frozen=True)
class Outline:
    """A surface's outline seen from above: its ground points' filled convex hull, dilated.

    Attributes:
        lo: (2,) the grid's origin on the ground axes, metres.
        mask: (nx, nz) bool cells inside the outline.
    """

    lo: np.ndarray
    mask: np.ndarray

    def covers(self, ground: np.ndarray) -> np.ndarray:
        """(N,) bool: the ground points (N, 2) that lie inside the outline (NaN: False)."""
        g = np.asarray(ground, dtype=np.float64).reshape(-1, 2)
        out = np.zeros(g.shape[0], dtype=bool)
        ok = np.all(np.isfinite(g), axis=1)
        ij = np.floor((g[ok] - self.lo) / _CELL_M).astype(np.int64)
        inside = (
            (ij[:, 0] >= 0)
            & (ij[:, 0] < self.mask.shape[0])
            & (ij[:, 1] >= 0)
            & (ij[:, 1] < self.mask.shape[1])
        )
        hit = np.zeros(ij.shape[0], dtype=bool)
        hit[inside] = self.mask[ij[inside, 0], ij[inside, 1]]
        out[ok] = hit
        return out


def outline_of(ground: np.ndarray, margin_m: float) -> Outline | None:
    """The outline of a surface's ground points (N, 2), grown by `margin_m`; None when
    fewer than three points have a position."""
    g = np.asarray(ground, dtype=np.float64).reshape(-1, 2)
    g = g[np.all(np.isfinite(g), axis=1)]
    if g.shape[0] < 3:
        return None
    pad = int(np.ceil(margin_m / _CELL_M)) + 1
    lo = g.min(axis=0) - pad * _CELL_M
    ij = np.floor((g - lo) / _CELL_M).astype(np.int32)
    shape = (int(ij[:, 0].max()) + pad + 1, int(ij[:, 1].max()) + pad + 1)
    mask = np.zeros(shape, dtype=np.uint8)
    # OpenCV's points are (x, y) = (column, row): the grid's (i, j) is (row, column).
    hull = cv2.convexHull(ij[:, ::-1].reshape(-1, 1, 2))
    cv2.fillConvexPoly(mask, hull, 1)
    r = int(np.ceil(margin_m / _CELL_M))
    grown: np.ndarray = mask
    if r > 0:
        grown = cv2.dilate(mask, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1,) * 2))
    return Outline(lo, np.asarray(grown, dtype=bool))


def top_role(
    plane_ground: np.ndarray,
    top_up_m: float,
    above_ground: np.ndarray,
    cfg: ExtractionConfig,
    seeds_level_up: np.ndarray | None = None,
    seeds_ground: np.ndarray | None = None,
    edge_m: float = 0.0,
) -> tuple[Role, Outline | None]:
    """What the horizontal surface at `top_up_m` is to the object, and its outline.

    Args:
        plane_ground: (N, 2) the surface's points on the ground axes, metres.
        top_up_m: its height (upward, any origin shared with the other heights), metres.
        above_ground: (M, 2) ground positions of the region's points above the surface:
            the object's footprint when no seeds are given.
        cfg: `support_cover_fraction`, `neighbour_margin_m`, `seed_cluster_fraction`,
            `min_seeds`, `distance_threshold`.
        seeds_level_up, seeds_ground: the seeds' heights (same origin) and ground positions
            (NaN where a seed has no reading), or None.
        edge_m: how far inside its true edge the surface's points stop, metres (the normals'
            support: a point whose normal spans the edge is not horizontal).

    Returns:
        ('support' | 'own' | 'neighbour', the outline or None).
    """
    thr = cfg.distance_threshold
    below = False
    obj = np.asarray(above_ground, dtype=np.float64).reshape(-1, 2)
    if seeds_level_up is not None and seeds_ground is not None:
        up = np.asarray(seeds_level_up, dtype=np.float64)
        ok = np.isfinite(up)
        if ok.any():
            # Today's rule: a surface with seeds below it (or on it) is not their support.
            below = float(np.mean(up[ok] <= top_up_m + thr)) > cfg.seed_cluster_fraction
            over = ok & (up > top_up_m + thr)
            if np.count_nonzero(over) < cfg.min_seeds:
                return ("own" if below else "support"), None
            obj = np.asarray(seeds_ground, dtype=np.float64)[over]
    outline = outline_of(plane_ground, cfg.neighbour_margin_m + edge_m)
    if outline is None or obj.shape[0] == 0:
        return ("own" if below else "support"), outline
    if float(np.mean(outline.covers(obj))) >= cfg.support_cover_fraction:
        return ("own" if below else "support"), outline
    return "neighbour", outline


def neighbour_mask(
    ground: np.ndarray, up_m: np.ndarray, outline: Outline, top_up_m: float, thr_m: float
) -> np.ndarray:
    """Bool mask (shape of `up_m`): the neighbour, its top and what stands under the top's
    outline up to its height (within `thr_m` above it)."""
    g = np.asarray(ground).reshape(-1, 2)
    u = np.asarray(up_m).reshape(-1)
    with np.errstate(invalid="ignore"):
        low = u <= top_up_m + thr_m
    return (outline.covers(g) & low).reshape(np.shape(up_m))
