"""Target behaviours (thesis §6.6, Fig 6.18): user intention, door passing, desk docking, bed."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from .config import ChairConfig, ControllerConfig
from .geometry import Pose2, points_in_convex, wrap_angle
from .motion import LaneState, lane_control, lane_speed, lane_state, pose_control
from .targets import Target

log = logging.getLogger(__name__)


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
        position (not for an ajar door: see below). Both are smoothed, and frozen once the
        chair's front nears the plane.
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
        if target.flags.get("door_state") == "ajar":
            # An ajar leaf bounds the passage with its edge out in the room, not at the wall:
            # the innermost points by the plane (a jamb and the leaf's hinged end) would pull
            # the line toward the leaf. The detection's passage stands.
            return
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


def _door_refusal(v: dict[str, float], f: dict[str, Any], need_w: float) -> str | None:
    """Why a door must not be taken: closed, blocked, too low, or a clear width (what an ajar
    leaf leaves, as measured) under what the chair needs; None when it may."""
    reason = f.get("door_reason")
    if f.get("closed") or reason == "closed":
        return "door closed: open it first"
    if reason == "blocked":
        return "door blocked: something stands in the opening"
    if reason == "too_low":
        return "door too low for the chair"
    w = v.get("opening_width_m", 0.0)
    if w < need_w or f.get("passable") is False or reason is not None:
        what = "clear beside the leaf" if f.get("door_state") == "ajar" else "opening"
        return f"door too narrow: {w:.2f} m {what}, the chair needs {need_w:.2f} m"
    return None


def refusal_reason(target: Target, chair: ChairConfig) -> str | None:
    """Why the chair must not try this target (None when it may).

    The controller's own chair geometry decides; the perception service's flags (computed
    with its own chair settings) and reasons (a door 'closed', 'blocked', 'too_narrow',
    'too_low') can only make it stricter.

    Args:
        target: a door, desk or bed.
        chair: the chair's geometry and the user's needs.

    Returns:
        A sentence for the user, or None.
    """
    v, f = target.values, target.flags
    need_w = chair.required_width_m
    if target.label == "door":
        return _door_refusal(v, f, need_w)
    if target.label == "desk":
        h, w = v.get("knee_height_m", 0.0), v.get("knee_width_m")
        if h < chair.knee_height_m:
            return f"desk too low: {h:.2f} m under the top, knees need {chair.knee_height_m:.2f} m"
        # No width yet: the knee space was only seen running out of the image (judged when
        # it is seen whole: BehaviourManager._follow).
        if w is not None and w < need_w:
            return f"desk too narrow: {w:.2f} m between the legs, the chair needs {need_w:.2f} m"
        if f.get("dockable") is False:
            return "desk not dockable (perception)"
    if target.label == "bed":
        if f.get("free_side") == "unknown":
            return "bed: the floor beside it is not seen yet: come closer"
        if f.get("free_side") == "none" or f.get("no_approach"):
            return "bed: no free side to park alongside"
        space = v.get("free_space_m", 0.0)
        if space < need_w or f.get("accostable") is False:
            return f"bed: {space:.2f} m free beside it, the chair needs {need_w:.2f} m"
    return None


# --------------------------------------------------------------------------------------------
# Intention and the manager
# --------------------------------------------------------------------------------------------
