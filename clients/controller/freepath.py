"""Free path length along a command's arc: the thesis's `dis`, exact for a rectangular chair."""

from __future__ import annotations

import math

import numpy as np

from .config import ChairConfig, SharedControlConfig
from .geometry import footprint_box


def _pseudo_angle(c: np.ndarray, sn: np.ndarray) -> np.ndarray:
    """A monotonic stand-in for atan2(sn, c) mod 2pi, in [0, 4)."""
    ac, asn = np.abs(c), np.abs(sn)
    t = asn / np.maximum(ac + asn, 1e-300)
    return np.where(
        sn >= 0,
        np.where(c >= 0, t, 2.0 - t),
        np.where(c < 0, 2.0 + t, 4.0 - t),
    )


_QUAD_C = np.array([1.0, -1.0, -1.0, 1.0])
_QUAD_S = np.array([1.0, 1.0, -1.0, -1.0])


def _pseudo_to_angle(pa: np.ndarray) -> np.ndarray:
    """Inverse of _pseudo_angle: the angle in [0, 2pi) (inf stays inf)."""
    fin = np.isfinite(pa)
    p = np.where(fin, pa, 0.0)
    q = np.minimum(p.astype(np.int64), 3)
    r = p - q
    t = np.where(q % 2 == 0, r, 1.0 - r)  # |s| / (|c| + |s|)
    ang = np.mod(np.arctan2(_QUAD_S[q] * t, _QUAD_C[q] * (1.0 - t)), 2.0 * math.pi)
    return np.where(fin, ang, np.inf)


def _footprint_bounds(
    bx: np.ndarray,
    by: np.ndarray,
    flags: np.ndarray | None,
    chair: ChairConfig,
    lat: float,
    lon: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The footprint each point is tested against: (rear x, front x, half width).

    Flagged points meet the footprint only behind knee_depth_m; a point already within the
    inflated footprint is tested against the bare one.
    """
    x0, x1s, hw = footprint_box(chair)
    if flags is not None:
        f2 = flags if flags.ndim == 2 else flags[None]
        x1 = np.where(f2 > 0, x1s - chair.knee_depth_m, x1s)
    else:
        x1 = np.full(bx.shape, x1s)
    near = (bx > x0 - lon) & (bx < x1 + lon) & (np.abs(by) < hw + lat)
    lo_x = np.where(near, x0, x0 - lon)
    hi_x = np.where(near, x1, x1 + lon)
    half = np.where(near, hw, hw + lat)
    return lo_x, hi_x, half


def _first_crossing_angle(
    px: np.ndarray,
    qy: np.ndarray,
    rho2: np.ndarray,
    rx0: np.ndarray,
    rx1: np.ndarray,
    yb0: np.ndarray,
    yb1: np.ndarray,
) -> np.ndarray:
    """Angle a point at (px, qy) about the arc's centre turns before it meets the rectangle.

    The rectangle is [rx0, rx1] x [yb0, yb1] in the centre's frame; inf where it never does.
    """
    ex = np.stack(np.broadcast_arrays(rx1, rx0)).astype(np.float64)  # front, rear
    ey = np.stack(np.broadcast_arrays(yb0, yb1)).astype(np.float64)  # outer, inner
    dvx = rho2[None] - ex * ex
    dhy = rho2[None] - ey * ey
    rvx = np.sqrt(np.maximum(dvx, 0.0))
    rhy = np.sqrt(np.maximum(dhy, 0.0))
    sign = np.array([-1.0, 1.0])[:, None, None]
    cx = np.concatenate([ex, sign * rhy])
    cy = np.concatenate([sign * rvx, ey])
    valid = np.concatenate(
        [
            (dvx >= 0) & (cy[:2] >= yb0[None]) & (cy[:2] <= yb1[None]),
            (dhy >= 0) & (cx[2:] >= rx0[None]) & (cx[2:] <= rx1[None]),
        ]
    )
    # Counter-clockwise angle from each crossing to the point, ranked by a pseudo-angle.
    dot = cx * px[None] + cy * qy[None]
    crs = cx * qy[None] - cy * px[None]
    pa = np.where(valid, _pseudo_angle(dot, crs), np.inf).min(axis=0)
    return _pseudo_to_angle(pa)


def _arc_contacts(
    pts: np.ndarray,
    flags: np.ndarray | None,
    cmds: np.ndarray,
    chair: ChairConfig,
    cfg: SharedControlConfig,
    lat: float,
    lon: float,
) -> np.ndarray:
    """Generalized length at which each constant command first meets a point (inf: never).

    Args:
        pts: (N, 2) points shared by all commands, or (M, N, 2) one set per command.
        flags: (N,) or (M, N) high-part-only flags, or None.
        cmds: (M, 2) (v, omega).
        chair: footprint.
        cfg: rotation radius.
        lat: lateral margin, metres.
        lon: front / rear margin, metres.

    Returns:
        (M,) contact lengths (0 for a point already inside).
    """
    p3 = pts if pts.ndim == 3 else pts[None]
    bx, by = p3[..., 0], p3[..., 1]
    lo_x, hi_x, half = _footprint_bounds(bx, by, flags, chair, lat, lon)

    v, w = cmds[:, 0], cmds[:, 1]
    n = np.hypot(v, w * cfg.rotation_radius_m)
    moving = n > 1e-9
    vh = np.where(moving, v / np.maximum(n, 1e-12), 0.0)[:, None]
    wh = np.where(moving, w / np.maximum(n, 1e-12), 0.0)[:, None]
    # Mirror every command into "forward (or still), turning left": reversing mirrors x (and
    # flips the sense of turning), turning right mirrors y. The footprint mirrors with it.
    sx = np.where(vh < 0, -1.0, 1.0)
    wl = wh * sx
    sy = np.where(wl < 0, -1.0, 1.0)
    px = bx * sx
    py = by * sy
    rx0 = np.where(sx > 0, lo_x, -hi_x)
    rx1 = np.where(sx > 0, hi_x, -lo_x)
    a_v, a_w = np.abs(vh), np.abs(wl)

    inside = (px >= rx0) & (px <= rx1) & (np.abs(py) <= half)
    straight = a_w < 1e-4
    # Straight: a point ahead within the half-width is met after px - front.
    s_straight = np.where(
        (np.abs(py) <= half) & (px >= rx1), (px - rx1) / np.maximum(a_v, 1e-12), np.inf
    )
    # Arc: centre at (0, R); in its frame a point at angle psi0 moves to psi0 - phi.
    R = np.where(straight, 0.0, a_v / np.maximum(a_w, 1e-12))
    qy = py - R
    rho2 = px * px + qy * qy
    yb0, yb1 = -half - R, half - R
    shape = inside.shape
    # Seen from the chair, a point circles clockwise about the centre, so it can only enter the
    # rectangle through the front edge below the centre, the rear edge above it, the outer
    # (lower) edge left of the centre and the inner (upper) edge right of it: one candidate
    # crossing per edge.
    best = _first_crossing_angle(px, qy, rho2, rx0, rx1, yb0, yb1).reshape(shape)
    s_arc = best / np.maximum(a_w, 1e-12)
    contact = np.where(straight, s_straight, s_arc)
    contact = np.where(inside, 0.0, contact)
    return np.where(moving, np.min(contact, axis=1), np.inf)


def free_path_lengths(
    points_xy: np.ndarray,
    commands: np.ndarray,
    chair: ChairConfig,
    cfg: SharedControlConfig,
    lateral_margin_m: float | None = None,
    front_margin_m: float | None = None,
    horizon_s: float | None = None,
) -> np.ndarray:
    """How far each command's path is free: the thesis's `dis`, for many commands at once.

    A command (v, omega) is followed for the heading horizon T (it turns the chair by omega T,
    as its orientation xi says), then straight on at v: a joystick held toward a direction
    means "go that way", not "circle forever". Lengths are generalized,
    ds = sqrt(dx² + (r dθ)²) (r = rotation_radius_m), so that turning on the spot has a
    length too. The first contact of the chair's rectangular footprint (inflated by the
    margins) with each point is exact: in the frame of an arc's centre a point circles at a
    fixed radius, and it first touches the rectangle where that circle crosses one of its
    edges. Points already inside the inflated footprint at the start are tested against the
    bare footprint, so that passing a door jamb at 3 cm is not a collision.

    Args:
        points_xy: (N, 2) obstacle points, base frame, metres, or (N, 3) with a flag column
            (prepare_points): flagged points only meet the footprint behind knee_depth_m.
        commands: (M, 2) rows of (v_mps, omega_radps).
        chair: footprint.
        cfg: path length, heading horizon and margins.
        lateral_margin_m: overrides cfg.lateral_margin_m.
        front_margin_m: overrides cfg.front_margin_m.
        horizon_s: overrides cfg.heading_horizon_s (inf: the arc only).

    Returns:
        (M,) free length, metres, in [0, path_length_m] (path_length_m = nothing in the way).
    """
    cmds = np.asarray(commands, dtype=np.float64).reshape(-1, 2)
    s_max = cfg.path_length_m
    out = np.full(cmds.shape[0], s_max)
    raw = np.asarray(points_xy, dtype=np.float64)
    if raw.size == 0 or cmds.shape[0] == 0:
        return out
    raw = raw.reshape(raw.shape[0], -1)
    pts = raw[:, :2]
    flags = raw[:, 2] if raw.shape[1] > 2 else None
    lat = cfg.lateral_margin_m if lateral_margin_m is None else lateral_margin_m
    lon = cfg.front_margin_m if front_margin_m is None else front_margin_m
    T = cfg.heading_horizon_s if horizon_s is None else horizon_s
    first = _arc_contacts(pts, flags, cmds, chair, cfg, lat, lon)
    v, w = cmds[:, 0], cmds[:, 1]
    n = np.hypot(v, w * cfg.rotation_radius_m)
    l1 = n * T if math.isfinite(T) else np.full_like(n, math.inf)  # the turning part
    free = np.minimum(first, l1)
    go_on = (first > l1) & (l1 < s_max) & (np.abs(v) > 1e-9)
    if np.any(go_on):
        # Then straight on from where the turn ends.
        idx = np.flatnonzero(go_on)
        th = w[idx] * T
        safe_w = np.where(np.abs(w[idx]) < 1e-9, 1.0, w[idx])
        ex = np.where(np.abs(w[idx]) < 1e-9, v[idx] * T, v[idx] / safe_w * np.sin(th))
        ey = np.where(np.abs(w[idx]) < 1e-9, 0.0, v[idx] / safe_w * (1.0 - np.cos(th)))
        c, sn = np.cos(th)[:, None], np.sin(th)[:, None]
        dx = pts[None, :, 0] - ex[:, None]
        dy = pts[None, :, 1] - ey[:, None]
        local = np.stack([c * dx + sn * dy, -sn * dx + c * dy], axis=-1)  # (K, N, 2)
        fl = None if flags is None else np.broadcast_to(flags, local.shape[:2])
        straight = np.stack([v[idx], np.zeros(idx.size)], 1)
        second = _arc_contacts(local, fl, straight, chair, cfg, lat, lon)
        free[idx] = l1[idx] + second
    free = np.where(np.isfinite(free), free, s_max)
    return np.where(n > 1e-9, np.clip(free, 0.0, s_max), s_max)
