"""Detections of the closed-loop simulation: the source protocol, ground truth with noise."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from wheelchair_perception.clients.controller.config import ChairConfig
from wheelchair_perception.clients.controller.geometry import (
    Pose2,
    oriented_rectangle,
)
from wheelchair_perception.schemas.detections import (
    BedInfo,
    DeskInfo,
    Detection,
    DetectionSet,
    DoorInfo,
    Pose2D,
)
from wheelchair_perception.schemas.frames import CameraIntrinsics

from .sim_world import SimCamera, SimWorld, TruthObject

# --------------------------------------------------------------------------------------------
# Detections
# --------------------------------------------------------------------------------------------


class DetectionSource(Protocol):
    """Where the simulation's detections come from (ground truth now; the service later)."""

    def reset(self, world: SimWorld, seed: int) -> None:
        """Start a trial in `world`."""

    def detect(self, pose: Pose2, stamp_ns: int, seq: int) -> DetectionSet:
        """The DetectionSet of a frame captured at `pose`."""


@dataclass(frozen=True)
class DetectionNoise:
    """Noise of the ground-truth detections.

    Attributes:
        position_m: 1-sigma centre noise at 0 m, metres (each axis).
        position_per_m: ... growing by this per metre of distance.
        yaw_deg: 1-sigma yaw noise, degrees.
        size_m: 1-sigma size noise, metres.
        affordance_m: 1-sigma noise of measured widths and heights, metres.
        bias_range: 1-sigma per-trial range scale error (a calibration bias), fraction.
        bias_bearing_deg: 1-sigma per-trial bearing error, degrees.
        bias_yaw_deg: 1-sigma per-trial yaw error, degrees.
        miss_probability: chance a visible object is not detected in a frame.
    """

    position_m: float = 0.015
    position_per_m: float = 0.01
    yaw_deg: float = 2.0
    size_m: float = 0.01
    affordance_m: float = 0.01
    bias_range: float = 0.01
    bias_bearing_deg: float = 0.3
    bias_yaw_deg: float = 0.5
    miss_probability: float = 0.05


def wrap_axis_deg(a: float) -> float:
    """Wrap an axis heading to (-90, 90] degrees."""
    return float(90.0 - ((90.0 - a) % 180.0))


class GroundTruthDetections:
    """Detections from the scene's ground truth: field of view, range, noise, misses.

    An object is detected when at least `min_visible` of its horizontal angular extent lies in
    the horizontal field of view, the camera's vertical field of view reaches its height band
    at its distance, and its nearest corner is between min and max range.

    Args:
        chair: chair geometry (required widths in the affordances).
        camera: camera geometry.
        noise: noise model.
        min_visible: fraction of the object's horizontal extent that must be in view.
    """

    def __init__(
        self,
        chair: ChairConfig,
        camera: SimCamera | None = None,
        noise: DetectionNoise | None = None,
        min_visible: float = 0.9,
    ) -> None:
        self.chair = chair
        self.camera = camera or SimCamera()
        self.noise = noise or DetectionNoise()
        self.min_visible = min_visible
        self.world: SimWorld | None = None
        self.rng = np.random.default_rng(0)
        self._bias = (0.0, 0.0, 0.0)
        self.intrinsics = CameraIntrinsics.kinect_v1()

    def reset(self, world: SimWorld, seed: int) -> None:
        self.world = world
        self.rng = np.random.default_rng([seed, 4242])
        n = self.noise
        self._bias = (
            float(self.rng.normal(0, n.bias_range)),
            math.radians(float(self.rng.normal(0, n.bias_bearing_deg))),
            math.radians(float(self.rng.normal(0, n.bias_yaw_deg))),
        )

    def visible(self, obj: TruthObject, pose: Pose2) -> bool:
        """Whether the object is in the camera's view from `pose`."""
        cam = self.camera
        o = np.array(cam.origin(pose))
        heading = Pose2(float(o[0]), float(o[1]), pose.yaw)
        loc = heading.to_local(obj.polygon())
        if np.any(loc[:, 0] <= 0.05):
            return False
        ang = np.arctan2(loc[:, 1], loc[:, 0])
        lo, hi = float(ang.min()), float(ang.max())
        half = math.radians(cam.hfov_deg / 2)
        overlap = max(0.0, min(hi, half) - max(lo, -half))
        if hi - lo <= 0 or overlap / (hi - lo) < self.min_visible:
            return False
        near = float(np.min(np.hypot(loc[:, 0], loc[:, 1])))
        centre = float(np.hypot(*heading.to_local(np.array([obj.center_xy]))[0]))
        if near < cam.min_range_m or centre > cam.max_range_m:
            return False
        tilt = math.radians(cam.mount.tilt_deg)
        vh = math.radians(cam.vfov_deg / 2)
        low = cam.mount.height_m - near * math.tan(tilt + vh)
        top = cam.mount.height_m + near * math.tan(vh - tilt)
        return low < obj.size_lwh[2] and top > 0.0

    def _pixels(self, corners_base: np.ndarray) -> list[tuple[float, float]]:
        t = np.linalg.inv(self.camera.mount.camera_to_base())
        pc = corners_base @ t[:3, :3].T + t[:3, 3]
        z = np.maximum(pc[:, 2], 0.05)
        k = self.intrinsics
        u = k.fx * pc[:, 0] / z + k.cx
        v = k.fy * pc[:, 1] / z + k.cy
        u0, u1, v0, v1 = float(u.min()), float(u.max()), float(v.min()), float(v.max())
        return [(u0, v0), (u1, v0), (u1, v1), (u0, v1)]

    def _detection(self, obj: TruthObject, pose: Pose2) -> Detection:
        n, rng = self.noise, self.rng
        scale, bearing, yaw_bias = self._bias
        c_loc = pose.to_local(np.array([obj.center_xy]))[0]
        cam = np.array([self.camera.mount.x_m, self.camera.mount.y_m])
        rel = c_loc - cam
        r, b = float(np.hypot(*rel)), math.atan2(rel[1], rel[0])
        r *= 1.0 + scale
        b += bearing
        sigma = n.position_m + n.position_per_m * r
        cx = cam[0] + r * math.cos(b) + float(rng.normal(0, sigma))
        cy = cam[1] + r * math.sin(b) + float(rng.normal(0, sigma))
        yaw_w = obj.yaw + yaw_bias + math.radians(float(rng.normal(0, n.yaw_deg)))
        yaw_b = wrap_axis_deg(math.degrees(yaw_w - pose.yaw))
        length, width, height = (
            max(0.01, s + float(rng.normal(0, n.size_m))) for s in obj.size_lwh
        )
        # The anchor's offset from the box centre is carried by the approach pose, measured
        # with the same noise as the box itself.
        moved = Pose2(cx, cy, 0.0)

        def to_noisy_base(p_world: Pose2) -> Pose2D:
            p = pose.inverse().compose(p_world)
            dx, dy = p.x - c_loc[0], p.y - c_loc[1]
            return Pose2D(
                x_m=moved.x + dx, y_m=moved.y + dy, yaw_deg=math.degrees(p.yaw + yaw_bias)
            )

        corners = np.array(oriented_rectangle((cx, cy), length, width, math.radians(yaw_b)))
        corners3 = np.concatenate([np.c_[corners, np.zeros(4)], np.c_[corners, np.full(4, height)]])
        kw: dict[str, Any] = {}
        aff = obj.affordance
        need_w = self.chair.required_width_m
        if obj.label == "door":
            # The clear width as the service reports it: what an ajar leaf leaves, a closed
            # door's frame inner width (schemas.detections.DoorInfo).
            state = str(aff.get("state", "open"))
            clear = float(aff.get("clear_width_m", aff["opening_width_m"]))
            closed = state == "closed"
            w = float(aff["opening_width_m"]) if closed else clear
            w = max(0.0, w + float(rng.normal(0, n.affordance_m)))
            passable = not closed and w >= need_w
            app = obj.anchor.forward(-1.0)  # the passage's centre line
            kw["door"] = DoorInfo(
                opening_width_m=w,
                required_width_m=need_w,
                closed=closed,
                passable=passable,
                approach=to_noisy_base(app),
                state=state,  # type: ignore[arg-type]
                reason=None if passable else ("closed" if closed else "too_narrow"),
            )
        elif obj.label == "desk":
            kh = float(aff["knee_height_m"]) + float(rng.normal(0, n.affordance_m))
            kwid = float(aff["knee_width_m"]) + float(rng.normal(0, n.affordance_m))
            app = obj.anchor.forward(-(self.chair.length_m / 2 + 0.05))
            kw["desk"] = DeskInfo(
                knee_height_m=kh,
                knee_width_m=kwid,
                required_height_m=self.chair.knee_height_m,
                required_width_m=need_w,
                dockable=kh >= self.chair.knee_height_m and kwid >= need_w,
                approach=to_noisy_base(app),
            )
        elif obj.label == "bed":
            space = float(aff.get("free_space_m", 0.0))
            kw["bed"] = BedInfo(
                free_side=str(aff.get("free_side", "none")),
                free_space_m=space,
                accostable=space >= need_w,
                approach=to_noisy_base(obj.anchor),
            )
        dist = max(0.0, r - 0.5 * min(length, width))
        return Detection(
            id=obj.instance_id,
            label=obj.label,
            score=0.9,
            corners_px=self._pixels(corners3),
            size_m=(length, width, height),
            base_position_m=(cx, cy, height / 2),
            base_yaw_deg=yaw_b,
            distance_m=dist,
            **kw,
        )

    def detect(self, pose: Pose2, stamp_ns: int, seq: int) -> DetectionSet:
        assert self.world is not None, "reset() first"
        dets = []
        for obj in self.world.objects:
            if not self.visible(obj, pose):
                continue
            if self.rng.random() < self.noise.miss_probability:
                continue
            dets.append(self._detection(obj, pose))
        return DetectionSet(seq=seq, stamp_ns=stamp_ns, published_ns=stamp_ns, detections=dets)
