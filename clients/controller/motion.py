"""Motion control laws of the target behaviours: drive to a pose, follow a straight lane."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .config import BehaviourConfig
from .geometry import Pose2, wrap_angle
from .safety import scale_to_limits


def pose_control(
    pose: Pose2, goal: Pose2, cfg: BehaviourConfig, v_max: float, omega_max: float
) -> tuple[float, float, float]:
    """Drive to a pose: the polar-coordinate Lyapunov law (Aicardi et al. 1995; Siegwart §3.6).

    rho = distance to the goal, alpha = bearing of the goal from the heading, beta = goal
    heading minus the direction of the goal; v = k_rho rho, omega = k_alpha alpha + k_beta beta,
    then both scaled by one factor to the limits (the path's shape is kept). A wheelchair goes
    forward only: with the goal behind (|alpha| > 90°) it turns on the spot first.

    Args:
        pose: the chair's (axle) pose.
        goal: the goal pose.
        cfg: gains.
        v_max: speed limit, m/s.
        omega_max: turn-rate limit, rad/s.

    Returns:
        (v, omega, rho): the command (m/s, rad/s) and the distance left (m).
    """
    dx, dy = goal.x - pose.x, goal.y - pose.y
    rho = math.hypot(dx, dy)
    to_goal = math.atan2(dy, dx)
    alpha = wrap_angle(to_goal - pose.yaw)
    beta = wrap_angle(goal.yaw - to_goal)
    if abs(alpha) > math.pi / 2:
        return 0.0, float(np.clip(cfg.k_alpha * alpha, -omega_max, omega_max)), rho
    v = cfg.k_rho * rho
    omega = cfg.k_alpha * alpha + cfg.k_beta * beta
    v, omega = scale_to_limits(v, omega, v_max, omega_max)
    return v, omega, rho


@dataclass
class LaneState:
    """Where the chair is relative to a lane (a straight line with a heading).

    Attributes:
        along_m: position of the axle along the lane from its origin, metres.
        lateral_m: offset of the axle to the lane's left, metres.
        heading_rad: heading error, radians.
    """

    along_m: float
    lateral_m: float
    heading_rad: float


def lane_state(pose: Pose2, origin: Pose2) -> LaneState:
    """The chair's (axle) position and heading in a lane's frame."""
    loc = origin.to_local(np.array([[pose.x, pose.y]]))[0]
    return LaneState(float(loc[0]), float(loc[1]), wrap_angle(pose.yaw - origin.yaw))


def lane_control(st: LaneState, v: float, cfg: BehaviourConfig, omega_max: float) -> float:
    """Turn rate that keeps the chair on a lane while it drives at v (either direction).

    omega = -v (k_heading θ + k_lateral e sinc θ): with V = k_lateral e²/2 + θ²/2,
    dV/ds = -k_heading θ², so both errors decay with the distance driven (critically damped
    for k_lateral = k_heading² / 4), whatever the speed.

    Args:
        st: lane errors.
        v: forward speed, m/s.
        cfg: gains.
        omega_max: turn-rate limit, rad/s.

    Returns:
        omega, rad/s.
    """
    th = st.heading_rad
    sinc = 1.0 if abs(th) < 1e-6 else math.sin(th) / th
    e = float(np.clip(st.lateral_m, -0.3, 0.3))
    # The last term turns the heading at (nearly) a standstill, where the distance-based terms
    # vanish; it fades out by 0.1 m/s so as not to overdamp the lateral convergence.
    still = max(0.0, 1.0 - abs(v) / 0.1)
    omega = -abs(v) * (cfg.k_heading * th) - v * cfg.k_lateral * e * sinc - cfg.k_turn * still * th
    return float(np.clip(omega, -omega_max, omega_max))


def lane_speed(remaining_m: float, cfg: BehaviourConfig, v_max: float) -> float:
    """Forward speed that slows to a stop at the end of a lane, m/s."""
    if remaining_m <= 0.0:
        return 0.0
    v = min(v_max, cfg.final_speed_mps + 0.8 * max(0.0, remaining_m - cfg.slow_zone_m))
    return min(v, 0.8 * remaining_m + 0.02)
