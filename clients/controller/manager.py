"""The behaviour manager (thesis Fig 6.18): the user's intention, then one target behaviour."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np
from wheelchair_perception.schemas.control import ControlMode

from .behaviours import BEHAVIOURS, Behaviour, PlanCommand, refusal_reason
from .config import BehaviourConfig, ControllerConfig
from .geometry import Pose2, wrap_angle
from .motion import lane_state
from .targets import Target

log = logging.getLogger(__name__)

MODES = {"door": ControlMode.DOOR, "desk": ControlMode.DESK, "bed": ControlMode.BED}


def door_shut(target: Target) -> bool:
    """A door that the newest sighting says was shut or is blocked (someone in the opening)
    while its behaviour drives. A width near the limit is judged once, at the start: its
    measurement noise must not stop the chair half-way."""
    if target.label != "door":
        return False
    f = target.flags
    return bool(f.get("closed")) or f.get("door_reason") in ("closed", "blocked")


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
        self._width_unjudged = False  # a desk started before its knee space was seen whole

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
        out = ManagerOutput(ControlMode.SHARED, v_user, omega_user)
        if self.active is not None:
            target = targets.get(self.active.key)
            return self._follow(out, target, now_s, dt_s, pose, v_user, omega_user)
        # No behaviour active: start one on an intended, feasible target.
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
        self._width_unjudged = target.label == "desk" and "knee_width_m" not in target.values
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

    def _follow(
        self,
        out: ManagerOutput,
        target: Target | None,
        now_s: float,
        dt_s: float,
        pose: Pose2,
        v_user: float,
        omega_user: float,
    ) -> ManagerOutput:
        """`update` with a behaviour active: its plan, unless the user or the world ends it."""
        assert self.active is not None
        b = self.b
        if target is None:
            out.events.append("target lost")
            out.message = f"lost the {self.active.label}"
            self._end(now_s, "lost")
            return out
        # The user's override: pull back, or turn hard against the plan, held a moment.
        self._reverse_s = self._reverse_s + dt_s if v_user < -b.cancel_reverse_mps else 0.0
        self._released_s = self._released_s + dt_s if abs(v_user) < b.intent_min_speed_mps else 0.0
        plan = self.active.command(pose, target, dt_s)
        if plan.failed is None and not plan.done and door_shut(target):
            # The target changed under way (a door shut, someone in the opening): stop.
            plan.failed = str(refusal_reason(target, self.cfg.chair))
            out.v_ref = out.omega_ref = 0.0
        if self._width_unjudged and "knee_width_m" in target.values:
            # The desk's knee space seen whole for the first time: judged once, now.
            self._width_unjudged = False
            reason = refusal_reason(target, self.cfg.chair)
            if plan.failed is None and not plan.done and reason is not None:
                plan.failed = reason
                out.v_ref = out.omega_ref = 0.0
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
