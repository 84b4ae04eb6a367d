"""Quadrilateral geometry: image rectangles, point-in-quad, plausibility checks, overlap, error."""

from __future__ import annotations

import cv2
import numpy as np


def rect_corners(width: int, height: int) -> np.ndarray:
    """Corners of a ``width × height`` image: extreme pixel centres TL, TR, BR, BL.

    Returns:
        (4, 2) float32 (u, v) pixels.
    """
    w, h = float(width - 1), float(height - 1)
    return np.array([[0.0, 0.0], [w, 0.0], [w, h], [0.0, h]], np.float32)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.asarray(a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0])


def signed_area(quad: np.ndarray) -> float:
    """Shoelace signed area of a polygon (positive when TL→TR→BR→BL with v pointing down).

    Args:
        quad: (M, 2) vertices.

    Returns:
        Area in px²; its sign is the orientation.
    """
    x, y = quad[:, 0].astype(np.float64), quad[:, 1].astype(np.float64)
    return float(0.5 * (np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y)))


def points_in_quad(xy: np.ndarray, quad: np.ndarray, margin_px: float = 0.0) -> np.ndarray:
    """Which points lie inside a convex quadrilateral.

    Args:
        xy: (N, 2) points, pixels.
        quad: (4, 2) convex quadrilateral, either orientation.
        margin_px: points must be at least this far inside every edge (negative: outside allowed).

    Returns:
        (N,) bool.
    """
    if xy.shape[0] == 0:
        return np.zeros(0, bool)
    q = quad.astype(np.float64)
    sign = 1.0 if signed_area(q) >= 0 else -1.0
    inside = np.ones(xy.shape[0], bool)
    p = xy.astype(np.float64)
    for i in range(4):
        a, b = q[i], q[(i + 1) % 4]
        edge = b - a
        length = max(float(np.hypot(*edge)), 1e-9)
        dist = sign * _cross(np.broadcast_to(edge, p.shape), p - a) / length
        inside &= dist >= margin_px
    return inside


def interior_angles_deg(quad: np.ndarray) -> np.ndarray:
    """Interior angle at each vertex of a quadrilateral, degrees (4,)."""
    q = quad.astype(np.float64)
    prev = np.roll(q, 1, axis=0) - q
    nxt = np.roll(q, -1, axis=0) - q
    cos = np.sum(prev * nxt, axis=1) / np.maximum(
        np.linalg.norm(prev, axis=1) * np.linalg.norm(nxt, axis=1), 1e-12
    )
    return np.asarray(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def is_convex_quad(quad: np.ndarray) -> bool:
    """True when the quadrilateral is strictly convex (hence simple: not self-intersecting)."""
    q = quad.astype(np.float64)
    edges = np.roll(q, -1, axis=0) - q
    turns = _cross(edges, np.roll(edges, -1, axis=0))
    return bool(np.all(turns > 0) or np.all(turns < 0))


def quad_problem(
    quad: np.ndarray,
    reference: np.ndarray,
    *,
    min_area_px2: float,
    max_area_px2: float,
    max_side_ratio: float,
    min_angle_deg: float,
) -> str | None:
    """Why a projected quadrilateral is implausible, or None when it passes every check.

    Args:
        quad: (4, 2) projected corners in the query image.
        reference: (4, 2) the same corners in the model view (sets the expected orientation and
            side proportions).
        min_area_px2: smallest plausible area.
        max_area_px2: largest plausible area.
        max_side_ratio: bound on the spread of per-side scale factors (projected length / model
            length); foreshortening at 75° gives ≈ 4.
        min_angle_deg: every interior angle must lie in [min, 180 − min].

    Returns:
        A short reason (``"not_finite"``, ``"not_convex"``, ``"mirrored"``, ``"area"``,
        ``"side_ratio"``, ``"angle"``) or None.
    """
    if not np.all(np.isfinite(quad)):
        return "not_finite"
    if not is_convex_quad(quad):
        return "not_convex"
    area = signed_area(quad)
    if np.sign(area) != np.sign(signed_area(reference)):
        return "mirrored"
    if not min_area_px2 <= abs(area) <= max_area_px2:
        return "area"
    sides_q = np.linalg.norm(np.roll(quad, -1, axis=0) - quad, axis=1)
    sides_r = np.linalg.norm(np.roll(reference, -1, axis=0) - reference, axis=1)
    scale = sides_q / np.maximum(sides_r, 1e-9)
    if float(scale.max()) > max_side_ratio * max(float(scale.min()), 1e-9):
        return "side_ratio"
    angles = interior_angles_deg(quad)
    if float(angles.min()) < min_angle_deg or float(angles.max()) > 180.0 - min_angle_deg:
        return "angle"
    return None


def polygon_area(points: np.ndarray) -> float:
    """Area of the convex hull of a point set, px² (0 for fewer than 3 points)."""
    if points.shape[0] < 3:
        return 0.0
    hull = cv2.convexHull(points.astype(np.float32).reshape(-1, 1, 2))
    return float(cv2.contourArea(hull))


def quad_iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two convex quadrilaterals (0 when either is degenerate)."""
    pa = a.astype(np.float32).reshape(-1, 1, 2)
    pb = b.astype(np.float32).reshape(-1, 1, 2)
    area_a = abs(float(cv2.contourArea(pa)))
    area_b = abs(float(cv2.contourArea(pb)))
    if area_a <= 0 or area_b <= 0:
        return 0.0
    # intersectConvexConvex wants both polygons with the same (any) orientation.
    if signed_area(a) < 0:
        pa = pa[::-1].copy()
    if signed_area(b) < 0:
        pb = pb[::-1].copy()
    inter, _ = cv2.intersectConvexConvex(pa, pb)
    inter = max(float(inter), 0.0)
    return inter / max(area_a + area_b - inter, 1e-9)


def corner_error_fraction(pred: np.ndarray, truth: np.ndarray, *, reduce: str = "mean") -> float:
    """Corner distance as a fraction of the ground-truth quadrilateral's diagonal.

    The diagonal is the longer of TL–BR and TR–BL.

    Args:
        pred: (4, 2) predicted corners TL, TR, BR, BL, pixels.
        truth: (4, 2) ground-truth corners, same order.
        reduce: ``"mean"`` or ``"max"`` over the four corners.

    Returns:
        Euclidean corner error / diagonal (0.02 = 2 %).
    """
    t = truth.astype(np.float64)
    diag = max(float(np.linalg.norm(t[2] - t[0])), float(np.linalg.norm(t[3] - t[1])), 1e-9)
    err = np.linalg.norm(pred.astype(np.float64) - t, axis=1)
    return float((err.max() if reduce == "max" else err.mean()) / diag)
