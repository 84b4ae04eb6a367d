"""Target behaviours (thesis §6.6, Fig 6.18): user intention, door passing, desk docking, bed."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np
from wheelchair_perception.schemas.control import ControlMode

from .config import BehaviourConfig, ChairConfig, ControllerConfig
from .geometry import Pose2, points_in_convex, wrap_angle
from .safety import scale_to_limits
from .targets import Target

log = logging.getLogger(__name__)

MODES = {"door": ControlMode.DOOR, "desk": ControlMode.DESK, "bed": ControlMode.BED}


# --------------------------------------------------------------------------------------------
# Motion control laws
# --------------------------------------------------------------------------------------------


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


# --------------------------------------------------------------------------------------------
# Behaviours
# --------------------------------------------------------------------------------------------


def _flagged(points: np.ndarray, flag: np.ndarray | None = None) -> np.ndarray:
    """(N, 3) points → (N, 4) with a flag column (see Behaviour.mask)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    f = np.zeros(p.shape[0]) if flag is None else np.asarray(flag, dtype=np.float64)
    return np.concatenate([p, f[:, None]], axis=1)


@dataclass
class PlanCommand:
    """What a behaviour wants this tick.

    Attributes:
        v: forward speed, m/s.
        omega: turn rate, rad/s.
        phase: the behaviour's phase name.
        done: the goal is reached.
        failed: why the behaviour gave up (None while it goes on).
    """

    v: float
    omega: float
    phase: str
    done: bool = False
    failed: str | None = None


class Behaviour:
    """Base of the target behaviours: approach pose → straight lane → goal.

    Args:
        target: the target (odom frame).
        cfg: the controller's configuration.
    """

    label = ""

    def __init__(self, target: Target, cfg: ControllerConfig) -> None:
        self.key = target.key
        self.cfg = cfg
        self.b = cfg.behaviour
        self.chair = cfg.chair
        self.phase = "approach"
        self.retries = 0
        self.done = False

    # The lane: where the straight final part starts and where it ends (axle poses).
    def lane(self, target: Target) -> tuple[Pose2, Pose2]:
        """(approach pose, goal pose) for the axle, odom frame."""
        raise NotImplementedError

    def mask(self, points: np.ndarray, pose: Pose2, target: Target) -> np.ndarray:
        """Obstacle points (base frame, (N, 3)) as the behaviour sees them.

        Returns:
            (M, 4): the points it must avoid, with a fourth column flagging those that only
            the chair's high part can hit.
        """
        return _flagged(points)

    def describe(self) -> str:
        """Sentence for the user while the behaviour drives."""
        return ""

    def observe(self, points: np.ndarray, pose: Pose2, target: Target) -> None:
        """See the depth camera's obstacle points (base frame, (N, 3)) before planning."""

    def command(self, pose: Pose2, target: Target, dt_s: float) -> PlanCommand:
        """The planned command for this tick.

        Approach: the polar pose law to the lane's start when the chair is well behind it and
        facing it; otherwise turn toward the start, drive to it, and turn on the spot to the
        lane's heading (a differential drive can always do that). Then the lane.
        """
        start, goal = self.lane(target)
        st = lane_state(pose, goal)
        b, wmax = self.b, self.cfg.max_omega_radps
        if self.phase == "approach":
            at_start = lane_state(pose, start)
            near_lane = abs(st.lateral_m) < 0.05 and abs(st.heading_rad) < math.radians(10)
            if near_lane and st.along_m < -0.3 and at_start.along_m > -0.1:
                self.phase = "lane"
            else:
                rho = math.hypot(start.x - pose.x, start.y - pose.y)
                if rho < b.switch_distance_m:
                    self.phase = "align"
                else:
                    alpha = wrap_angle(math.atan2(start.y - pose.y, start.x - pose.x) - pose.yaw)
                    smooth = at_start.along_m < -0.3 and abs(alpha) < math.radians(60)
                    if smooth:
                        v, w, _ = pose_control(pose, start, b, b.cruise_speed_mps, wmax)
                        return PlanCommand(v, w, "approach")
                    if abs(alpha) > math.radians(b.reverse_angle_deg):
                        # The start is behind: back up to it (the rear toward it).
                        a_r = wrap_angle(alpha - math.pi)
                        w = float(np.clip(b.k_turn * 2.0 * a_r, -wmax, wmax))
                        c = math.cos(a_r)
                        v = -min(b.reverse_speed_mps * c * c, 0.8 * rho + 0.05)
                        return PlanCommand(v, w, "approach")
                    # Turn toward the start, then drive straight to it.
                    w = float(np.clip(b.k_turn * 2.0 * alpha, -wmax, wmax))
                    c = math.cos(alpha)
                    v = b.cruise_speed_mps * c * c if abs(alpha) < math.radians(30) else 0.0
                    v = min(v, 0.8 * rho + 0.05)
                    return PlanCommand(v, w, "approach")
        if self.phase == "align":
            err = wrap_angle(goal.yaw - pose.yaw)
            if abs(err) > math.radians(b.align_tolerance_deg):
                return PlanCommand(0.0, float(np.clip(b.k_turn * err, -wmax, wmax)), "align")
            self.phase = "lane"
        return self.lane_command(pose, target, st, dt_s)

    def lane_command(self, pose: Pose2, target: Target, st: LaneState, dt_s: float) -> PlanCommand:
        """Drive down the lane to the goal and stop there (desk, bed)."""
        remaining = -st.along_m
        pos_ok = math.hypot(st.along_m, st.lateral_m) <= self.b.goal_tolerance_m
        yaw_ok = abs(st.heading_rad) <= math.radians(self.b.goal_tolerance_deg)
        if self.done or remaining <= self.b.goal_tolerance_m or (pos_ok and yaw_ok):
            self.done = True
            self.phase = "done"
            return PlanCommand(0.0, 0.0, "done", done=True)
        if remaining < -0.10:
            return PlanCommand(0.0, 0.0, "lane", failed="overshot the goal")
        v = lane_speed(remaining, self.b, self.b.cruise_speed_mps)
        v *= max(0.0, math.cos(2.0 * st.heading_rad))  # badly turned: turn first
        w = lane_control(st, v, self.b, self.cfg.max_omega_radps)
        return PlanCommand(v, w, "lane")


class DoorPassing(Behaviour):
    """Line up with the door's centre line, then pass through it square and straight."""

    label = "door"

    def __init__(self, target: Target, cfg: ControllerConfig) -> None:
        super().__init__(target, cfg)
        self.lateral_fix_m = 0.0
        self.yaw_fix_rad = 0.0
        self.measured_opening_m: float | None = None
        self.n_fixes = 0

    def centre_line(self, target: Target) -> Pose2:
        """The door's centre line (opening centre, heading through), refined by depth."""
        o = target.anchor
        yaw = o.yaw + self.yaw_fix_rad
        return Pose2(
            o.x - self.lateral_fix_m * math.sin(yaw), o.y + self.lateral_fix_m * math.cos(yaw), yaw
        )

    def observe(self, points: np.ndarray, pose: Pose2, target: Target) -> None:
        """Refine the centre line from the depth points of the wall and the jambs.

        The door's box comes from a few detections, and the door leaves the camera's view a
        good metre before it; the depth camera still sees the wall's face and each jamb. A line
        fitted to the points near the door's plane corrects the heading; the innermost points
        left and right of the centre line (the jambs' inner faces) correct its lateral
        position. Both are smoothed, and frozen once the chair's front nears the plane.
        """
        if points.shape[0] < 8 or self.phase == "pass":
            return
        line = self.centre_line(target)
        st = lane_state(pose, line)
        depth = max(target.width_m, 0.02)
        if st.along_m + self.chair.front_m > -depth / 2 - 0.25:
            return
        loc = line.to_local(pose.to_world(points[:, :2]))
        u, e = loc[:, 0], loc[:, 1]
        opening = target.values.get("opening_width_m", 0.0)
        if opening <= 0.0:
            return
        wall = (np.abs(u) < depth / 2 + 0.06) & (np.abs(e) < opening / 2 + 1.2)
        if int(wall.sum()) >= 12:
            q = loc[wall]
            q = q - q.mean(axis=0)
            _, _, vt = np.linalg.svd(q, full_matrices=False)
            d = vt[0] if vt[0][1] >= 0 else -vt[0]  # along the wall (the door's axis)
            dyaw = math.atan2(-d[0], d[1])  # the wall's normal vs the line's heading
            if abs(dyaw) < math.radians(8):
                self.yaw_fix_rad += 0.2 * dyaw
        jamb = (np.abs(u) < depth / 2 + 0.03) & (np.abs(e) < opening / 2 + 0.25)
        left = e[jamb & (e > 0.1)]
        right = e[jamb & (e < -0.1)]
        if left.size >= 2 and right.size >= 2:
            inner_l, inner_r = float(left.min()), float(right.max())
            width = inner_l - inner_r
            if abs(width - opening) < 0.10:
                self.lateral_fix_m += 0.2 * (inner_l + inner_r) / 2.0
                self.measured_opening_m = width
                self.n_fixes += 1

    def lane(self, target: Target) -> tuple[Pose2, Pose2]:
        o = self.centre_line(target)
        start = o.forward(-self.b.door_approach_m)
        # The "goal" is the lane origin at the door; done once the rear edge is through.
        return start, Pose2(o.x, o.y, o.yaw)

    def describe(self) -> str:
        return "passing the door"

    def mask(self, points: np.ndarray, pose: Pose2, target: Target) -> np.ndarray:
        # Lined up on the lane, the plan keeps the jambs clear (the gate checks it): their
        # points would only make the governor balk at a 5 cm clearance. Elsewhere they count.
        if points.shape[0] == 0 or self.phase not in ("lane", "pass"):
            return _flagged(points)
        poly = pose.to_local(target.box_polygon(grow_m=0.06))
        keep = ~points_in_convex(points[:, :2], poly)
        return _flagged(points[keep])

    def _aligned(self, st: LaneState, opening_m: float) -> bool:
        c = self.chair
        s, co = math.sin(st.heading_rad), math.cos(st.heading_rad)
        extent = max(abs(st.lateral_m - c.rear_overhang_m * s), abs(st.lateral_m + c.front_m * s))
        extent += c.width_m / 2 * co
        return extent <= opening_m / 2 - self.b.door_clearance_m

    def lane_command(self, pose: Pose2, target: Target, st: LaneState, dt_s: float) -> PlanCommand:
        c, b = self.chair, self.b
        depth = max(target.width_m, 0.02)
        opening = target.values.get("opening_width_m", 0.0)
        if self.measured_opening_m is not None:
            opening = min(opening, self.measured_opening_m)
        front_u = st.along_m + c.front_m
        rear_u = st.along_m - c.rear_overhang_m
        if rear_u > depth / 2 + b.door_exit_m:
            self.done = True
            self.phase = "done"
            return PlanCommand(0.0, 0.0, "done", done=True)
        if self.phase == "retry":
            if st.along_m > -b.door_approach_m:
                v = -0.2
                return PlanCommand(v, lane_control(st, v, b, self.cfg.max_omega_radps), "retry")
            self.phase = "lane"
        v = b.pass_speed_mps
        entering = -depth / 2 - 0.12 < front_u < -depth / 2 + 0.02
        if entering and not self._aligned(st, opening):
            # Not lined up well enough to enter: back up and try again.
            if self.retries >= b.max_retries:
                return PlanCommand(0.0, 0.0, "lane", failed="cannot line up with the door")
            self.retries += 1
            self.phase = "retry"
            log.info(
                "event=door_retry n=%d lateral_m=%.3f heading_deg=%.1f",
                self.retries,
                st.lateral_m,
                math.degrees(st.heading_rad),
            )
            return PlanCommand(0.0, 0.0, "retry")
        w = lane_control(st, v, b, self.cfg.max_omega_radps)
        self.phase = "lane" if front_u < -depth / 2 else "pass"
        return PlanCommand(v, w, self.phase)


class DeskDocking(Behaviour):
    """Drive under the desk, centred on its knee space, and stop at the docking pose."""

    label = "desk"

    def lane(self, target: Target) -> tuple[Pose2, Pose2]:
        o = target.anchor  # front edge, centre of the knee space, heading into the desk
        goal = o.forward(self.b.dock_insert_m - self.chair.front_m)
        return goal.forward(-self.b.dock_lane_m), goal

    def describe(self) -> str:
        return "docking at the desk"

    def mask(self, points: np.ndarray, pose: Pose2, target: Target) -> np.ndarray:
        if points.shape[0] == 0:
            return _flagged(points)
        # The chair's low front reaches under the top: points above the knee height over the
        # desk's footprint (the top) only stop the armrests; its legs and panels stop it all.
        poly = pose.to_local(target.box_polygon(grow_m=0.15))  # the estimate's error, and more
        over = points_in_convex(points[:, :2], poly) & (points[:, 2] >= self.chair.knee_height_m)
        return _flagged(points, over)


class BedAccosting(Behaviour):
    """Park alongside the bed's free side, parallel to it."""

    label = "bed"

    def lane(self, target: Target) -> tuple[Pose2, Pose2]:
        o = target.anchor  # where the footprint centre parks
        goal = o.forward(-self.chair.centre_offset_m)
        return goal.forward(-self.b.bed_lane_m), goal

    def describe(self) -> str:
        return "parking alongside the bed"


BEHAVIOURS: dict[str, type[Behaviour]] = {
    "door": DoorPassing,
    "desk": DeskDocking,
    "bed": BedAccosting,
}


def refusal_reason(target: Target, chair: ChairConfig) -> str | None:
    """Why the chair must not try this target (None when it may).

    The controller's own chair geometry decides; the perception service's flags (computed
    with its own chair settings) can only make it stricter.

    Args:
        target: a door, desk or bed.
        chair: the chair's geometry and the user's needs.

    Returns:
        A sentence for the user, or None.
    """
    v, f = target.values, target.flags
    need_w = chair.required_width_m
    if target.label == "door":
        if f.get("closed"):
            return "door closed: open it first"
        w = v.get("opening_width_m", 0.0)
        if w < need_w or f.get("passable") is False:
            return f"door too narrow: {w:.2f} m opening, the chair needs {need_w:.2f} m"
    elif target.label == "desk":
        h, w = v.get("knee_height_m", 0.0), v.get("knee_width_m", 0.0)
        if h < chair.knee_height_m:
            return f"desk too low: {h:.2f} m under the top, knees need {chair.knee_height_m:.2f} m"
        if w < need_w:
            return f"desk too narrow: {w:.2f} m between the legs, the chair needs {need_w:.2f} m"
        if f.get("dockable") is False:
            return "desk not dockable (perception)"
    elif target.label == "bed":
        if f.get("free_side") == "none" or f.get("no_approach"):
            return "bed: no free side to park alongside"
        space = v.get("free_space_m", 0.0)
        if space < need_w or f.get("accostable") is False:
            return f"bed: {space:.2f} m free beside it, the chair needs {need_w:.2f} m"
    return None


# --------------------------------------------------------------------------------------------
# Intention and the manager
# --------------------------------------------------------------------------------------------


class IntentionEstimator:
    """Does the user want to reach a target? Evidence of pointing at it, accumulated over time.

    The joystick's direction is the heading it would give within intent_horizon_s,
    yaw + clip(omega_user * T, ±90°), while the user pushes forward. A target within
    intent_range_m whose angular extent (its box and its anchor: door opening, desk knee space,
    bed parking spot), widened by intent_angle_deg, contains that direction gains evidence at
    1 s/s; otherwise its evidence decays at 2 s/s. A target whose evidence reaches
    intent_dwell_s is intended. A door is not taken over once the chair's front is within
    0.3 m of its frame: the user is passing already (backing out of a half-entered doorway is
    riskier than letting shared control go on).

    Args:
        cfg: thresholds.
    """

    def __init__(self, cfg: BehaviourConfig) -> None:
        self.cfg = cfg
        self.evidence: dict[tuple[str, int], float] = {}

    def pointing_error(
        self, pose: Pose2, v_user: float, omega_user: float, target: Target
    ) -> float:
        """Angle from the joystick's direction to the target, radians (inf: not pushing).

        0 when the direction falls within the target's angular extent (its box and anchor as
        seen from the chair), else the angle to the nearer edge of that extent.
        """
        if v_user < self.cfg.intent_min_speed_mps:
            return math.inf
        lim = math.pi / 2
        direction = pose.yaw + float(np.clip(omega_user * self.cfg.intent_horizon_s, -lim, lim))
        pts = np.concatenate([target.box_polygon(), [[target.anchor.x, target.anchor.y]]])
        rel = pts - [pose.x, pose.y]
        far = np.hypot(rel[:, 0], rel[:, 1]) > 0.05
        if not np.any(far):
            return 0.0
        ang = [wrap_angle(float(a) - direction) for a in np.arctan2(rel[far, 1], rel[far, 0])]
        lo, hi = min(ang), max(ang)
        if hi - lo > math.pi or lo <= 0.0 <= hi:  # inside its extent (or beside it)
            return 0.0
        return min(abs(lo), abs(hi))

    def update(
        self, dt_s: float, pose: Pose2, v_user: float, omega_user: float, targets: list[Target]
    ) -> tuple[str, int] | None:
        """Accumulate evidence; the intended target's key, or None."""
        c = self.cfg
        seen = set()
        best, best_e = None, -1.0
        for t in targets:
            seen.add(t.key)
            dist = math.hypot(t.anchor.x - pose.x, t.anchor.y - pose.y)
            err = self.pointing_error(pose, v_user, omega_user, t)
            ok = dist <= c.intent_range_m and err <= math.radians(c.intent_angle_deg)
            e = self.evidence.get(t.key, 0.0) + (dt_s if ok else -2.0 * dt_s)
            e = float(np.clip(e, 0.0, 2.0 * c.intent_dwell_s + dt_s))
            self.evidence[t.key] = e
            if e >= c.intent_dwell_s and e > best_e:
                best, best_e = t.key, e
        for k in [k for k in self.evidence if k not in seen]:
            del self.evidence[k]
        return best

    def reset(self, key: tuple[str, int] | None = None) -> None:
        """Clear the evidence of one target (or all)."""
        if key is None:
            self.evidence.clear()
        else:
            self.evidence.pop(key, None)


@dataclass
class ManagerOutput:
    """What the behaviour layer decided this tick.

    Attributes:
        mode: SHARED (user drives through shared control) or DOOR/DESK/BED.
        v_ref: the reference command's speed (the plan's, or the user's), m/s.
        omega_ref: the reference command's turn rate, rad/s.
        behaviour: the active behaviour (its mask applies to obstacles), or None.
        target: the target concerned (active, or refused), or None.
        message: sentence for the user.
        refused: why the intended target was refused, or None.
        hold: stop here (docked, parked, or paused with the joystick released).
        phase: the behaviour's phase.
    """

    mode: ControlMode
    v_ref: float
    omega_ref: float
    behaviour: Behaviour | None = None
    target: Target | None = None
    message: str = ""
    refused: str | None = None
    hold: bool = False
    phase: str = ""
    events: list[str] = field(default_factory=list)


class BehaviourManager:
    """Chooses between plain shared control and a target behaviour (thesis Fig 6.18).

    Args:
        cfg: the controller's configuration.
    """

    def __init__(self, cfg: ControllerConfig) -> None:
        self.cfg = cfg
        self.b = cfg.behaviour
        self.intention = IntentionEstimator(cfg.behaviour)
        self.active: Behaviour | None = None
        self.cooldown_until: dict[tuple[str, int], float] = {}
        self._reverse_s = 0.0
        self._against_s = 0.0
        self._released_s = 0.0
        self._last_refusal: str | None = None
        self.completed: list[tuple[str, str]] = []
        self._moved_at: tuple[float, Pose2] | None = None

    @property
    def active_key(self) -> tuple[str, int] | None:
        """Key of the active behaviour's target."""
        return None if self.active is None else self.active.key

    def _end(self, now_s: float, why: str) -> None:
        assert self.active is not None
        key = self.active.key
        log.info("event=behaviour_end label=%s reason=%s", self.active.label, why)
        self.completed.append((self.active.label, why))
        self.cooldown_until[key] = now_s + (1e9 if why == "done" else self.b.cooldown_s)
        self.intention.reset(key)
        self.active = None
        self._moved_at = None
        self._reverse_s = self._against_s = self._released_s = 0.0

    def _blocked(self, now_s: float, pose: Pose2, plan: PlanCommand) -> bool:
        """The plan wants to move but the chair has stood still for blocked_s."""
        if abs(plan.v) < 0.03 and abs(plan.omega) < 0.05:
            self._moved_at = (now_s, pose)
            return False
        if self._moved_at is None:
            self._moved_at = (now_s, pose)
            return False
        t0, p0 = self._moved_at
        if math.hypot(pose.x - p0.x, pose.y - p0.y) > 0.03 or abs(
            wrap_angle(pose.yaw - p0.yaw)
        ) > math.radians(3):
            self._moved_at = (now_s, pose)
            return False
        return now_s - t0 > self.b.blocked_s

    def _can_line_up(self, pose: Pose2, target: Target) -> bool:
        """False once the chair's front is within 0.3 m of a door's frame (or past it)."""
        if target.label != "door":
            return True
        st = lane_state(pose, target.anchor)
        front = st.along_m + self.cfg.chair.front_m * math.cos(st.heading_rad)
        return front < -(target.width_m / 2 + 0.3)

    def update(
        self,
        now_s: float,
        dt_s: float,
        pose: Pose2,
        v_user: float,
        omega_user: float,
        targets: dict[tuple[str, int], Target],
    ) -> ManagerOutput:
        """Decide this tick's reference command.

        Args:
            now_s: time, seconds.
            dt_s: control period, seconds.
            pose: the chair's odom pose.
            v_user: joystick forward speed, m/s.
            omega_user: joystick turn rate, rad/s.
            targets: the tracker's targets.

        Returns:
            The decision.
        """
        b = self.b
        out = ManagerOutput(ControlMode.SHARED, v_user, omega_user)
        if self.active is not None:
            target = targets.get(self.active.key)
            if target is None:
                out.events.append("target lost")
                out.message = f"lost the {self.active.label}"
                self._end(now_s, "lost")
                return out
            # The user's override: pull back, or turn hard against the plan, held a moment.
            self._reverse_s = self._reverse_s + dt_s if v_user < -b.cancel_reverse_mps else 0.0
            self._released_s = (
                self._released_s + dt_s if abs(v_user) < b.intent_min_speed_mps else 0.0
            )
            plan = self.active.command(pose, target, dt_s)
            against = abs(omega_user) > b.cancel_omega_radps and omega_user * plan.omega <= 0
            self._against_s = self._against_s + dt_s if against else 0.0
            label = self.active.label
            if self._reverse_s > b.cancel_time_s or self._against_s > b.cancel_time_s:
                out.message = f"{label}: cancelled, you drive"
                out.events.append("cancelled")
                self._end(now_s, "cancelled" if not self.active.done else "left")
                return out
            if self._released_s > b.release_time_s:
                out.message = f"{label}: joystick released, stopped"
                out.events.append("released")
                self._end(now_s, "released" if not self.active.done else "left")
                out.v_ref = out.omega_ref = 0.0
                return out
            if plan.failed is None and not plan.done and self._blocked(now_s, pose, plan):
                plan.failed = "blocked: the way is not clear"
            if plan.failed is not None:
                out.message = f"{label}: {plan.failed}; you drive"
                out.refused = plan.failed
                out.events.append("failed")
                self._end(now_s, "failed")
                return out
            out.mode = MODES[label]
            out.behaviour = self.active
            out.target = target
            out.phase = plan.phase
            if plan.done and label == "door":
                out.mode = ControlMode.SHARED
                out.message = "through the door"
                out.events.append("done")
                self._end(now_s, "done")
                out.behaviour = None
                return out
            if plan.done:
                out.hold = True
                out.v_ref = out.omega_ref = 0.0
                out.message = "docked at the desk" if label == "desk" else "parked by the bed"
                return out
            if abs(v_user) < b.intent_min_speed_mps:
                out.hold = True
                out.v_ref = out.omega_ref = 0.0
                out.message = f"{self.active.describe()}: hold the joystick forward to go on"
                return out
            out.v_ref, out.omega_ref = plan.v, plan.omega
            out.message = self.active.describe()
            return out

        for k in [k for k, t in self.cooldown_until.items() if t < now_s]:
            del self.cooldown_until[k]
        candidates = [t for k, t in targets.items() if k not in self.cooldown_until]
        key = self.intention.update(dt_s, pose, v_user, omega_user, candidates)
        if key is None:
            self._last_refusal = None
            return out
        target = targets[key]
        if not self._can_line_up(pose, target):
            return out  # already in the doorway: the user drives through
        reason = refusal_reason(target, self.cfg.chair)
        out.target = target
        if reason is not None:
            out.refused = reason
            out.message = f"cannot go there: {reason}"
            if reason != self._last_refusal:
                log.info("event=behaviour_refused label=%s reason=%r", target.label, reason)
                self._last_refusal = reason
            return out
        self.active = BEHAVIOURS[target.label](target, self.cfg)
        log.info(
            "event=behaviour_start label=%s key=%s x=%.2f y=%.2f",
            target.label,
            key[1],
            target.anchor.x,
            target.anchor.y,
        )
        res = self.update(now_s, 0.0, pose, v_user, omega_user, targets)
        res.events.insert(0, "started")
        return res
