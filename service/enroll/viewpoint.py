"""Where the camera saw the object from: yaw and pitch from the tracked homography.

The tracker carries the object's quadrilateral from the first frame to the current one; the
homography between the two quadrilaterals is that of the object's dominant plane. Decomposed
with the intrinsics (Malis & Vargas, ``cv2.decomposeHomographyMat``) it gives the camera's
rotation R and translation t/d between the frames (``X_t = R X_0 + t``) and the plane's normal;
of the up to four solutions the one whose normal agrees best with the plane fitted to the first
frame's depth is kept, and the plane's distance d from the same fit scales t. The viewpoint is
then the direction from the object's centre to the camera, in the first frame's level frame:
yaw about the vertical, pitch in elevation, both relative to the first view. A pure pan of the
camera (t = 0) is therefore the same viewpoint, as it should be: it shows the same side.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

#: Fewest object points for the first frame's plane fit.
MIN_PLANE_POINTS = 30


@dataclass(frozen=True)
class Reference:
    """What the first frame gives: the object's plane and centre, camera frame 0 (metres).

    Attributes:
        normal: (3,) unit normal of the object's dominant plane, pointing away from the camera.
        distance_m: the plane's distance from the optical centre.
        centre: (3,) the object's centre (median of its points).
        level_rotation: (3, 3) p_level = R p_camera of frame 0.
    """

    normal: np.ndarray
    distance_m: float
    centre: np.ndarray
    level_rotation: np.ndarray


def reference_of(points_cam: np.ndarray, level_rotation: np.ndarray) -> Reference | None:
    """The first frame's plane (least squares over the object's points) and centre."""
    pts = np.asarray(points_cam, np.float64)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if pts.shape[0] < MIN_PLANE_POINTS:
        return None
    centre = np.median(pts, axis=0)
    _, _, vt = np.linalg.svd(pts - pts.mean(axis=0), full_matrices=False)
    n = vt[2]
    if float(n @ pts.mean(axis=0)) < 0:
        n = -n
    return Reference(n, float(n @ pts.mean(axis=0)), centre, np.asarray(level_rotation))


def _angles(direction_level: np.ndarray) -> tuple[float, float]:
    """(azimuth about the vertical, elevation) of a level-frame direction, degrees."""
    x, y, z = direction_level
    # 0: the camera straight in front of the object; positive: counter-clockwise seen from
    # above (the camera moved to its left round the object), the project's yaw convention.
    azimuth = math.degrees(math.atan2(-x, -z))
    elevation = math.degrees(math.atan2(-y, math.hypot(x, z)))  # level +y points down
    return azimuth, elevation


def viewpoint_deg(
    quad0: np.ndarray, quad: np.ndarray, camera_matrix: np.ndarray, ref: Reference
) -> tuple[float, float] | None:
    """(yaw, pitch) of the camera around the object, relative to the first view, degrees.

    Args:
        quad0: (4, 2) the object's quadrilateral in the first frame, pixels.
        quad: (4, 2) the tracked quadrilateral in this frame.
        camera_matrix: (3, 3) K.
        ref: the first frame's plane and centre.

    Returns:
        (yaw, pitch), or None when the homography cannot be decomposed.
    """
    H = cv2.getPerspectiveTransform(
        np.asarray(quad0, np.float32).reshape(4, 2), np.asarray(quad, np.float32).reshape(4, 2)
    )
    if H is None or not np.all(np.isfinite(H)):
        return None
    n_sol, rotations, translations, normals = cv2.decomposeHomographyMat(H, camera_matrix)
    if n_sol == 0:
        return None
    best = max(range(n_sol), key=lambda i: float(normals[i].ravel() @ ref.normal))
    R = rotations[best]
    t = translations[best].ravel() * ref.distance_m
    camera = -R.T @ t  # this frame's optical centre in frame 0, metres
    level = ref.level_rotation
    az0, el0 = _angles(level @ (-ref.centre))
    az, el = _angles(level @ (camera - ref.centre))
    yaw = (az - az0 + 180.0) % 360.0 - 180.0
    return yaw, el - el0
