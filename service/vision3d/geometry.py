"""Object information (thesis §5.3): size, yaw, corners and distance of an object cloud's box."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from service.vision3d.errors import GeometryError
from service.vision3d.transforms import (
    DOWN_AXIS,
    GROUND_AXES,
    LevelFrame,
    kinect_sigma_z_m,
    wrap_yaw_deg,
)

log = logging.getLogger(__name__)

Estimator = Literal["rect", "thesis"]


class GeometryConfig(BaseModel):
    """Parameters of `estimate_box`."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    estimator: Estimator = Field(
        default="rect",
        description="Footprint reported: 'rect' (robust minimum-area rectangle of the ground "
        "projection, more accurate in the benchmark) or 'thesis' (three slices, visible corners, "
        "hidden corner by Cramer's rule). Both are always computed.",
    )
    slice_thickness_m: float = Field(default=0.03, gt=0, description="Thesis slices, metres.")
    trim_fraction: float = Field(
        default=0.002,
        ge=0,
        lt=0.5,
        description="Robust extremes: fraction of the points left "
        "outside each side of the rect footprint and of the height (at least one point).",
    )
    snap_to_support_m: float = Field(
        default=0.06,
        ge=0,
        description="A bottom within this of the floor/support plane rests "
        "on it (the plane removal cut the object's lowest centimetres).",
    )
    max_points: int = Field(default=1500, ge=100, description="Points used (subsampled above).")
    yaw_search_deg: float = Field(
        default=8.0,
        ge=0,
        le=45,
        description="Rect refinement: search ± this around cv2.minAreaRect's angle, degrees.",
    )
    yaw_step_deg: float = Field(default=1.0, gt=0, description="Rect refinement step, degrees.")
    min_points: int = Field(default=20, ge=3, description="Fewest points for a box.")


@dataclass
class Footprint:
    """A rectangle on the ground (level x, z), its size and heading.

    Attributes:
        corners_xz: (4, 2) corners counter-clockwise seen from above, metres.
        centre_xz: (2,) centre, metres.
        length_m: the longer side, metres.
        width_m: the shorter side, metres.
        yaw_deg: heading of the length axis from level +x toward +z, (-90, 90].
        method: "rect" or "thesis".
        visible_xz: (3, 2) the thesis's visible corners A (min x), B (min z), C (max x), or None.
        hidden_xz: (2,) the hidden corner by Cramer's rule, or None (degenerate L).
    """

    corners_xz: np.ndarray
    centre_xz: np.ndarray
    length_m: float
    width_m: float
    yaw_deg: float
    method: str
    visible_xz: np.ndarray | None = None
    hidden_xz: np.ndarray | None = None


@dataclass
class BoxEstimate:
    """An object's box in the level frame, with camera- and base-frame copies when known.

    Attributes:
        size_lwh_m: (3,) length ≥ width, width, height, metres.
        yaw_deg: heading of the length axis, level frame (camera's horizontal right axis →
            forward, counter-clockwise from above), (-90, 90].
        center_level: (3,) box centre, level frame, metres.
        corners_level: (8, 3) bottom 4 counter-clockwise from above, then top 4, metres.
        reference_corner: index (0-7) of the corner nearest to the camera.
        distance_m: Euclidean distance from the optical centre to that corner, metres.
        uncertainty_m: Kinect 1-sigma depth noise at `distance_m`, metres.
        footprint: the reported footprint; `rect` and `thesis` hold both estimates.
        center_cam, corners_cam: the same in the camera optical frame (when a level frame was
            given); center_base, corners_base, base_yaw_deg in the chair's base frame (mount).
    """

    size_lwh_m: np.ndarray
    yaw_deg: float
    center_level: np.ndarray
    corners_level: np.ndarray
    reference_corner: int
    distance_m: float
    uncertainty_m: float
    footprint: Footprint
    rect: Footprint | None
    thesis: Footprint | None
    y_top_m: float
    y_bottom_m: float
    center_cam: np.ndarray | None = None
    corners_cam: np.ndarray | None = None
    center_base: np.ndarray | None = None
    corners_base: np.ndarray | None = None
    base_yaw_deg: float | None = None


def _rect_from_axes(centre: np.ndarray, yaw_deg: float, length: float, width: float) -> np.ndarray:
    """(4, 2) corners counter-clockwise from above: −L−W, +L−W, +L+W, −L+W."""
    t = math.radians(yaw_deg)
    e_len = np.array([math.cos(t), math.sin(t)])
    e_wid = np.array([-math.sin(t), math.cos(t)])  # +90° counter-clockwise
    hl, hw = length / 2, width / 2
    return np.array(
        [
            centre - hl * e_len - hw * e_wid,
            centre + hl * e_len - hw * e_wid,
            centre + hl * e_len + hw * e_wid,
            centre - hl * e_len + hw * e_wid,
        ]
    )


def _footprint(
    centre: np.ndarray,
    dir_a_deg: float,
    size_a: float,
    size_b: float,
    method: str,
    **extra: np.ndarray | None,
) -> Footprint:
    """Footprint from a centre, the heading of side a and the two side lengths."""
    if size_a >= size_b:
        yaw, length, width = wrap_yaw_deg(dir_a_deg), size_a, size_b
    else:
        yaw, length, width = wrap_yaw_deg(dir_a_deg + 90.0), size_b, size_a
    corners = _rect_from_axes(centre, yaw, length, width)
    return Footprint(
        corners, np.asarray(centre, float), float(length), float(width), yaw, method, **extra
    )


def hidden_corner_cramer(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray | None:
    """The hidden corner D of a rectangle from its visible corners A, B, C (thesis §5.3.1).

    D lies on the line through A perpendicular to AB and on the line through C perpendicular
    to CB: the 2×2 system (B−A)·D = (B−A)·A, (B−C)·D = (B−C)·C, solved by Cramer's rule.

    Args:
        a: (2,) visible corner at one end of the L, ground (x, z), metres.
        b: (2,) the L's inner corner (nearest the camera).
        c: (2,) the corner at the other end.

    Returns:
        (2,) D, or None when the system is singular (A, B, C collinear).
    """
    ab, cb = b - a, b - c
    a11, a12, e = ab[0], ab[1], float(ab @ a)
    a21, a22, f = cb[0], cb[1], float(cb @ c)
    det = a11 * a22 - a12 * a21
    scale = float(np.linalg.norm(ab) * np.linalg.norm(cb))
    if scale == 0.0 or abs(det) < 0.05 * scale:  # sides within ~3° of parallel
        return None
    return np.array([(e * a22 - a12 * f) / det, (a11 * f - e * a21) / det])


def thesis_footprint(points_level: np.ndarray, *, slice_thickness_m: float = 0.03) -> Footprint:
    """The thesis's footprint: three slices, visible corners, hidden corner (§5.3, §5.4.2).

    Args:
        points_level: (N, 3) object points, level frame, metres.
        slice_thickness_m: height of the bottom, middle and top slices, metres.
    """
    y = points_level[:, DOWN_AXIS]
    y_top, y_bot = float(y.min()), float(y.max())
    mid = 0.5 * (y_top + y_bot)
    t = slice_thickness_m
    in_slices = (y <= y_top + t) | (y >= y_bot - t) | (np.abs(y - mid) <= t / 2)
    g = points_level[in_slices][:, GROUND_AXES]
    a = g[np.argmin(g[:, 0])]
    c = g[np.argmax(g[:, 0])]
    b = g[np.argmin(g[:, 1])]
    d = None
    if min(np.linalg.norm(b - a), np.linalg.norm(b - c)) > 0.02:
        d = hidden_corner_cramer(a, b, c)
    if d is not None:
        s1, s2 = float(np.linalg.norm(b - a)), float(np.linalg.norm(c - b))
        # The yaw comes from the biggest visible face.
        ab = b - a
        dir_ab = math.degrees(math.atan2(ab[1], ab[0]))
        centre = 0.5 * (b + d)
        return _footprint(
            centre, dir_ab, s1, s2, "thesis", visible_xz=np.array([a, b, c]), hidden_xz=d
        )
    # Degenerate L (one face seen head-on): the front edge A–C and the depth behind it.
    ac = c - a
    s1 = float(np.linalg.norm(ac))
    if s1 < 1e-6:
        raise GeometryError("thesis footprint: the cloud has no horizontal extent")
    n = np.array([-ac[1], ac[0]]) / s1
    if n[1] < 0:
        n = -n  # away from the camera
    depth = float(np.max((g - a) @ n))
    centre = a + 0.5 * ac + 0.5 * depth * n
    return _footprint(
        centre,
        math.degrees(math.atan2(ac[1], ac[0])),
        s1,
        max(depth, 0.0),
        "thesis",
        visible_xz=np.array([a, b, c]),
        hidden_xz=None,
    )


def _trimmed_extents(u: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Per row of (K, N) `u`: the (k+1)-th smallest and largest values."""
    n = u.shape[-1]
    k = min(max(k, 0), (n - 1) // 2)
    part = np.partition(u, [k, n - 1 - k], axis=-1)
    return part[..., k], part[..., n - 1 - k]


def rect_footprint(
    ground_xz: np.ndarray,
    *,
    trim_fraction: float = 0.002,
    yaw_search_deg: float = 8.0,
    yaw_step_deg: float = 1.0,
) -> Footprint:
    """A robust minimum-area rectangle of the ground projection.

    cv2.minAreaRect gives the starting angle; the angle is then refined by minimising the area
    of the rectangle that leaves out the `trim_fraction` most extreme points on each side (stray
    points do not move it), searched at `yaw_step_deg`, then at a tenth of it.

    Args:
        ground_xz: (N, 2) projected points (level x, z), metres.
        trim_fraction: fraction of the points left outside each side (at least one point).
        yaw_search_deg: half-width of the angle search, degrees.
        yaw_step_deg: coarse step, degrees.
    """
    g = np.asarray(ground_xz, dtype=np.float64)
    (_, _), (_, _), ang = cv2.minAreaRect(g.astype(np.float32))
    k = max(1, int(trim_fraction * g.shape[0]))

    def extents(thetas_deg: np.ndarray) -> tuple[np.ndarray, ...]:
        t = np.radians(thetas_deg)
        c, s = np.cos(t), np.sin(t)
        u0, u1 = _trimmed_extents(np.stack([c, s], axis=1) @ g.T, k)
        v0, v1 = _trimmed_extents(np.stack([-s, c], axis=1) @ g.T, k)
        return (u1 - u0) * (v1 - v0), u0, u1, v0, v1

    best = float(ang)
    if yaw_search_deg > 0:
        coarse = best + np.arange(-yaw_search_deg, yaw_search_deg + 1e-9, yaw_step_deg)
        best = float(coarse[int(np.argmin(extents(coarse)[0]))])
        fine = best + np.arange(-yaw_step_deg, yaw_step_deg + 1e-9, yaw_step_deg / 10)
        best = float(fine[int(np.argmin(extents(fine)[0]))])
    _, u0a, u1a, v0a, v1a = extents(np.array([best]))
    u0, u1, v0, v1 = float(u0a[0]), float(u1a[0]), float(v0a[0]), float(v1a[0])
    t = math.radians(best)
    e1 = np.array([math.cos(t), math.sin(t)])
    e2 = np.array([-math.sin(t), math.cos(t)])
    centre = 0.5 * (u0 + u1) * e1 + 0.5 * (v0 + v1) * e2
    return _footprint(centre, best, u1 - u0, v1 - v0, "rect")


def estimate_box(
    points_level: np.ndarray,
    *,
    config: GeometryConfig | None = None,
    support_y_m: float | None = None,
    level: LevelFrame | None = None,
    bottom_unseen: bool = False,
) -> BoxEstimate:
    """Size, yaw, corners and distance of an object cloud's box (thesis §5.3 and beyond).

    Args:
        points_level: (N, 3) object points in the level frame (x right, y down, z forward,
            origin at the optical centre), metres.
        config: parameters.
        support_y_m: level-frame y of the floor or support plane the object stands on; a
            bottom within `snap_to_support_m` of it is put on it.
        level: the level frame, to also report camera- and base-frame corners.
        bottom_unseen: the cloud reaches the image's lower border, so its bottom is out of
            view: put it on the support plane whatever the gap.

    Returns:
        The box; `rect` and `thesis` hold both footprint estimates, `footprint` the reported one.

    Raises:
        GeometryError: too few points, non-finite points, or no horizontal extent.
    """
    cfg = config or GeometryConfig()
    p = np.asarray(points_level, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise GeometryError(f"points_level: expected (N, 3), got {p.shape}", reason="bad_points")
    p = p[np.all(np.isfinite(p), axis=1)]
    if p.shape[0] < cfg.min_points:
        raise GeometryError(
            f"{p.shape[0]} points, fewer than the {cfg.min_points} a box needs",
            reason="too_few_points",
        )
    if p.shape[0] > cfg.max_points:
        p = p[np.linspace(0, p.shape[0] - 1, cfg.max_points).astype(np.int64)]
    y = p[:, DOWN_AXIS]
    y_lo, y_hi = _trimmed_extents(y, max(1, int(cfg.trim_fraction * y.size)))
    y_top, y_bot = float(y_lo), float(y_hi)
    if support_y_m is not None and (bottom_unseen or y_bot >= support_y_m - cfg.snap_to_support_m):
        y_bot = float(support_y_m)
    height = y_bot - y_top
    if height <= 0.0:
        raise GeometryError("the cloud has no vertical extent", reason="degenerate_box")
    rect: Footprint | None = None
    thesis: Footprint | None = None
    try:
        rect = rect_footprint(
            p[:, GROUND_AXES],
            trim_fraction=cfg.trim_fraction,
            yaw_search_deg=cfg.yaw_search_deg,
            yaw_step_deg=cfg.yaw_step_deg,
        )
    except (cv2.error, ValueError) as exc:
        log.debug("event=rect_footprint_failed error=%s", exc)
    try:
        thesis = thesis_footprint(p, slice_thickness_m=cfg.slice_thickness_m)
    except GeometryError as exc:
        log.debug("event=thesis_footprint_failed error=%s", exc)
    fp = (rect or thesis) if cfg.estimator == "rect" else (thesis or rect)
    if fp is None:
        raise GeometryError("no footprint could be estimated", reason="degenerate_box")
    if fp.method == "thesis":
        y_top, y_bot = float(y.min()), float(y.max())
        height = y_bot - y_top
    corners = np.empty((8, 3))
    gx, gz = GROUND_AXES
    corners[:4, gx], corners[:4, gz], corners[:4, DOWN_AXIS] = (
        fp.corners_xz[:, 0],
        fp.corners_xz[:, 1],
        y_bot,
    )
    corners[4:, gx], corners[4:, gz], corners[4:, DOWN_AXIS] = (
        fp.corners_xz[:, 0],
        fp.corners_xz[:, 1],
        y_top,
    )
    centre = corners.mean(axis=0)
    dist = np.linalg.norm(corners, axis=1)
    ref = int(np.argmin(dist))
    est = BoxEstimate(
        size_lwh_m=np.array([fp.length_m, fp.width_m, height]),
        yaw_deg=fp.yaw_deg,
        center_level=centre,
        corners_level=corners,
        reference_corner=ref,
        distance_m=float(dist[ref]),
        uncertainty_m=float(kinect_sigma_z_m(float(dist[ref]))),
        footprint=fp,
        rect=rect,
        thesis=thesis,
        y_top_m=y_top,
        y_bottom_m=y_bot,
    )
    if level is not None:
        est.center_cam = level.to_camera(centre[None])[0]
        est.corners_cam = level.to_camera(corners)
        base = level.to_base(np.vstack([centre[None], corners]))
        if base is not None:
            est.center_base, est.corners_base = base[0], base[1:]
            t = math.radians(fp.yaw_deg)
            e_len = np.zeros(3)
            e_len[gx], e_len[gz] = math.cos(t), math.sin(t)
            est.base_yaw_deg = level.base_yaw_deg(e_len)
    return est
