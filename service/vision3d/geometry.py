"""Object information (thesis §5.3): size, yaw, corners and distance of an object cloud's box."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from .errors import GeometryError
from .footprint import Footprint, complete_from_known, extend_unseen, make_footprint
from .transforms import (
    DOWN_AXIS,
    GROUND_AXES,
    LevelFrame,
    kinect_sigma_z_m,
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
    max_points: int = Field(default=1200, ge=100, description="Points used (subsampled above).")
    coarse_step_deg: float = Field(
        default=4.5, gt=0, le=15, description="Rect heading search: coarse step over 0-90°."
    )
    closeness_m: float = Field(
        default=0.01, gt=0, description="Rect heading criterion: on-edge distance, metres."
    )
    search_points: int = Field(
        default=400, ge=50, description="Rect heading search: points used (subsampled above)."
    )
    face_band_sigmas: float = Field(
        default=3.0,
        ge=0,
        description="Visible-face band, in Kinect sigmas at the object's "
        "depth (0 = use the extremes, like the thesis).",
    )
    face_band_min_m: float = Field(default=0.015, ge=0, description="Smallest face band, m.")
    min_points: int = Field(default=20, ge=3, description="Fewest points for a box.")
    thin_width_m: float = Field(
        default=0.06,
        ge=0,
        description="A footprint thinner than this was seen from one face "
        "only: its depth is unobserved and the class prior is used.",
    )
    class_priors: dict[str, dict[str, float]] = Field(
        default_factory=lambda: {"cabinet": {"width_m": 0.40}, "door": {"width_m": 0.14}},
        description="Per-class prior 'width_m' (thesis §6.4 class trade-offs): the depth of an "
        "object seen from one face only (a cabinet or a door frame head-on), extended away "
        "from the camera behind the visible face.",
    )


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
        return make_footprint(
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
    return make_footprint(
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


def _closeness(g: np.ndarray, thetas_deg: np.ndarray, k: int, d0_m: float) -> np.ndarray:
    """L-shape closeness score of each heading (Zhang et al. 2017): Σ 1 / max(d, d0).

    d is each point's distance to the nearest edge of the (trimmed) bounding rectangle at that
    heading: points on the visible faces lie on the edges of the right rectangle only.
    """
    t = np.radians(thetas_deg)
    c, s = np.cos(t)[:, None], np.sin(t)[:, None]
    u = c * g[:, 0] + s * g[:, 1]
    v = -s * g[:, 0] + c * g[:, 1]
    u0, u1 = _trimmed_extents(u, k)
    v0, v1 = _trimmed_extents(v, k)
    du = np.minimum(np.abs(u - u0[:, None]), np.abs(u1[:, None] - u))
    dv = np.minimum(np.abs(v - v0[:, None]), np.abs(v1[:, None] - v))
    d = np.maximum(np.minimum(du, dv), d0_m)
    return np.sum(1.0 / d, axis=1)


def rect_footprint(
    ground_xz: np.ndarray,
    *,
    trim_fraction: float = 0.002,
    coarse_step_deg: float = 4.5,
    closeness_m: float = 0.01,
    search_points: int = 400,
    face_band_m: float = 0.0,
) -> Footprint:
    """A robust oriented rectangle of the ground projection (a minimum-area-rectangle variant).

    A plain minimum-area rectangle is ambiguous on an L (two visible faces, no top: the
    rectangle along the L's hypotenuse has the same area), so the heading maximises the
    L-shape closeness criterion over 0–90° (coarse, then two refinements; cv2.minAreaRect's
    angle is one of the candidates), and the extents leave out the `trim_fraction` most
    extreme points on each side.

    Args:
        ground_xz: (N, 2) projected points (level x, z), metres.
        trim_fraction: fraction of the points left outside each side (at least one point).
        coarse_step_deg: step of the coarse heading search, degrees.
        closeness_m: distance below which a point counts as on an edge, metres.
        search_points: points used by the heading search (evenly subsampled).
        face_band_m: noise band of the visible faces (≈ 3 sigma at the object's depth); > 0
            puts each camera-facing side at the median of its face instead of the extreme.
    """
    g = np.asarray(ground_xz, dtype=np.float64)
    g = g - g.mean(axis=0)
    (_, _), (_, _), ang = cv2.minAreaRect(g.astype(np.float32))
    k = max(1, int(trim_fraction * g.shape[0]))
    gs = g[np.linspace(0, g.shape[0] - 1, min(search_points, g.shape[0])).astype(np.int64)]
    ks = max(1, int(trim_fraction * gs.shape[0]))
    cand = np.concatenate([np.arange(0.0, 90.0, coarse_step_deg), [float(ang) % 90.0]])
    best = float(cand[int(np.argmax(_closeness(gs, cand, ks, closeness_m)))])
    for step in (coarse_step_deg / 6.0,):  # the least-squares refinement does the rest
        fine = best + np.arange(-6, 7) * step
        best = float(fine[int(np.argmax(_closeness(gs, fine, ks, closeness_m)))])
    best = _refine_orthogonal(g, best, k, max(2.0 * closeness_m, face_band_m))
    t = math.radians(best)
    e1 = np.array([math.cos(t), math.sin(t)])
    e2 = np.array([-math.sin(t), math.cos(t)])
    mean = np.asarray(ground_xz, dtype=np.float64).mean(axis=0)
    u, v = g @ e1, g @ e2
    u0, u1 = (float(x) for x in _trimmed_extents(u, k))
    v0, v1 = (float(x) for x in _trimmed_extents(v, k))
    if face_band_m > 0:
        # Sides facing the camera (at level (0, 0)) are visible faces: depth noise spreads their
        # points on both sides of the true face, so the extreme is biased toward the camera by
        # ~2-3 sigma while the median of the face's points is not.
        cam = -mean
        ext_u, ext_v = (u0, u1), (v0, v1)
        u0 = _face_side(u, u0, +1, float(cam @ e1) < u0, face_band_m, v, ext_v)
        u1 = _face_side(u, u1, -1, float(cam @ e1) > u1, face_band_m, v, ext_v)
        v0 = _face_side(v, v0, +1, float(cam @ e2) < v0, face_band_m, u, ext_u)
        v1 = _face_side(v, v1, -1, float(cam @ e2) > v1, face_band_m, u, ext_u)
    centre = 0.5 * (u0 + u1) * e1 + 0.5 * (v0 + v1) * e2 + mean
    return make_footprint(centre, best, u1 - u0, v1 - v0, "rect")


def _refine_orthogonal(g: np.ndarray, theta_deg: float, k: int, band_m: float) -> float:
    """Refine a heading by a least-squares fit of perpendicular lines to the edge points.

    Points within `band_m` of exactly one edge of the rectangle at `theta_deg` are fitted with
    a common pair of perpendicular directions (each edge with its own offset): the normal of the
    u-edges is the eigenvector of S_u − S_v with the smallest eigenvalue, S being the scatter
    of each edge's points about their own mean.
    """
    for _ in range(2):
        t = math.radians(theta_deg)
        e1 = np.array([math.cos(t), math.sin(t)])
        e2 = np.array([-math.sin(t), math.cos(t)])
        u, v = g @ e1, g @ e2
        u0, u1 = _trimmed_extents(u, k)
        v0, v1 = _trimmed_extents(v, k)
        near = [np.abs(u - u0) < band_m, np.abs(u - u1) < band_m,
                np.abs(v - v0) < band_m, np.abs(v - v1) < band_m]  # fmt: skip
        n_near = np.sum(near, axis=0)
        s_u = np.zeros((2, 2))
        s_v = np.zeros((2, 2))
        used = 0
        for i, m in enumerate(near):
            sel = g[m & (n_near == 1)]
            if sel.shape[0] < 10:
                continue
            d = sel - sel.mean(axis=0)
            if i < 2:
                s_u += d.T @ d
            else:
                s_v += d.T @ d
            used += sel.shape[0]
        if used < 20:
            return theta_deg
        _, vec = np.linalg.eigh(s_u - s_v)
        n = vec[:, 0]
        if n @ e1 < 0:
            n = -n
        new = math.degrees(math.atan2(n[1], n[0]))
        if abs(new - theta_deg) > 5.0:  # not a refinement: keep the search's answer
            return theta_deg
        theta_deg = new
    return theta_deg


def _face_side(
    s: np.ndarray,
    edge: float,
    inward: int,
    facing: bool,
    band_m: float,
    t: np.ndarray | None = None,
    t_extent: tuple[float, float] | None = None,
) -> float:
    """Position of a rectangle side: the median of its face's points when it is a visible face.

    Args:
        s: (N,) point coordinates along the side's axis, metres.
        edge: the trimmed extreme on that side, metres.
        inward: +1 when the inside of the rectangle is toward larger s, else -1.
        facing: the side faces the camera.
        band_m: half-width of the band searched for the face, metres (≈ 3 sigma of the noise).
        t: (N,) the coordinates along the side itself, metres; with `t_extent`, only the
            points of the middle 70% of the side count: near the corners the perpendicular
            face lies within the band too, and a side seen as two 5 cm desk legs and a thin
            top edge is no face (the median of the legs' points lies inside them).
        t_extent: (start, end) of the side along t, metres.

    Returns:
        The side's position; `edge` unchanged when it is not a face (e.g. the sparse far edge
        of a top face).
    """
    if not facing:
        return edge
    if t is not None and t_extent is not None:
        t0, t1 = t_extent
        mid = (t >= t0 + 0.15 * (t1 - t0)) & (t <= t1 - 0.15 * (t1 - t0))
        s = s[mid]
    d = (s - edge) * inward  # >= 0 inside
    near = d <= 2 * band_m
    behind = (d > 2 * band_m) & (d <= 4 * band_m)
    n_near = int(np.count_nonzero(near))
    # A face is a dense wall of points: far more than the same depth of top-face points behind.
    if n_near < 30 or n_near < 3 * int(np.count_nonzero(behind)):
        return edge
    m = float(np.median(s[near]))
    for _ in range(2):
        sel = np.abs(s - m) <= band_m
        if np.count_nonzero(sel) < 10:
            break
        m = float(np.median(s[sel]))
    # Never move a side outward, and never by more than the band.
    shift = (m - edge) * inward
    return edge + inward * min(max(shift, 0.0), 2 * band_m)


def _box_points(points_level: np.ndarray, cfg: GeometryConfig) -> tuple[np.ndarray, np.ndarray]:
    """The finite points (all of them, and at most `max_points` of them) of a box's cloud."""
    p = np.asarray(points_level, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise GeometryError(f"points_level: expected (N, 3), got {p.shape}", reason="bad_points")
    if p.shape[0] > 2 * cfg.max_points:  # cheap pre-subsample before the finiteness check
        p = p[:: p.shape[0] // cfg.max_points]
    p = p[np.all(np.isfinite(p), axis=1)]
    if p.shape[0] < cfg.min_points:
        raise GeometryError(
            f"{p.shape[0]} points, fewer than the {cfg.min_points} a box needs",
            reason="too_few_points",
        )
    p_all = p
    if p.shape[0] > cfg.max_points:
        p = p[np.linspace(0, p.shape[0] - 1, cfg.max_points).astype(np.int64)]
    return p, p_all


def _footprints(
    p: np.ndarray, p_all: np.ndarray, cfg: GeometryConfig
) -> tuple[Footprint | None, Footprint | None]:
    """The rectangle and the thesis footprints of a cloud, None where one fails."""
    rect: Footprint | None = None
    thesis: Footprint | None = None
    try:
        rect = rect_footprint(
            p[:, GROUND_AXES],
            trim_fraction=cfg.trim_fraction,
            coarse_step_deg=cfg.coarse_step_deg,
            closeness_m=cfg.closeness_m,
            search_points=cfg.search_points,
            face_band_m=max(
                cfg.face_band_min_m,
                cfg.face_band_sigmas
                * float(kinect_sigma_z_m(float(np.median(np.linalg.norm(p, axis=1))))),
            ),
        )
    except (cv2.error, ValueError) as exc:
        log.debug("event=rect_footprint_failed error=%s", exc)
    try:
        thesis = thesis_footprint(p_all, slice_thickness_m=cfg.slice_thickness_m)
    except GeometryError as exc:
        log.debug("event=thesis_footprint_failed error=%s", exc)
    return rect, thesis


def _add_frames(est: BoxEstimate, level: LevelFrame) -> None:
    """Fills `est`'s camera- and base-frame centre, corners and yaw from the level frame."""
    centre, corners, fp = est.center_level, est.corners_level, est.footprint
    gx, gz = GROUND_AXES
    est.center_cam = level.to_camera(centre[None])[0]
    est.corners_cam = level.to_camera(corners)
    base = level.to_base(np.vstack([centre[None], corners]))
    if base is not None:
        est.center_base, est.corners_base = base[0], base[1:]
        t = math.radians(fp.yaw_deg)
        e_len = np.zeros(3)
        e_len[gx], e_len[gz] = math.cos(t), math.sin(t)
        est.base_yaw_deg = level.base_yaw_deg(e_len)


def _completed(
    fp: Footprint,
    cfg: GeometryConfig,
    label: str | None,
    known_size_m: tuple[float, float, float] | None,
) -> Footprint:
    """The footprint with what the camera could not see: the instance's known size, else (seen
    from one face only) the class prior's depth."""
    if known_size_m is not None:
        return complete_from_known(fp, known_size_m, cfg.thin_width_m)
    prior = cfg.class_priors.get(label or "", {}).get("width_m")
    if prior is not None and fp.width_m < cfg.thin_width_m and prior > fp.width_m:
        return extend_unseen(fp, float(prior))
    return fp


def estimate_box(
    points_level: np.ndarray,
    *,
    config: GeometryConfig | None = None,
    support_y_m: float | None = None,
    level: LevelFrame | None = None,
    bottom_unseen: bool = False,
    label: str | None = None,
    known_size_m: tuple[float, float, float] | None = None,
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
        label: class name, for the class priors of unobserved dimensions.
        known_size_m: the instance's own (length, width, height), metres, when the model knows
            it (measured at enrolment): a footprint narrower than it had its far side unseen
            and is extended to it (see `complete_from_known`); it supersedes the class prior.

    Returns:
        The box; `rect` and `thesis` hold both footprint estimates, `footprint` the reported one.

    Raises:
        GeometryError: too few points, non-finite points, or no horizontal extent.
    """
    cfg = config or GeometryConfig()
    p, p_all = _box_points(points_level, cfg)
    y = p[:, DOWN_AXIS]
    y_lo, y_hi = _trimmed_extents(y, max(1, int(cfg.trim_fraction * y.size)))
    y_top, y_bot = float(y_lo), float(y_hi)
    if support_y_m is not None and (bottom_unseen or y_bot >= support_y_m - cfg.snap_to_support_m):
        y_bot = float(support_y_m)
    height = y_bot - y_top
    if height <= 0.0:
        raise GeometryError("the cloud has no vertical extent", reason="degenerate_box")
    rect, thesis = _footprints(p, p_all, cfg)
    fp = (rect or thesis) if cfg.estimator == "rect" else (thesis or rect)
    if fp is None:
        raise GeometryError("no footprint could be estimated", reason="degenerate_box")
    fp = _completed(fp, cfg, label, known_size_m)
    if fp.method.startswith("thesis"):
        y_top, y_bot = float(p_all[:, DOWN_AXIS].min()), float(p_all[:, DOWN_AXIS].max())
        height = y_bot - y_top
    corners = np.empty((8, 3))
    for rows, y_at in ((slice(0, 4), y_bot), (slice(4, 8), y_top)):  # bottom 4, then top 4
        corners[rows, list(GROUND_AXES)] = fp.corners_xz
        corners[rows, DOWN_AXIS] = y_at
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
        _add_frames(est, level)
    return est
