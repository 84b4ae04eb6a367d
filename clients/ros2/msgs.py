"""DetectionSet → ``vision_msgs/Detection3DArray``, and the default ROS 2 topic names.

One ``Detection3D`` per detection that has a 3D box (a detection with only its 2D part, a
``reason``, has no box to give and is left out):

- ``bbox.center``: the box centre, its orientation the box's axes (x along the length, y along
  the width, z up), ``bbox.size`` = (length, width, height), metres;
- ``results[0].hypothesis``: ``class_id`` = the label, ``score``; ``results[0].pose`` = the
  centre again, with the covariance below;
- ``id``: the track id as a decimal string (empty when untracked, id 0);
- ``header``: the DetectionSet's stamp and frame.

Covariance (row-major 6x6, x y z then rotations about x y z of the header's frame): the depth
noise ``uncertainty_m`` (σ, the Kinect model at the object's distance) on each position axis
(the axial noise is the largest of a depth camera's errors, so it bounds the lateral ones too),
and for each rotation the angle σ moves an edge's two ends by (σ√2 over the edge): the heading
(about the vertical) over the length, the tilts over the height. A detection without
``uncertainty_m`` gets −1 in the first cell, "unknown" as in ``sensor_msgs/Imu``.

In the camera frame (``camera_optical``: x right, y down, z forward) the orientation comes from
the box's eight corners, so it holds the camera's tilt; in the base frame (``base_link``, REP
103: x forward, y left, z up) from ``base_position_m`` and ``base_yaw_deg``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from wheelchair_perception.plumbing.ros2msgs import header, msg_type, quaternion
from wheelchair_perception.schemas.detections import Detection, DetectionSet

#: Default topics (a ROS 2 user remaps them, or sets the bridge's namespace).
DETECTIONS_TOPIC = "/wheelchair/perception/detections3d"
BASE_DETECTIONS_TOPIC = "/wheelchair/perception/detections3d_base"
COLOR_TOPIC = "/wheelchair/camera/color/image_raw"
COLOR_INFO_TOPIC = "/wheelchair/camera/color/camera_info"
DEPTH_TOPIC = "/wheelchair/camera/depth_registered/image_raw"
DEPTH_INFO_TOPIC = "/wheelchair/camera/depth_registered/camera_info"
BASE_FRAME = "base_link"


def box_axes_camera(det: Detection) -> np.ndarray | None:
    """(3, 3) columns: the box's length, width and up axes in the camera frame, from its corners.

    Corners are the bottom four counter-clockwise seen from above (−L−W, +L−W, +L+W, −L+W),
    then the top four. None without corners or with a degenerate box.
    """
    if det.corners_m is None:
        return None
    c = np.asarray(det.corners_m, dtype=np.float64)
    axes = np.stack([c[1] - c[0], c[3] - c[0], c[4] - c[0]], axis=1)
    norms = np.linalg.norm(axes, axis=0)
    if np.any(norms < 1e-9):
        return None
    axes = axes / norms
    # Orthonormalise (Gram-Schmidt from the up axis, which the level frame gives exactly).
    up = axes[:, 2]
    length = axes[:, 0] - up * float(up @ axes[:, 0])
    length /= max(float(np.linalg.norm(length)), 1e-12)
    width = np.cross(up, length)
    return np.stack([length, width, up], axis=1)


def _covariance(det: Detection) -> np.ndarray:
    """The 6x6 pose covariance (row-major, 36 values) of the module docstring."""
    cov = np.zeros(36)
    sigma = det.uncertainty_m
    if sigma is None:
        cov[0] = -1.0
        return cov
    var = float(sigma) ** 2
    cov[0] = cov[7] = cov[14] = var
    length, _width, height = det.size_m if det.size_m is not None else (0.0, 0.0, 0.0)
    heading = math.atan2(math.sqrt(2.0) * sigma, max(length, 1e-3)) ** 2
    tilt = math.atan2(math.sqrt(2.0) * sigma, max(height, 1e-3)) ** 2
    # Rotations about x, y, z of the frame: which of them is the heading depends on the frame.
    cov[21], cov[28], cov[35] = tilt, tilt, heading
    return cov


def _pose(position: Any, quat: tuple[float, float, float, float]) -> Any:
    point_t, quat_t = msg_type("geometry_msgs/msg/Point"), msg_type("geometry_msgs/msg/Quaternion")
    x, y, z, w = quat
    return msg_type("geometry_msgs/msg/Pose")(
        position=point_t(x=float(position[0]), y=float(position[1]), z=float(position[2])),
        orientation=quat_t(x=x, y=y, z=z, w=w),
    )


def _detection3d(det: Detection, hdr: Any, pose: Any, cov: np.ndarray) -> Any:
    assert det.size_m is not None
    hyp = msg_type("vision_msgs/msg/ObjectHypothesis")(class_id=det.label, score=float(det.score))
    with_pose = msg_type("vision_msgs/msg/ObjectHypothesisWithPose")(
        hypothesis=hyp,
        pose=msg_type("geometry_msgs/msg/PoseWithCovariance")(pose=pose, covariance=cov),
    )
    size = msg_type("geometry_msgs/msg/Vector3")(
        x=float(det.size_m[0]), y=float(det.size_m[1]), z=float(det.size_m[2])
    )
    return msg_type("vision_msgs/msg/Detection3D")(
        header=hdr,
        results=[with_pose],
        bbox=msg_type("vision_msgs/msg/BoundingBox3D")(center=pose, size=size),
        id=str(det.id) if det.id else "",
    )


def _camera_pose(det: Detection) -> Any | None:
    if det.center_m is None or det.size_m is None:
        return None
    axes = box_axes_camera(det)
    if axes is None and det.yaw_deg is not None:
        # No corners: the heading from the camera's +x toward +z, about its up axis (−y); a
        # level camera assumed.
        t = math.radians(det.yaw_deg)
        length, up = np.array([math.cos(t), 0.0, math.sin(t)]), np.array([0.0, -1.0, 0.0])
        axes = np.stack([length, np.cross(up, length), up], axis=1)
    quat = quaternion(axes) if axes is not None else (0.0, 0.0, 0.0, 1.0)
    return _pose(det.center_m, quat)


def _camera_covariance(det: Detection) -> np.ndarray:
    """The covariance in the camera frame: there the heading is a rotation about y (down)."""
    cov = _covariance(det)
    if cov[0] >= 0:
        cov[28], cov[35] = cov[35], cov[28]
    return cov


def detection3d_array(ds: DetectionSet, frame_id: str | None = None) -> tuple[Any, int]:
    """The camera-frame Detection3DArray of ``ds``, and how many detections had no box.

    Args:
        ds: the detections of one frame.
        frame_id: the header's frame (default: the set's own, ``camera_optical``).
    """
    hdr = header(ds.stamp_ns, frame_id or ds.frame_id)
    out, skipped = [], 0
    for det in ds.detections:
        pose = _camera_pose(det)
        if pose is None:
            skipped += 1
            continue
        out.append(_detection3d(det, hdr, pose, _camera_covariance(det)))
    return msg_type("vision_msgs/msg/Detection3DArray")(header=hdr, detections=out), skipped


def base_detection3d_array(ds: DetectionSet, frame_id: str = BASE_FRAME) -> tuple[Any, int]:
    """The base-frame Detection3DArray of ``ds`` (detections with ``base_position_m``; the
    others, without a known camera mount or box, are counted as skipped)."""
    hdr = header(ds.stamp_ns, frame_id)
    out, skipped = [], 0
    for det in ds.detections:
        if det.base_position_m is None or det.size_m is None:
            skipped += 1
            continue
        half = math.radians(det.base_yaw_deg or 0.0) / 2.0
        pose = _pose(det.base_position_m, (0.0, 0.0, math.sin(half), math.cos(half)))
        out.append(_detection3d(det, hdr, pose, _covariance(det)))
    return msg_type("vision_msgs/msg/Detection3DArray")(header=hdr, detections=out), skipped
