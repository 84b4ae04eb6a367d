"""Safety layer: stale or non-finite inputs stop the chair; speed, acceleration and path limits."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from wheelchair_perception.schemas.control import Odometry

from .config import ChairConfig, ControllerConfig, SharedControlConfig
from .freepath import free_path_lengths
from .geometry import wrap_angle

log = logging.getLogger(__name__)


def all_finite(*values: float) -> bool:
    """True when every value is a finite number."""
    try:
        return all(math.isfinite(float(v)) for v in values)
    except (TypeError, ValueError):
        return False


@dataclass(frozen=True)
class Arrival:
    """When an input arrived, on the receiver's monotonic clock, and how old it was then.

    Freshness is judged on the receiver's clock: the time since arrival plus the age the
    message already had when it came (its stamp against the receiver's wall clock). So a
    sender's clock that jumps, or one outlier stamp, never makes later messages look old.

    Attributes:
        recv_s: receiver's monotonic clock at arrival, seconds.
        age_s: the message's age when it arrived (receiver's wall clock minus its stamp), s.
    """

    recv_s: float
    age_s: float = 0.0


def input_age_s(now_s: float, arrival: Arrival | None) -> float:
    """Age of an input now, seconds (inf when never received)."""
    if arrival is None:
        return math.inf
    return now_s - arrival.recv_s + arrival.age_s


def is_stale(now_s: float, arrival: Arrival | None, timeout_s: float, future_s: float) -> bool:
    """An input is stale when never seen, older than the timeout, or too far in the future."""
    age = input_age_s(now_s, arrival)
    return not (-future_s <= age <= timeout_s)


@dataclass(frozen=True)
class OdomVerdict:
    """What the odometry gate decided: accepted or not, why, and whether the frame reset."""

    ok: bool
    why: str = ""
    reset: bool = False


class OdometryGate:
    """Refuses absurd odometry: values out of bounds, and jumps no chair can make.

    Finite but absurd poses (1e308 m) would carry remembered obstacles out of the chair's
    frame in the transform, so they must never be accepted. A jump is judged against the last
    accepted pose and the time between arrivals; ``reset_after`` consecutive messages that
    agree with each other but not with it are taken as a re-zeroed odometry (the verdict says
    ``reset``: the caller drops what it kept in the old frame).

    Args:
        cfg: the controller configuration (odom_* fields).
    """

    def __init__(self, cfg: ControllerConfig) -> None:
        self.cfg = cfg
        self.last: tuple[float, float, float, float] | None = None  # x, y, yaw, recv_s
        self._candidate: tuple[float, float, float, float] | None = None
        self._agreeing = 0

    def bounds_problem(self, odom: Odometry) -> str | None:
        """Why a message's values are out of bounds, or None."""
        c = self.cfg
        if not all_finite(odom.x_m, odom.y_m, odom.yaw_rad, odom.v_mps, odom.omega_radps):
            return "non-finite"
        if max(abs(odom.x_m), abs(odom.y_m)) > c.odom_max_abs_m:
            return f"position ({odom.x_m:.3g}, {odom.y_m:.3g}) m beyond ±{c.odom_max_abs_m:g} m"
        if abs(odom.yaw_rad) > 1e6:
            return f"yaw {odom.yaw_rad:.3g} rad out of range"
        if abs(odom.v_mps) > c.odom_max_speed_mps:
            return f"speed {odom.v_mps:.3g} m/s beyond {c.odom_max_speed_mps:g} m/s"
        if abs(odom.omega_radps) > c.odom_max_omega_radps:
            return f"turn rate {odom.omega_radps:.3g} rad/s beyond {c.odom_max_omega_radps:g}"
        return None

    def _jump(self, ref: tuple[float, float, float, float], p: tuple[float, ...]) -> str | None:
        c = self.cfg
        dt = max(0.0, p[3] - ref[3])
        d = math.hypot(p[0] - ref[0], p[1] - ref[1])
        d_max = c.odom_max_speed_mps * dt + c.odom_jump_margin_m
        if d > d_max:
            return f"jumped {d:.3g} m in {dt:.3f} s (at most {d_max:.3g} m)"
        a = abs(wrap_angle(p[2] - ref[2]))
        a_max = c.odom_max_omega_radps * dt + c.odom_jump_margin_m
        if a > a_max:
            return f"turned {a:.3g} rad in {dt:.3f} s (at most {a_max:.3g} rad)"
        return None

    def check(self, odom: Odometry, recv_s: float) -> OdomVerdict:
        """Whether to accept a message that arrived at ``recv_s`` (receiver's monotonic s)."""
        bad = self.bounds_problem(odom)
        if bad is not None:
            return OdomVerdict(False, bad)
        p = (odom.x_m, odom.y_m, odom.yaw_rad, recv_s)
        if self.last is None:
            self.last = p
            return OdomVerdict(True)
        jump = self._jump(self.last, p)
        if jump is None:
            self.last, self._candidate, self._agreeing = p, None, 0
            return OdomVerdict(True)
        if self._candidate is not None and self._jump(self._candidate, p) is None:
            self._agreeing += 1
        else:
            self._agreeing = 1
        self._candidate = p
        if self._agreeing >= self.cfg.odom_reset_after:
            log.warning("event=odometry_reset after=%d messages %s", self._agreeing, jump)
            self.last, self._candidate, self._agreeing = p, None, 0
            return OdomVerdict(True, jump, reset=True)
        return OdomVerdict(False, jump)


def clamp_command(v: float, omega: float, cfg: ControllerConfig) -> tuple[float, float]:
    """Clip (v, omega) to the speed limits (forward, reverse, turn rate)."""
    v = min(max(v, -cfg.max_reverse_mps), cfg.max_speed_mps)
    omega = min(max(omega, -cfg.max_omega_radps), cfg.max_omega_radps)
    return v, omega


def scale_to_limits(v: float, omega: float, v_max: float, omega_max: float) -> tuple[float, float]:
    """Scale (v, omega) by one factor so both are within limits: the path's curvature is kept."""
    f = 1.0
    if abs(v) > v_max > 0:
        f = min(f, v_max / abs(v))
    if abs(omega) > omega_max > 0:
        f = min(f, omega_max / abs(omega))
    return v * f, omega * f


@dataclass
class RateLimiter:
    """Acceleration limits on successive commands.

    Speeding up is limited by max_accel, slowing down by max_decel (both on |v|, also across a
    change of direction), turn-rate changes by max_alpha.

    Args:
        max_accel_mps2: speed-up limit.
        max_decel_mps2: braking limit.
        max_alpha_radps2: turn-rate change limit.
    """

    max_accel_mps2: float
    max_decel_mps2: float
    max_alpha_radps2: float
    v: float = 0.0
    omega: float = 0.0

    def limit(self, v: float, omega: float, dt_s: float) -> tuple[float, float]:
        """The command nearest (v, omega) reachable from the previous one within dt_s."""
        v0 = self.v
        target = 0.0 if v0 * v < 0 else v  # a change of direction brakes to zero first
        step = (self.max_accel_mps2 if abs(target) > abs(v0) else self.max_decel_mps2) * dt_s
        v1 = v0 + min(max(target - v0, -step), step)
        dw = self.max_alpha_radps2 * dt_s
        w1 = self.omega + min(max(omega - self.omega, -dw), dw)
        self.v, self.omega = v1, w1
        return v1, w1

    def reset(self, v: float = 0.0, omega: float = 0.0) -> None:
        """Set the previous command (after an emergency stop: zero)."""
        self.v, self.omega = v, omega


def stopping_speed(free_m: float, decel_mps2: float, reaction_s: float) -> float:
    """Fastest speed from which the chair stops within free_m, reacting after reaction_s.

    Solves v * t_r + v² / (2 b) = d for v (m/s).
    """
    d = max(0.0, free_m)
    bt = decel_mps2 * reaction_s
    return -bt + math.sqrt(bt * bt + 2.0 * decel_mps2 * d)


@dataclass
class GovernorResult:
    """Output of the speed governor: the limited command and the path it keeps free."""

    v_mps: float
    omega_radps: float
    free_m: float
    limited: bool


def speed_governor(
    points_xy: np.ndarray,
    v: float,
    omega: float,
    chair: ChairConfig,
    shared: SharedControlConfig,
    decel_mps2: float,
    reaction_s: float,
    stop_margin_m: float,
) -> GovernorResult:
    """Slow the chair so that it can always stop before the first obstacle on its path.

    The thesis keeps v = v_user "as long as there is no possible collision"; this is that
    exception. Turning on the spot is refused when it would sweep the footprint into a point.

    Args:
        points_xy: (N, 2) prepared obstacle points, base frame.
        v: forward speed, m/s.
        omega: turn rate, rad/s.
        chair: footprint.
        shared: path-check parameters.
        decel_mps2: braking deceleration.
        reaction_s: delay before braking starts (one control period), seconds.
        stop_margin_m: stop this short of the obstacle, metres.

    Returns:
        The limited command, the free path of the final command, and whether it was limited.
    """
    limited = False
    free = shared.path_length_m
    if points_xy.shape[0] == 0:
        return GovernorResult(v, omega, free, False)
    for _ in range(4):
        free = float(free_path_lengths(points_xy, np.array([[v, omega]]), chair, shared)[0])
        if abs(v) < 1e-6:
            break
        n = math.hypot(v, omega * shared.rotation_radius_m)
        travel = free * abs(v) / n  # translation along a generalized length
        v_ok = stopping_speed(travel - stop_margin_m, decel_mps2, reaction_s)
        if abs(v) <= v_ok + 1e-9:
            break
        v = math.copysign(v_ok, v)
        limited = True
    if abs(v) < 1e-6 and abs(omega) > 1e-6:
        rot_free = float(free_path_lengths(points_xy, np.array([[0.0, omega]]), chair, shared)[0])
        if rot_free < 0.05:
            omega = 0.0
            limited = True
        free = rot_free
    return GovernorResult(v, omega, free, limited)
