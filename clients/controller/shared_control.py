"""Shared control (thesis §2.2.1): VFH-style reactive command and the minimax user weight k."""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from .config import ChairConfig, SharedControlConfig
from .freepath import free_path_lengths
from .geometry import footprint_box, wrap_angle

log = logging.getLogger(__name__)

INV_PHI = (math.sqrt(5.0) - 1.0) / 2.0  # 1/phi ≈ 0.618


# --------------------------------------------------------------------------------------------
# Indicators (thesis §2.2.1)
# --------------------------------------------------------------------------------------------


def safety(dis_m: float, alpha_per_m: float) -> float:
    """Safety = 1 - exp(-alpha * dis).

    Args:
        dis_m: free distance along the chair's path before it would touch an obstacle, metres.
        alpha_per_m: alpha, 1/m.
    """
    return 1.0 - math.exp(-alpha_per_m * max(0.0, dis_m))


def comfort(omega_radps: float, omega0_radps: float, beta_s_per_rad: float) -> float:
    """Comfort = exp(-beta * |omega - omega0|): omega desired, omega0 current, rad/s."""
    return math.exp(-beta_s_per_rad * abs(omega_radps - omega0_radps))


def obedience(xi_rad: float, xi_user_rad: float, gamma_per_rad: float) -> float:
    """Obedience = exp(-gamma * |xi - xi*|): orientations of the final and the user's command."""
    return math.exp(-gamma_per_rad * abs(wrap_angle(xi_rad - xi_user_rad)))


def command_orientation(v_mps: float, omega_radps: float, horizon_s: float) -> float:
    """Orientation xi of a command (v, omega): atan2(omega * T, v), radians.

    The direction a joystick deflection points at, with turning scaled to the heading reached
    after `horizon_s` (straight ahead 0, full left +pi/2 at standstill, reversing about pi).
    """
    return math.atan2(omega_radps * horizon_s, v_mps)


# --------------------------------------------------------------------------------------------
# One-dimensional search
# --------------------------------------------------------------------------------------------


def golden_section_max(
    f: Callable[[float], float], a: float, b: float, tol: float = 1e-4, max_iter: int = 200
) -> tuple[float, float]:
    """Maximize a unimodal function on [a, b] by golden-section search.

    Each iteration shrinks the bracket by 1/phi and costs one evaluation.

    Args:
        f: the function.
        a: bracket start.
        b: bracket end (>= a).
        tol: stop when the bracket is narrower than this.
        max_iter: safety bound on iterations.

    Returns:
        (x, f(x)) of the best point evaluated.
    """
    if b < a:
        a, b = b, a
    c = b - INV_PHI * (b - a)
    d = a + INV_PHI * (b - a)
    fc, fd = f(c), f(d)
    it = 0
    while b - a > tol and it < max_iter:
        if fc >= fd:  # the maximum lies in [a, d]
            b, d, fd = d, c, fc
            c = b - INV_PHI * (b - a)
            fc = f(c)
        else:  # in [c, b]
            a, c, fc = c, d, fd
            d = a + INV_PHI * (b - a)
            fd = f(d)
        it += 1
    return (c, fc) if fc >= fd else (d, fd)


def rough_then_golden(
    f: Callable[[float], float],
    lo: float = 0.0,
    hi: float = 1.0,
    grid_points: int = 11,
    tol: float = 1e-3,
    grid_values: np.ndarray | None = None,
) -> tuple[float, float]:
    """Maximize f on [lo, hi]: a rough grid finds the bracket, golden section refines it.

    Ties on the grid go to the larger argument (for k: to the user).

    Args:
        f: the objective.
        lo: interval start.
        hi: interval end.
        grid_points: rough grid size (>= 3).
        tol: golden-section tolerance.
        grid_values: f on the grid when already known (vectorized callers).

    Returns:
        (x, f(x)), never worse than the best grid point.
    """
    xs = np.linspace(lo, hi, grid_points)
    ys = np.array([f(float(x)) for x in xs]) if grid_values is None else np.asarray(grid_values)
    best = float(np.max(ys))
    i = int(np.flatnonzero(ys >= best - 1e-12)[-1])
    a = float(xs[max(i - 1, 0)])
    b = float(xs[min(i + 1, grid_points - 1)])
    x, fx = golden_section_max(f, a, b, tol=tol)
    if fx > best + 1e-12:
        return x, fx
    return float(xs[i]), best


# --------------------------------------------------------------------------------------------
# Obstacle points
# --------------------------------------------------------------------------------------------


def points_from_depth(
    depth_m: np.ndarray,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    camera_to_base: np.ndarray,
    stride: int = 8,
) -> np.ndarray:
    """Depth image → base-frame points (every `stride`-th pixel), before any height filter.

    Args:
        depth_m: (H, W) depth along the optical axis, metres; 0 or NaN = no reading.
        fx: focal length x, pixels.
        fy: focal length y, pixels.
        cx: principal point x, pixels.
        cy: principal point y, pixels.
        camera_to_base: 4x4 transform, camera optical frame → base frame.
        stride: pixel step in both directions.

    Returns:
        (N, 3) points in the base frame, metres (z up, above the floor).
    """
    d = np.asarray(depth_m, dtype=np.float64)[::stride, ::stride]
    vv, uu = np.mgrid[0 : depth_m.shape[0] : stride, 0 : depth_m.shape[1] : stride]
    ok = np.isfinite(d) & (d > 0)
    z = d[ok]
    x = (uu[ok] - cx) / fx * z
    y = (vv[ok] - cy) / fy * z
    cam = np.stack([x, y, z], 1)
    return cam @ camera_to_base[:3, :3].T + camera_to_base[:3, 3]


def prepare_points(points: np.ndarray, chair: ChairConfig, cfg: SharedControlConfig) -> np.ndarray:
    """Obstacle points for the histogram: height band, range, outside the chair, thinned.

    Args:
        points: (N, 3) base-frame points (x, y, height above the floor), (N, 4) with a fourth
            column flagging points that only the chair's high part can hit (a desk top the
            knees go under), or (N, 2) floor points already known to be obstacles.
        chair: footprint.
        cfg: band, range and thinning cell.

    Returns:
        (M, 3) floor points (x, y, flag), nearest first; at most one per `voxel_m` cell and
        flag (the nearest), at most `max_points`.
    """
    p = np.asarray(points, dtype=np.float64)
    if p.size == 0:
        return np.zeros((0, 3))
    p = p.reshape(len(p), -1)
    p = p[np.all(np.isfinite(p), axis=1)]
    if p.shape[1] >= 3:
        p = p[(p[:, 2] > cfg.min_height_m) & (p[:, 2] < cfg.max_height_m)]
    flag = p[:, 3] if p.shape[1] >= 4 else np.zeros(p.shape[0])
    xy = p[:, :2]
    r = np.hypot(xy[:, 0], xy[:, 1])
    keep = r < cfg.range_m
    # Points inside the chair's own footprint are its own body or the user's feet, not
    # obstacles the chair could still avoid.
    x_min, x_max, hw = footprint_box(chair)
    x_max_p = np.where(flag > 0, x_max - chair.knee_depth_m, x_max)
    inside = (xy[:, 0] > x_min) & (xy[:, 0] < x_max_p) & (np.abs(xy[:, 1]) < hw)
    keep &= ~inside
    xy, r, flag = xy[keep], r[keep], flag[keep]
    if xy.shape[0] == 0:
        return np.zeros((0, 3))
    order = np.argsort(r, kind="stable")
    xy, flag = xy[order], flag[order]
    cells = np.floor(xy / cfg.voxel_m).astype(np.int64)
    key = ((cells[:, 0] + (1 << 20)) * (1 << 21) + (cells[:, 1] + (1 << 20))) * 2 + (flag > 0)
    _, first = np.unique(key, return_index=True)
    first = np.sort(first)[: cfg.max_points]  # nearest first
    return np.concatenate([xy[first], (flag[first] > 0)[:, None].astype(np.float64)], axis=1)


# --------------------------------------------------------------------------------------------
# Reactive command: VFH-style polar histogram of free path length
# --------------------------------------------------------------------------------------------


@dataclass
class VfhResult:
    """The reactive command and the histogram it came from.

    Attributes:
        omega_mach: reactive turn rate, rad/s.
        goal_rad: goal direction (from the reference command), radians, base frame.
        chosen_rad: direction of the chosen sector, radians.
        directions_rad: (S,) sector directions, radians.
        free_m: (S,) free path length toward each sector, metres.
        free_mask: (S,) sectors counted as free.
    """

    omega_mach: float
    goal_rad: float
    chosen_rad: float
    directions_rad: np.ndarray = field(default_factory=lambda: np.zeros(0))
    free_m: np.ndarray = field(default_factory=lambda: np.zeros(0))
    free_mask: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Inclusive (start, end) index runs of True."""
    runs: list[tuple[int, int]] = []
    start = -1
    for i, m in enumerate(mask):
        if m and start < 0:
            start = i
        elif not m and start >= 0:
            runs.append((start, i - 1))
            start = -1
    if start >= 0:
        runs.append((start, len(mask) - 1))
    return runs


def reactive_command(
    points_xy: np.ndarray,
    v_ref: float,
    omega_ref: float,
    chair: ChairConfig,
    cfg: SharedControlConfig,
    max_omega: float,
) -> VfhResult:
    """The reactive (machine) turn rate omega_mach: the free valley nearest the goal.

    The polar histogram holds, for each sector direction θ, the free length of the path that
    turns the chair to θ within the heading horizon T (ω = θ / T) at the reference speed, then
    goes straight; outside the sensor's view it is capped at unseen_free_m.
    Sectors whose path is clear at least `free_distance_m` (or 95 % of the best sector, in a
    cluttered place) are free; runs of free sectors are valleys. The goal direction is the
    reference command's (θ* = ω_ref T); the chosen direction is the one nearest the goal inside
    a valley, kept `valley_margin_sectors` from its edges (the centre of a narrow valley).

    Args:
        points_xy: (N, 2) obstacle points in the base frame (see prepare_points).
        v_ref: reference forward speed (the user's or the plan's), m/s.
        omega_ref: reference turn rate, rad/s.
        chair: footprint.
        cfg: histogram parameters.
        max_omega: turn-rate limit, rad/s.

    Returns:
        The reactive command and its histogram. When not moving forward, omega_mach = omega_ref
        (the sensor looks ahead only).
    """
    T = cfg.heading_horizon_s
    # Headings beyond max_omega * T cannot be reached within the horizon.
    win = min(math.radians(cfg.window_deg), max_omega * T)
    goal = float(np.clip(omega_ref * T, -win, win))
    if v_ref <= 0.0 or points_xy.shape[0] == 0:
        return VfhResult(omega_ref, goal, goal)
    step = math.radians(cfg.sector_deg)
    n_half = round(win / step)
    dirs = np.arange(-n_half, n_half + 1) * step
    v_geo = max(v_ref, cfg.min_geometry_speed_mps)
    cmds = np.stack([np.full_like(dirs, v_geo), dirs / T], 1)
    free = free_path_lengths(points_xy, cmds, chair, cfg)
    if cfg.view_half_angle_deg is not None:
        # Where the camera does not look now, no point is no evidence of free space: a valley
        # there is trusted only a little way (else VFH steers into walls it never saw).
        unseen = np.abs(dirs) > math.radians(cfg.view_half_angle_deg)
        free = np.where(unseen, np.minimum(free, cfg.unseen_free_m), free)
    best = float(np.max(free))
    if best <= cfg.path_step_m:
        # Boxed in: nothing is free; turn toward the least bad direction.
        j = int(np.argmax(free))
        chosen = float(dirs[j])
        mask = np.zeros_like(dirs, dtype=bool)
    else:
        thr = min(cfg.free_distance_m, 0.95 * best)
        mask = free >= thr - 1e-9
        margin = cfg.valley_margin_sectors
        j_goal = goal / step + n_half  # fractional index of the goal
        best_cand, best_err = 0.0, math.inf
        for a, b in _runs(mask):
            if b - a >= 2 * margin:
                jj = float(np.clip(j_goal, a + margin, b - margin))
            else:
                jj = (a + b) / 2.0
            cand = (jj - n_half) * step
            err = abs(cand - goal)
            if err < best_err - 1e-12:
                best_cand, best_err = cand, err
        chosen = best_cand
    omega_mach = float(np.clip(chosen / T, -max_omega, max_omega))
    return VfhResult(omega_mach, goal, chosen, dirs, free, mask)


# --------------------------------------------------------------------------------------------
# Weight optimization
# --------------------------------------------------------------------------------------------


@dataclass
class SharedResult:
    """The shared command and why.

    Attributes:
        v_mps: final forward speed (= the reference speed), m/s.
        omega_radps: final turn rate, k * omega_ref + (1 - k) * omega_mach, rad/s.
        k: user weight in [0, 1].
        safety: safety indicator at k.
        comfort: comfort indicator at k.
        obedience: obedience indicator at k.
        dis_m: free path length of the final command, metres.
        omega_mach: the reactive command, rad/s.
        vfh: the histogram.
    """

    v_mps: float
    omega_radps: float
    k: float
    safety: float
    comfort: float
    obedience: float
    dis_m: float
    omega_mach: float
    vfh: VfhResult | None = None


def indicators(
    k: float,
    v_ref: float,
    omega_ref: float,
    omega_mach: float,
    omega0: float,
    dis_m: float,
    cfg: SharedControlConfig,
) -> tuple[float, float, float]:
    """(safety, comfort, obedience) of the blend with weight k whose path is free for dis_m."""
    omega = k * omega_ref + (1.0 - k) * omega_mach
    T = cfg.heading_horizon_s
    xi = command_orientation(v_ref, omega, T)
    xi_user = command_orientation(v_ref, omega_ref, T)
    return (
        safety(dis_m, cfg.alpha_per_m),
        comfort(omega, omega0, cfg.beta_s_per_rad),
        obedience(xi, xi_user, cfg.gamma_per_rad),
    )


def blend(
    points_xy: np.ndarray,
    v_ref: float,
    omega_ref: float,
    omega0: float,
    chair: ChairConfig,
    cfg: SharedControlConfig,
    max_omega: float,
) -> SharedResult:
    """Shared control: max over k in [0, 1] of min(safety, comfort, obedience).

    v = v_ref; omega = k * omega_ref + (1 - k) * omega_mach. k is found by a rough grid search
    then golden-section search inside the best bracket (thesis §2.2.1). The free path dis(k)
    is computed for all k of a fine grid at once and interpolated in between.

    Args:
        points_xy: (N, 2) prepared obstacle points, base frame.
        v_ref: the user's (or the plan's) forward speed, m/s.
        omega_ref: the user's (or the plan's) turn rate, rad/s.
        omega0: the chair's current turn rate, rad/s.
        chair: footprint.
        cfg: indicator constants and histogram parameters.
        max_omega: turn-rate limit, rad/s.

    Returns:
        The shared command with its indicators.
    """
    vfh = reactive_command(points_xy, v_ref, omega_ref, chair, cfg, max_omega)
    om = vfh.omega_mach

    def dis_of(ks: np.ndarray) -> np.ndarray:
        omegas = ks * omega_ref + (1.0 - ks) * om
        cmds = np.stack([np.full_like(omegas, v_ref), omegas], 1)
        return free_path_lengths(points_xy, cmds, chair, cfg)

    if abs(om - omega_ref) < 1e-9:
        # The reactive command agrees with the user: k does not change the command.
        d = float(dis_of(np.array([1.0]))[0])
        s, c, o = indicators(1.0, v_ref, omega_ref, om, omega0, d, cfg)
        return SharedResult(v_ref, omega_ref, 1.0, s, c, o, d, om, vfh)
    # dis(k) in one vectorized call on a fine grid that contains the rough grid; the golden
    # section reads it by linear interpolation (a 1/(fine-1) step in k moves omega by at most
    # that fraction of |omega_ref - omega_mach|).
    n_fine = (cfg.grid_points - 1) * cfg.dis_subdivisions + 1
    fine = np.linspace(0.0, 1.0, n_fine)
    dis_fine = dis_of(fine)

    def objective(k: float) -> float:
        d = float(np.interp(k, fine, dis_fine))
        return min(indicators(k, v_ref, omega_ref, om, omega0, d, cfg))

    grid_vals = np.array([objective(float(k)) for k in fine[:: cfg.dis_subdivisions]])
    k, _ = rough_then_golden(objective, 0.0, 1.0, cfg.grid_points, cfg.golden_tol, grid_vals)
    k = float(np.clip(k, 0.0, 1.0))
    d = float(dis_of(np.array([k]))[0])
    s, c, o = indicators(k, v_ref, omega_ref, om, omega0, d, cfg)
    # Interpolation can put k just across a jump of dis (where an arc starts to clip an
    # obstacle): keep it only if, evaluated exactly, it beats every sampled k.
    exact = np.array(
        [
            min(indicators(float(kk), v_ref, omega_ref, om, omega0, float(dd), cfg))
            for kk, dd in zip(fine, dis_fine, strict=True)
        ]
    )
    j = int(np.flatnonzero(exact >= exact.max() - 1e-12)[-1])
    if exact[j] > min(s, c, o) + 1e-12:
        k, d = float(fine[j]), float(dis_fine[j])
        s, c, o = indicators(k, v_ref, omega_ref, om, omega0, d, cfg)
    omega = k * omega_ref + (1.0 - k) * om
    return SharedResult(v_ref, omega, k, s, c, o, d, om, vfh)


class SharedController:
    """Shared control with fixed chair geometry: `step` blends one reference command.

    Args:
        chair: footprint.
        cfg: indicator constants and histogram parameters.
        max_omega: turn-rate limit, rad/s.
    """

    def __init__(self, chair: ChairConfig, cfg: SharedControlConfig, max_omega: float) -> None:
        self.chair = chair
        self.cfg = cfg
        self.max_omega = max_omega

    def step(
        self,
        points: np.ndarray,
        v_ref: float,
        omega_ref: float,
        omega0: float,
        cfg: SharedControlConfig | None = None,
    ) -> SharedResult:
        """Blend a reference command with the reactive one.

        Args:
            points: (N, 3) or (N, 2) obstacle points, base frame, metres (raw: filtered here).
            v_ref: reference forward speed, m/s.
            omega_ref: reference turn rate, rad/s.
            omega0: current turn rate, rad/s.
            cfg: a different parameter profile for this step (e.g. while a behaviour drives).

        Returns:
            The shared command.
        """
        c = cfg or self.cfg
        pts = prepare_points(points, self.chair, c)
        return blend(pts, v_ref, omega_ref, omega0, self.chair, c, self.max_omega)
