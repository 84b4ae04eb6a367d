"""What a render returns: per-object ground truth and the result images; chair poses."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from wheelchair_perception.schemas.frames import CameraIntrinsics, CameraMount, RgbdFrame

from .mesh import pose_matrix

ChairPose = tuple[float, float, float]
"""Chair (base) pose on the floor: (x_m, y_m, yaw_rad) in the world frame."""


def wrap_axis_deg(angle_deg: float) -> float:
    """Wrap the heading of an (undirected) axis to (-90, 90] degrees."""
    return float(90.0 - ((90.0 - angle_deg) % 180.0))


def chair_to_world(chair_pose: ChairPose) -> np.ndarray:
    """4x4 transform taking base-frame points to the world for a chair pose (x, y, yaw)."""
    x, y, yaw = chair_pose
    return pose_matrix(float(x), float(y), float(yaw))


def chair_pose_of(world_from_base: np.ndarray) -> ChairPose:
    """The chair pose (x, y, yaw) of a base-to-world transform (yaw of the base's +x axis)."""
    fwd = world_from_base[:3, 0]
    return (
        float(world_from_base[0, 3]),
        float(world_from_base[1, 3]),
        math.atan2(float(fwd[1]), float(fwd[0])),
    )


def _axis_yaw_deg(reference_xy: np.ndarray, heading_rad: float) -> float:
    """Heading of an axis relative to a horizontal reference direction, CCW about up, wrapped."""
    ref = math.atan2(float(reference_xy[1]), float(reference_xy[0]))
    return wrap_axis_deg(math.degrees(heading_rad - ref))


@dataclass
class GroundTruthObject:
    """Ground truth of one object in one rendered frame.

    Attributes:
        label: class name.
        instance_id: value of this object's pixels in `RenderResult.instance_ids`.
        center_cam: (3,) box centre, camera optical frame, metres.
        size_lwh: (length, width, height), metres, length >= width.
        yaw_deg: heading of the box's length axis relative to the camera's horizontal right
            axis, CCW seen from above, wrapped to (-90, 90]; 0 = parallel to the image rows.
        corners_cam: (8, 3) box corners, camera frame, metres: bottom 4 CCW seen from above
            (starting at the object's front-left), then the top 4 in the same order.
        center_base: (3,) box centre in the chair's base frame, metres.
        yaw_base_deg: the same yaw measured from the base -y axis (equals yaw_deg without
            camera roll).
        corners_px: (4, 2) TL, TR, BR, BL of the axis-aligned rectangle around
            projected_corners_px, pixels (not clipped to the image).
        projected_corners_px: (8, 2) corners_cam projected through K, pixels.
        visible_fraction: pixels where the object is the first hit / pixels it covers when
            rendered alone (both counted inside the image).
        distance_m: camera optical centre to the nearest box corner, metres.
        affordance: class ground truth (door: opening_width_m …; desk: knee_height_m,
            knee_width_m …; bed: free_side, free_space_m …).
        visible_px: pixels where the object is the first hit.
        alone_px: pixels the object covers when rendered alone.
        in_front: every box corner is in front of the camera (z > 0); when False the
            projected corners are not meaningful.
        truncated: some box corner projects outside the image (or lies behind the camera).
    """

    label: str
    instance_id: int
    center_cam: np.ndarray
    size_lwh: tuple[float, float, float]
    yaw_deg: float
    corners_cam: np.ndarray
    center_base: np.ndarray
    yaw_base_deg: float
    corners_px: np.ndarray
    projected_corners_px: np.ndarray
    visible_fraction: float
    distance_m: float
    affordance: dict[str, Any] = field(default_factory=dict)
    visible_px: int = 0
    alone_px: int = 0
    in_front: bool = True
    truncated: bool = False

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (arrays as nested lists)."""
        out: dict[str, Any] = {}
        for k, v in self.__dict__.items():
            if isinstance(v, np.ndarray):
                out[k] = v.tolist()
            elif isinstance(v, tuple):
                out[k] = [float(x) for x in v]
            elif isinstance(v, dict):
                out[k] = dict(v)
            else:
                out[k] = v
        return out

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> GroundTruthObject:
        """Inverse of to_dict."""
        arrays = ("center_cam", "corners_cam", "center_base", "corners_px", "projected_corners_px")
        kw = dict(d)
        for k in arrays:
            kw[k] = np.asarray(kw[k], dtype=np.float64)
        kw["size_lwh"] = tuple(float(x) for x in kw["size_lwh"])
        return cls(**kw)


@dataclass
class RenderResult:
    """One rendered RGB-D frame with its ground truth.

    Attributes:
        color: (H, W, 3) uint8 BGR.
        depth: (H, W) uint16 depth in 1/depth_scale m (millimetres), with sensor noise; 0 = no
            reading.
        depth_clean_m: (H, W) float32 exact depth along the optical axis, metres; NaN = no hit.
        instance_ids: (H, W) int32 id of the first-hit object per pixel; 0 = room / nothing.
        objects: ground truth of the objects (at least partly) in view.
        chair_pose: (x_m, y_m, yaw_rad) the frame was rendered from.
        intrinsics: camera intrinsics.
        mount: camera mount (camera-to-base transform).
        world_from_camera: 4x4 camera-to-world transform.
    """

    color: np.ndarray
    depth: np.ndarray
    depth_clean_m: np.ndarray
    instance_ids: np.ndarray
    objects: list[GroundTruthObject]
    chair_pose: ChairPose
    intrinsics: CameraIntrinsics
    mount: CameraMount
    world_from_camera: np.ndarray

    def frame(self, seq: int, stamp_ns: int, robot: str = "jiaolong") -> RgbdFrame:
        """This render as a wire RgbdFrame (mount included)."""
        return RgbdFrame.from_arrays(
            self.color,
            self.depth,
            self.intrinsics,
            seq=seq,
            stamp_ns=stamp_ns,
            robot=robot,
            mount=self.mount,
        )

    def object(self, label: str) -> GroundTruthObject | None:
        """The first ground-truth object with that label, or None."""
        return next((o for o in self.objects if o.label == label), None)
