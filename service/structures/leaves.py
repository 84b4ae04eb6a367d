"""A door leaf in an opening: the panel's line, where it is hinged, and the passage it leaves."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .walls import Wall, band_threshold_m, find_walls


@dataclass(frozen=True)
class Leaf:
    """A leaf's line where it meets the wall.

    Attributes:
        angle_deg: its angle to the wall, degrees.
        hinge_t: where its line meets the wall line, metres along the wall.
        touch_m: how near its seen samples come to that hinge point, metres.
        seen_m: how far from the hinge point its seen samples reach along its line, metres.
    """

    angle_deg: float
    hinge_t: float
    touch_m: float
    seen_m: float


def find_leaf(
    x: np.ndarray,
    z: np.ndarray,
    d: np.ndarray,
    wall: Wall,
    a: float,
    b: float,
    min_leaf_m: float,
    hinge_reach_m: float,
) -> Leaf | None:
    """A leaf in the opening: a straight vertical panel in front of or behind the wall whose
    line meets the wall near a jamb or inside the opening (its hinge end may be unseen: a
    leaf seen edge-on gives no depth). `x`, `z`, `d`: the samples in the opening; `a`, `b`:
    its jambs along the wall; `min_leaf_m`: the shortest leaf seen; `hinge_reach_m`: the
    leaf's line meets the wall within this of the opening, metres.

    Returns:
        The leaf of the most samples, or None.
    """
    best: Leaf | None = None
    best_n = 0
    for side in (d < 0, d > 0):
        px, pz = x[side], z[side]
        if px.size < 15:
            continue
        lines = find_walls((px, pz), max_walls=1, min_inliers=15, min_extent_m=min_leaf_m)
        if not lines or lines[0].n_inliers <= best_n:
            continue
        line = lines[0]
        # Where the leaf's line meets the wall's line.
        denom = float(line.along @ wall.normal)
        if abs(denom) < 1e-6:
            continue
        s = float((wall.origin_xz - line.origin_xz) @ wall.normal) / denom
        hinge_t = float((line.origin_xz + s * line.along - wall.origin_xz) @ wall.along)
        if not a - hinge_reach_m <= hinge_t <= b + hinge_reach_m:
            continue
        cosang = abs(float(line.along @ wall.along))
        # How close the leaf's seen samples come to its hinge.
        hx, hz = wall.origin_xz + hinge_t * wall.along
        on = np.abs(line.behind_xz(px, pz)) <= band_threshold_m(np.sqrt(px * px + pz * pz))
        if on.any():
            dx, dz = px[on] - hx, pz[on] - hz
            dist = np.sqrt(dx * dx + dz * dz)
            touch, seen = float(np.min(dist)), float(np.max(dist))
        else:
            touch, seen = math.inf, 0.0
        best = Leaf(math.degrees(math.acos(min(1.0, cosang))), hinge_t, touch, seen)
        best_n = line.n_inliers
    return best


def passage_beside_leaf(
    jambs: tuple[float, float],
    seen: tuple[float, float],
    angle_deg: float,
    hinge_t: float,
    thickness_m: float,
    seen_share: float,
) -> tuple[float, float]:
    """The passage an ajar leaf leaves, along the wall: from the leaf's free edge to the far
    jamb. A leaf fills its frame, so it takes the opening's width times cos(angle) (plus its
    thickness times sin(angle)) from its hinge side; the gap seen between the samples is an
    upper bound only (the free edge, swung toward the camera, is often not seen), so the
    passage is the narrower of the two, when the leaf is seen along at least ``seen_share``
    of what it takes (else the gap seen stands)."""
    a, b = jambs
    th = math.radians(angle_deg)
    taken = (b - a) * math.cos(th) + thickness_m * math.sin(th)
    c0, c1 = seen
    at_a = abs(hinge_t - a) <= abs(hinge_t - b)
    # Only a leaf seen along most of what it takes is one: a line fitted to something else in
    # an open doorway (the wall beyond, seen at an angle) predicts a leaf that is not there.
    if (c0 - a if at_a else b - c1) < seen_share * taken:
        return seen
    if at_a:
        return min(max(c0, a + taken), c1), c1
    return c0, max(min(c1, b - taken), c0)
