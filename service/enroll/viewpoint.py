"""Where the camera saw the object from: yaw and pitch from the tracked homography.

The tracker carries the object's quadrilateral from the first frame to the current one; the
homography between the two quadrilaterals is that of the object's dominant plane,
``K⁻¹ H K ∝ R + t nᵀ / d`` (``X_t = R X_0 + t``) for the plane ``n·X = d`` of the first frame.
The plane is known from the first frame's depth (least squares over the object's points), so
the decomposition needs no choice between solutions: on the plane's own directions ``u ⟂ n``
the homography is the rotation up to scale (``K⁻¹ H K u = λ R u``), R is the nearest rotation
to what it does to two such directions (orthogonal Procrustes), and ``t/d = (K⁻¹ H K / λ − R) n``
(OpenCV's ``decomposeHomographyMat`` was tried first: it returns NaN on some exact
homographies, and four solutions to choose from). The viewpoint is then the direction from the
object's centre to the camera, in the first frame's level frame: yaw about the vertical
(counter-clockwise seen from above) and pitch in elevation, both relative to the first view. A
pure pan of the camera (t = 0) is therefore the same viewpoint, as it should be: it shows the
same side.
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


def _plane_pose(
    H: np.ndarray, camera_matrix: np.ndarray, normal: np.ndarray, centre_px: np.ndarray
) -> tuple[np.ndarray, np.ndarray] | None:
    """(R, t/d) of a plane homography whose plane normal is known (see the module)."""
    Hn = np.linalg.inv(camera_matrix) @ H @ camera_matrix
    # H's scale is arbitrary, its sign too: the plane's centre must stay in front (w > 0).
    if float((H @ np.array([centre_px[0], centre_px[1], 1.0]))[2]) < 0:
        Hn = -Hn
    n = normal / np.linalg.norm(normal)
    helper = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u1 = np.cross(n, helper)
    u1 /= np.linalg.norm(u1)
    u2 = np.cross(n, u1)  # u1 × u2 = n
    a1, a2 = Hn @ u1, Hn @ u2
    lam = 0.5 * (float(np.linalg.norm(a1)) + float(np.linalg.norm(a2)))
    if not np.isfinite(lam) or lam <= 1e-9:
        return None
    A = np.column_stack([a1 / lam, a2 / lam, np.cross(a1, a2) / lam**2])
    B = np.column_stack([u1, u2, n])
    U, _, Vt = np.linalg.svd(A @ B.T)
    R = U @ np.diag([1.0, 1.0, float(np.linalg.det(U @ Vt))]) @ Vt
    t_over_d = (Hn / lam - R) @ n
    if not np.all(np.isfinite(R)) or not np.all(np.isfinite(t_over_d)):
        return None
    return R, t_over_d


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
    q0 = np.asarray(quad0, np.float32).reshape(4, 2)
    H = cv2.getPerspectiveTransform(q0, np.asarray(quad, np.float32).reshape(4, 2))
    if H is None or not np.all(np.isfinite(H)):
        return None
    pose = _plane_pose(H, camera_matrix, ref.normal, q0.mean(axis=0))
    if pose is None:
        return None
    R, t_over_d = pose
    camera = -R.T @ (t_over_d * ref.distance_m)  # this frame's optical centre in frame 0, m
    level = ref.level_rotation
    az0, el0 = _angles(level @ (-ref.centre))
    az, el = _angles(level @ (camera - ref.centre))
    yaw = (az - az0 + 180.0) % 360.0 - 180.0
    return yaw, el - el0
