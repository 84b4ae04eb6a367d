"""Targets in the odometry frame: fused sightings of doors, desks and beds, their outlines."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np
from wheelchair_perception.schemas.detections import BedInfo, Detection, Pose2D

from .config import BehaviourConfig, ChairConfig
from .geometry import Pose2, wrap_angle

log = logging.getLogger(__name__)

TARGET_LABELS = ("door", "desk", "bed")
ASSOCIATION_RADIUS_M = 1.0


@dataclass
class Box:
    """A door's, desk's or bed's box and anchor in the odometry frame.

    What a :class:`Sighting` measures and a :class:`Target` fuses.

    Attributes:
        anchor: door: centre of the opening on the door's mid-plane, heading through it (away
            from the chair); desk: centre of the knee space on the front edge, heading into the
            desk; bed: where the chair's footprint centre parks, heading along the bed.
        centre_xy: box centre, metres.
        length_m: box length, metres.
        width_m: box width (door: frame depth), metres.
        height_m: box height, metres.
        axis_yaw: heading of the box's length axis, radians (an axis: mod pi).
        values: affordance numbers (opening_width_m, knee_height_m, knee_width_m, free_space_m).
        flags: affordance flags (passable, dockable, accostable) and the bed's free side.
    """

    anchor: Pose2
    centre_xy: tuple[float, float]
    length_m: float
    width_m: float
    height_m: float
    axis_yaw: float
    values: dict[str, float] = field(default_factory=dict)
    flags: dict[str, Any] = field(default_factory=dict)

    def box_fields(self) -> dict[str, Any]:
        """The :class:`Box` fields as keyword arguments (values and flags copied)."""
        out = {f.name: getattr(self, f.name) for f in fields(Box)}
        out["values"], out["flags"] = dict(self.values), dict(self.flags)
        return out


@dataclass
class Sighting(Box):
    """One detection reduced to what a behaviour needs, in the odometry frame (see :class:`Box`).

    Attributes:
        distance_m: distance from the chair when seen, metres.
        label: the target's kind ('door', 'desk', 'bed'; see :func:`target_kind`).
        partial: the object ran out of the image (a desk's knee space cut by the view): its
            box and approach are of the part seen, so it moves the target only a little.
    """

    distance_m: float = 0.0
    label: str = ""
    partial: bool = False


#: A partial sighting's weight against a whole one's at the same distance.
PARTIAL_WEIGHT = 0.05


def _finite(*xs: float) -> bool:
    return all(math.isfinite(x) for x in xs)


def _slid_to(o: np.ndarray, approach: Pose2D | None, c: np.ndarray, a: np.ndarray) -> np.ndarray:
    """``o`` slid along the box's axis ``a`` (centre ``c``) level with the approach pose, if any."""
    if approach is None:
        return o
    ap = np.array([approach.x_m, approach.y_m])
    return o + float((ap - c) @ a) * a


def _bed_anchor(
    bed: BedInfo, c: np.ndarray, a: np.ndarray, values: dict[str, float], flags: dict[str, Any]
) -> tuple[np.ndarray, np.ndarray]:
    """A bed's parking spot and driving direction (base frame); fills its values and flags.

    Args:
        bed: the bed's affordance.
        c: the box's centre, (2,).
        a: the box's long axis, (2,) unit.
        values: the sighting's values, updated.
        flags: the sighting's flags, updated.
    """
    values["free_space_m"] = float(bed.free_space_m)
    flags["accostable"] = bool(bed.accostable)
    flags["free_side"] = bed.free_side
    if bed.approach is None:
        flags["no_approach"] = True
        return c, a
    bp = bed.approach
    anchor_xy = np.array([bp.x_m, bp.y_m])
    h = math.radians(bp.yaw_deg)
    heading = np.array([math.cos(h), math.sin(h)])
    if float(heading @ anchor_xy) < 0:  # drive along the bed away from the chair
        heading = -heading
    return anchor_xy, heading


def target_kind(det: Detection) -> str | None:
    """'door', 'desk' or 'bed' when the detection is a target, else None.

    Every source counts alike ('appearance', 'geometry', 'both'): a target is named by its
    label, or, for a detection the structure detectors measured ('geometry', 'both': the 2D
    label may name the instance, "office_desk"), by the one affordance it carries.
    """
    if det.label in TARGET_LABELS:
        return det.label
    if det.source == "appearance":
        return None
    kinds = [k for k in TARGET_LABELS if getattr(det, k) is not None]
    return kinds[0] if len(kinds) == 1 else None


def _door_values(det: Detection, values: dict[str, float], flags: dict[str, Any]) -> None:
    """A door's clear width, passability, state and the service's reason, into a sighting."""
    door = det.door
    assert door is not None
    values["opening_width_m"] = float(door.opening_width_m)
    flags["passable"] = bool(door.passable)
    flags["closed"] = bool(door.closed) or door.state == "closed"
    flags["door_state"] = door.state
    flags["door_reason"] = door.reason


def sighting_from_detection(det: Detection, pose: Pose2) -> Sighting | None:
    """Reduce a door / desk / bed detection to a Sighting in the odom frame.

    A door's anchor is on the centre line of its clear passage: the detection's approach pose
    gives it (an ajar leaf leaves a passage beside it, not at the opening's centre).

    Args:
        det: the detection (base-frame box needed: base_position_m, base_yaw_deg, size_m).
        pose: the chair's odom pose when the frame was captured.

    Returns:
        The sighting, or None when the detection has no usable 3D box or affordance.
    """
    kind = target_kind(det)
    if kind is None or det.base_position_m is None or det.size_m is None:
        return None
    if det.base_yaw_deg is None:
        return None
    cx, cy, _ = det.base_position_m
    length, width, height = det.size_m
    yaw = math.radians(det.base_yaw_deg)
    if not _finite(cx, cy, length, width, height, yaw):
        return None
    c = np.array([cx, cy])
    a = np.array([math.cos(yaw), math.sin(yaw)])
    n = np.array([-a[1], a[0]])
    if float(n @ c) < 0:  # normal pointing from the chair toward the box
        n = -n
    values: dict[str, float] = {}
    flags: dict[str, Any] = {}
    partial = False
    if kind == "door":
        if det.door is None:
            return None
        anchor_xy, heading = _slid_to(c, det.door.approach, c, a), n
        _door_values(det, values, flags)
    elif kind == "desk":
        if det.desk is None:
            return None
        front = c - (width / 2.0) * n  # the long side facing the chair
        anchor_xy, heading = _slid_to(front, det.desk.approach, c, a), n
        values["knee_height_m"] = float(det.desk.knee_height_m)
        partial = not det.desk.knee_width_complete
        if det.desk.knee_width_complete:
            values["knee_width_m"] = float(det.desk.knee_width_m)
            flags["dockable"] = bool(det.desk.dockable)
        # else: the knee space runs out of the image: its width is only a lower bound, which
        # must neither be averaged in nor refuse the desk (a later whole view measures it)
    else:
        if det.bed is None:
            return None
        anchor_xy, heading = _bed_anchor(det.bed, c, a, values, flags)
    local = Pose2(
        float(anchor_xy[0]), float(anchor_xy[1]), math.atan2(float(heading[1]), float(heading[0]))
    )
    anchor = pose.compose(local)
    cw = pose.to_world(c[None, :])[0]
    return Sighting(
        label=kind,
        anchor=anchor,
        centre_xy=(float(cw[0]), float(cw[1])),
        length_m=float(length),
        width_m=float(width),
        height_m=float(height),
        axis_yaw=wrap_angle(pose.yaw + yaw),
        values=values,
        flags=flags,
        distance_m=float(np.hypot(cx, cy)),
        partial=partial,
    )


@dataclass(kw_only=True)
class Target(Box):
    """A recognized object fused over its sightings (odom frame): the :class:`Box` fields are
    fused (values: fused affordance numbers; flags: the latest affordance flags).

    Attributes:
        key: (label, track id or a local number).
        label: class name.
        track_id: the perception service's track id (0 = untracked).
        first_seen_s: time of the first sighting.
        last_seen_s: time of the latest sighting.
        n_seen: number of sightings.
    """

    key: tuple[str, int]
    label: str
    track_id: int
    first_seen_s: float
    last_seen_s: float
    n_seen: int = 1
    _w: float = 0.0
    _sums: dict[str, float] = field(default_factory=dict)
    _votes: dict[str, float] = field(default_factory=dict)

    def box_polygon(self, grow_m: float = 0.0) -> np.ndarray:
        """(4, 2) odom-frame footprint of the box, grown by `grow_m` on every side."""
        c, s = math.cos(self.axis_yaw), math.sin(self.axis_yaw)
        hl, hw = self.length_m / 2 + grow_m, self.width_m / 2 + grow_m
        loc = np.array([[-hl, -hw], [hl, -hw], [hl, hw], [-hl, hw]])
        return np.stack(
            [
                self.centre_xy[0] + c * loc[:, 0] - s * loc[:, 1],
                self.centre_xy[1] + s * loc[:, 0] + c * loc[:, 1],
            ],
            1,
        )


DOOR_VOTE_GAIN = 0.4
"""Weight of the newest sighting in a door's state votes: one odd frame (0.4) does not change
the state, two in a row (0.64) do, so a door shut or blocked is believed within 0.4 s at 5 Hz."""
DOOR_PLANE_GATE_M = 0.3
"""A door sighting this far off a door target's plane is another door (the structure
detectors can report a second opening in the walls seen through the first)."""


def _vote_door(t: Target, seen: dict[str, Any]) -> None:
    """A door's state flags from votes over its sightings, not from the newest one alone."""
    reason = seen.get("door_reason")
    now = {
        "closed": bool(seen.get("closed")),
        "blocked": reason == "blocked",
        "ajar": seen.get("door_state") == "ajar",
        "passable": seen.get("passable") is not False,
    }
    votes = t._votes
    for k, x in now.items():
        old = votes.get(k)
        votes[k] = float(x) if old is None else (1 - DOOR_VOTE_GAIN) * old + DOOR_VOTE_GAIN * x
    f = t.flags
    f["closed"] = votes["closed"] > 0.5
    f["passable"] = votes["passable"] >= 0.5
    f["door_state"] = "closed" if f["closed"] else "ajar" if votes["ajar"] > 0.5 else "open"
    if f["closed"]:
        f["door_reason"] = "closed"
    elif votes["blocked"] > 0.5:
        f["door_reason"] = "blocked"
    elif f["passable"]:
        f["door_reason"] = None
    else:
        f["door_reason"] = reason if reason not in (None, "closed", "blocked") else "too_narrow"


def _gated_distance(t: Target, s: Sighting) -> float:
    """Centre distance from a target to a sighting of its kind, metres (inf: not the same one;
    a door must lie in the target door's plane)."""
    dx, dy = s.centre_xy[0] - t.centre_xy[0], s.centre_xy[1] - t.centre_xy[1]
    if t.label == "door":
        normal = abs(-math.sin(t.axis_yaw) * dx + math.cos(t.axis_yaw) * dy)
        if normal > DOOR_PLANE_GATE_M:
            return math.inf
    return math.hypot(dx, dy)


class TargetTracker:
    """Fuses door / desk / bed sightings into targets in the odometry frame.

    Each sighting is weighted by 1/sigma² with sigma = sigma_base + sigma_per_m * distance;
    older sightings fade with the fusion time constant (so that odometry drift and a moved
    object are forgotten). Headings are averaged as unit vectors; a sighting whose heading
    disagrees by more than 90° with the target is flipped first (the same door seen from its
    other side keeps its sense).

    Args:
        cfg: behaviour parameters (noise model, memory).
    """

    def __init__(self, cfg: BehaviourConfig) -> None:
        self.cfg = cfg
        self.targets: dict[tuple[str, int], Target] = {}
        self._next_local = 1_000_000

    def _associate(self, label: str, track_id: int, s: Sighting) -> tuple[str, int] | None:
        # The service's track id first, unless it jumped to another place (its tracker can
        # carry a door's id over to a false opening seen through the doorway).
        t = self.targets.get((label, track_id)) if track_id > 0 else None
        if t is not None and _gated_distance(t, s) < ASSOCIATION_RADIUS_M:
            return (label, track_id)
        best, best_d = None, ASSOCIATION_RADIUS_M
        for key, t in self.targets.items():
            if t.label != label:
                continue
            d = _gated_distance(t, s)
            if d < best_d:
                best, best_d = key, d
        return best

    def update(self, detections: list[Detection], pose: Pose2, t_s: float) -> int:
        """Fuse the target detections of one frame.

        Args:
            detections: the frame's detections (those that are no target, by
                :func:`target_kind`, are ignored).
            pose: the chair's odom pose at the frame's capture time.
            t_s: capture time, seconds.

        Returns:
            The number of sightings fused.
        """
        n = 0
        for det in detections:
            s = sighting_from_detection(det, pose)
            if s is None:
                continue
            key = self._associate(s.label, det.id, s)
            if key is not None and s.label == "bed" and self._bed_kept(key, s, det, t_s):
                n += 1
                continue
            if key is None:
                if det.id > 0 and (s.label, det.id) not in self.targets:
                    key = (s.label, det.id)
                else:
                    key = (s.label, self._next_local)
                    self._next_local += 1
                self.targets[key] = self._new(key, det, s, t_s)
            else:
                self._fuse(self.targets[key], s, t_s)
            n += 1
        return n

    def _bed_kept(self, key: tuple[str, int], s: Sighting, det: Detection, t_s: float) -> bool:
        """A bed sighting without a parking pose (its free side not seen: 'unknown') keeps
        a target that has one as it is (its anchor would be the box centre); the first one
        with a pose replaces a target made of such sightings; a lone 'none' does not undo a
        known free side. True when `s` is dealt with."""
        t = self.targets[key]
        # 'none' (no side free) from one frame against a known free side is voted like a
        # door's state: the structure detectors' odd frame must not refuse the bed.
        said_none = s.flags.get("free_side") == "none"
        vote = (1 - DOOR_VOTE_GAIN) * t._votes.get("bed_none", 0.0) + DOOR_VOTE_GAIN * said_none
        t._votes["bed_none"] = vote
        if said_none and t.flags.get("free_side") in ("left", "right"):
            if vote > 0.5:  # believed: no side free now (its parking spot is kept)
                t.flags.update(free_side="none", accostable=False)
            t.last_seen_s = max(t.last_seen_s, t_s)
            return True
        if s.flags.get("no_approach") and not t.flags.get("no_approach"):
            t.last_seen_s = max(t.last_seen_s, t_s)
            return True
        if t.flags.get("no_approach") and not s.flags.get("no_approach"):
            self.targets[key] = self._new(key, det, s, t_s)
            return True
        return False

    def _weight(self, s: Sighting) -> float:
        sigma = self.cfg.sigma_base_m + self.cfg.sigma_per_m * s.distance_m
        return (PARTIAL_WEIGHT if s.partial else 1.0) / (sigma * sigma)

    def _new(self, key: tuple[str, int], det: Detection, s: Sighting, t_s: float) -> Target:
        t = Target(
            key=key,
            label=s.label,
            track_id=det.id,
            first_seen_s=t_s,
            last_seen_s=t_s,
            **s.box_fields(),
        )
        t._w = 0.0
        t._sums = {}
        self._accumulate(t, s, 1.0)
        self._finish(t)
        log.info(
            "event=target_new label=%s source=%s key=%s x=%.2f y=%.2f",
            s.label,
            det.source,
            key[1],
            s.anchor.x,
            s.anchor.y,
        )
        return t

    def _accumulate(self, t: Target, s: Sighting, decay: float) -> None:
        w = self._weight(s)
        sums = t._sums
        for k in list(sums):
            sums[k] *= decay
        t._w = t._w * decay + w
        h = s.anchor.yaw
        if t.n_seen > 0 and sums and abs(wrap_angle(h - t.anchor.yaw)) > math.pi / 2:
            h = wrap_angle(h + math.pi)
        # Axis yaw: an undirected line, averaged as a doubled angle.
        ax2 = 2.0 * s.axis_yaw
        terms = {
            "ax": s.anchor.x,
            "ay": s.anchor.y,
            "hc": math.cos(h),
            "hs": math.sin(h),
            "cx": s.centre_xy[0],
            "cy": s.centre_xy[1],
            "l": s.length_m,
            "wd": s.width_m,
            "ht": s.height_m,
            "a2c": math.cos(ax2),
            "a2s": math.sin(ax2),
        }
        terms.update({f"v:{k}": v for k, v in s.values.items()})
        # Each value's own weight: a sighting may not measure every value (a desk's knee
        # width while its knee space runs out of the image).
        terms.update({f"w:{k}": 1.0 for k in s.values})
        for k, v in terms.items():
            sums[k] = sums.get(k, 0.0) + w * v
        t.flags.update(s.flags)
        if t.label == "door":
            _vote_door(t, s.flags)

    def _finish(self, t: Target) -> None:
        sums, w = t._sums, max(t._w, 1e-12)
        t.anchor = Pose2(sums["ax"] / w, sums["ay"] / w, math.atan2(sums["hs"], sums["hc"]))
        t.centre_xy = (sums["cx"] / w, sums["cy"] / w)
        t.length_m, t.width_m, t.height_m = sums["l"] / w, sums["wd"] / w, sums["ht"] / w
        t.axis_yaw = 0.5 * math.atan2(sums["a2s"], sums["a2c"])
        t.values = {
            k[2:]: v / max(sums.get(f"w:{k[2:]}", w), 1e-12)
            for k, v in sums.items()
            if k.startswith("v:")
        }

    def _fuse(self, t: Target, s: Sighting, t_s: float) -> None:
        decay = math.exp(-max(0.0, t_s - t.last_seen_s) / self.cfg.fusion_time_constant_s)
        self._accumulate(t, s, decay)
        t.n_seen += 1
        t.last_seen_s = max(t.last_seen_s, t_s)
        self._finish(t)

    def expire(self, now_s: float, keep: tuple[str, int] | None = None) -> None:
        """Forget targets not seen for target_memory_s (except `keep`, the active one)."""
        for key in [
            k
            for k, t in self.targets.items()
            if k != keep and now_s - t.last_seen_s > self.cfg.target_memory_s
        ]:
            log.info("event=target_forgotten label=%s key=%s", key[0], key[1])
            del self.targets[key]

    def clear(self) -> None:
        """Forget every target."""
        self.targets.clear()


def target_obstacle_points(target: Target, chair: ChairConfig, step_m: float = 0.05) -> np.ndarray:
    """Obstacle points (odom frame) standing for a tracked target's fused box (door: jambs).

    The camera sees only ahead: a door's jambs leave the view in the last metre before it,
    while the fused target is still known. A door is an obstacle but for its clear passage,
    centred on its anchor (an ajar leaf's side is blocked); a closed door is one whole.

    Args:
        target: a tracked target.
        chair: for the height of the points.
        step_m: spacing of the outline points, metres.

    Returns:
        (N, 3) points (x, y, height), odom frame.
    """
    opening, offset = None, 0.0
    if target.label == "door" and not target.flags.get("closed"):
        opening = target.values.get("opening_width_m")
        a = np.array([math.cos(target.axis_yaw), math.sin(target.axis_yaw)])
        d = np.array([target.anchor.x - target.centre_xy[0], target.anchor.y - target.centre_xy[1]])
        offset = float(d @ a)
    return _outline_points(
        target.label,
        target.centre_xy[0],
        target.centre_xy[1],
        target.length_m,
        target.width_m,
        target.height_m,
        target.axis_yaw,
        opening,
        chair,
        step_m,
        offset,
    )


def _outline_points(
    label: str,
    cx: float,
    cy: float,
    length: float,
    width: float,
    height: float,
    yaw: float,
    opening: float | None,
    chair: ChairConfig,
    step_m: float,
    offset: float = 0.0,
) -> np.ndarray:
    """The outline points of a box; a door's with its passage (`opening` wide, centred
    `offset` along the length axis) left out and at least 2 cm of frame kept on each side."""
    if not _finite(cx, cy, length, width, height, yaw, offset) or length <= 0 or width < 0:
        return np.zeros((0, 3))
    z = min(height, chair.height_m) - 0.01
    rects: list[tuple[float, float, float, float]] = []  # local x0, x1, y0, y1
    if label == "door" and opening is not None and opening > 0:
        lo = min(max(offset - opening / 2, -length / 2 + 0.02), length / 2 - 0.04)
        hi = max(min(offset + opening / 2, length / 2 - 0.02), lo + 0.02)
        rects += [
            (-length / 2, lo, -width / 2, width / 2),
            (hi, length / 2, -width / 2, width / 2),
        ]
    else:
        rects.append((-length / 2, length / 2, -width / 2, width / 2))
    out = []
    for x0, x1, y0, y1 in rects:
        nx = max(2, math.ceil((x1 - x0) / step_m) + 1)
        ny = max(2, math.ceil((y1 - y0) / step_m) + 1)
        xs, ys = np.linspace(x0, x1, nx), np.linspace(y0, y1, ny)
        out += [
            np.stack([xs, np.full(nx, y0)], 1),
            np.stack([xs, np.full(nx, y1)], 1),
            np.stack([np.full(ny, x0), ys], 1),
            np.stack([np.full(ny, x1), ys], 1),
        ]
    loc = np.concatenate(out)
    c, s = math.cos(yaw), math.sin(yaw)
    xy = np.stack([cx + c * loc[:, 0] - s * loc[:, 1], cy + s * loc[:, 0] + c * loc[:, 1]], 1)
    return np.concatenate([xy, np.full((xy.shape[0], 1), z)], 1)


def box_obstacle_points(det: Detection, chair: ChairConfig, step_m: float = 0.05) -> np.ndarray:
    """Obstacle points (base frame) standing for a detected 3D box: its outline.

    A door's box spans the whole frame, opening included: all but its clear passage (centred
    on the detection's approach pose) is an obstacle, a closed door's whole box.

    Args:
        det: a detection with base_position_m, base_yaw_deg and size_m.
        chair: for the height of the points (clipped below the chair height).
        step_m: spacing of the outline points, metres.

    Returns:
        (N, 3) points (x, y, height), metres; empty without a box.
    """
    if det.base_position_m is None or det.size_m is None or det.base_yaw_deg is None:
        return np.zeros((0, 3))
    cx, cy, _ = det.base_position_m
    length, width, height = det.size_m
    yaw = math.radians(det.base_yaw_deg)
    kind = target_kind(det) or det.label
    opening, offset = None, 0.0
    door = det.door if kind == "door" else None
    if door is not None and not (door.closed or door.state == "closed"):
        opening = door.opening_width_m
        if door.approach is not None:
            offset = (door.approach.x_m - cx) * math.cos(yaw) + (door.approach.y_m - cy) * math.sin(
                yaw
            )
    return _outline_points(kind, cx, cy, length, width, height, yaw, opening, chair, step_m, offset)
