"""Coordinate frames of the 3D module: camera optical, gravity-aligned level, chair base."""

from __future__ import annotations

import math

import numpy as np
from wheelchair_perception.schemas.frames import CameraIntrinsics, CameraMount

# The coordinate flips, defined once.
#
# Camera optical frame: +x right, +y down, +z forward (OpenCV / REP 103 "optical").
# Level frame: origin at the optical centre, axes of the optical frame with the tilt removed,
#   +x horizontal right, +y down along gravity, +z horizontal forward. The floor is y = +height.
#   Ground-plane coordinates are (x, z); counter-clockwise seen from above is x → z.
# Base frame (REP 103): +x forward, +y left, +z up, origin on the floor under the chair.

#: Rows: level axes (x right, y down, z forward) expressed in base axes.
LEVEL_FROM_BASE = np.array(
    [
        [0.0, -1.0, 0.0],
        [0.0, 0.0, -1.0],
        [1.0, 0.0, 0.0],
    ]
)
#: The vertical "up" unit vector in the level frame (level +y points down).
UP_LEVEL = np.array([0.0, -1.0, 0.0])
#: Indices of the horizontal ground-plane coordinates (x right, z forward) in the level frame.
GROUND_AXES = (0, 2)
#: Index of the vertical (down) coordinate in the level frame.
DOWN_AXIS = 1


def wrap_yaw_deg(yaw_deg: float) -> float:
    """Wrap an axis heading (a line, not a vector) to (-90, 90] degrees."""
    y = math.fmod(yaw_deg, 180.0)
    if y <= -90.0:
        y += 180.0
    elif y > 90.0:
        y -= 180.0
    return y


def kinect_sigma_z_m(z_m: float | np.ndarray) -> float | np.ndarray:
    """Kinect v1 axial depth noise, 1 sigma, metres: 0.0012 + 0.0019 (z - 0.4)^2."""
    return 0.0012 + 0.0019 * (np.asarray(z_m) - 0.4) ** 2


class LevelFrame:
    """The level (gravity-aligned) frame of one camera pose.

    Attributes:
        rotation: (3, 3) R such that p_level = R @ p_camera.
        floor_y_m: floor height along level +y (down), metres below the optical centre;
            None when the floor is unknown.
        camera_to_base: (4, 4) camera-to-base transform when the mount is known, else None.
        source: "mount", "floor_fit" or "identity".
    """

    __slots__ = ("camera_to_base", "floor_y_m", "rotation", "source")

    def __init__(
        self,
        rotation: np.ndarray,
        floor_y_m: float | None,
        camera_to_base: np.ndarray | None = None,
        source: str = "mount",
    ) -> None:
        self.rotation = np.asarray(rotation, dtype=np.float64)
        self.floor_y_m = floor_y_m
        self.camera_to_base = camera_to_base
        self.source = source

    @classmethod
    def from_mount(cls, mount: CameraMount) -> LevelFrame:
        """Level frame from the camera-to-base transform (tilt; floor at the mount height)."""
        t_bc = mount.camera_to_base()
        rotation = LEVEL_FROM_BASE @ t_bc[:3, :3]
        # The floor is base z = 0; level y = -(z_base - z_camera).
        return cls(rotation, float(t_bc[2, 3]), t_bc, "mount")

    @classmethod
    def from_floor_plane(cls, plane_cam: np.ndarray) -> LevelFrame:
        """Level frame from a floor plane n·p + d = 0 in the camera frame (n toward the camera)."""
        n = np.asarray(plane_cam[:3], dtype=np.float64)
        d = float(plane_cam[3])
        norm = float(np.linalg.norm(n))
        n, d = n / norm, d / norm
        if d < 0:  # the optical centre must be on the positive (upper) side
            n, d = -n, -d
        y_axis = -n
        x_axis = np.array([1.0, 0.0, 0.0]) - y_axis[0] * y_axis
        x_axis /= np.linalg.norm(x_axis)
        z_axis = np.cross(x_axis, y_axis)
        return cls(np.vstack([x_axis, y_axis, z_axis]), d, None, "floor_fit")

    @classmethod
    def identity(cls) -> LevelFrame:
        """No mount and no floor: assume an untilted camera and an unknown floor."""
        return cls(np.eye(3), None, None, "identity")

    def to_level(self, points_cam: np.ndarray) -> np.ndarray:
        """(N, 3) camera-frame points → (N, 3) level-frame points, metres."""
        return np.asarray(points_cam, dtype=np.float64) @ self.rotation.T

    def to_camera(self, points_level: np.ndarray) -> np.ndarray:
        """(N, 3) level-frame points → (N, 3) camera-frame points, metres."""
        return np.asarray(points_level, dtype=np.float64) @ self.rotation

    def to_base(self, points_level: np.ndarray) -> np.ndarray | None:
        """(N, 3) level-frame points → (N, 3) base-frame points, or None without a mount."""
        if self.camera_to_base is None:
            return None
        p_cam = self.to_camera(points_level)
        return p_cam @ self.camera_to_base[:3, :3].T + self.camera_to_base[:3, 3]

    def from_base(self, points_base: np.ndarray) -> np.ndarray | None:
        """(N, 3) base-frame points → (N, 3) level-frame points, or None without a mount."""
        if self.camera_to_base is None:
            return None
        r, t = self.camera_to_base[:3, :3], self.camera_to_base[:3, 3]
        return self.to_level((np.asarray(points_base, np.float64).reshape(-1, 3) - t) @ r)

    def base_yaw_deg(self, direction_level: np.ndarray) -> float | None:
        """Heading in the base frame of a horizontal level-frame direction, wrapped (-90, 90]."""
        if self.camera_to_base is None:
            return None
        d_cam = self.rotation.T @ np.asarray(direction_level, dtype=np.float64)
        d_base = self.camera_to_base[:3, :3] @ d_cam
        return wrap_yaw_deg(math.degrees(math.atan2(d_base[1], d_base[0])))


def level_yaw_deg(direction_level: np.ndarray) -> float:
    """Heading of a level-frame direction from +x (right) toward +z (forward), wrapped (-90, 90]."""
    gx, gz = GROUND_AXES
    return wrap_yaw_deg(math.degrees(math.atan2(direction_level[gz], direction_level[gx])))


def backproject(
    depth_m: np.ndarray, intrinsics: CameraIntrinsics, u0: int = 0, v0: int = 0, step: int = 1
) -> np.ndarray:
    """Organized back-projection of a depth crop.

    Args:
        depth_m: (H, W) depth in metres (NaN = no reading) of a crop whose top-left pixel is
            (u0, v0) in the full image, sampled every `step` pixels.
        intrinsics: pinhole intrinsics of the full image.
        u0: column of the crop's first pixel.
        v0: row of the crop's first pixel.
        step: pixel stride of the crop.

    Returns:
        (H, W, 3) camera-frame points, metres (NaN where there is no depth).
    """
    h, w = depth_m.shape
    xu = (np.arange(w) * step + u0 - intrinsics.cx) / intrinsics.fx
    yv = (np.arange(h) * step + v0 - intrinsics.cy) / intrinsics.fy
    z = depth_m.astype(np.float64, copy=False)
    out = np.empty((h, w, 3), dtype=np.float64)
    out[..., 0] = z * xu[None, :]
    out[..., 1] = z * yv[:, None]
    out[..., 2] = z
    return out


def backproject_pixels(
    depth: np.ndarray, intrinsics: CameraIntrinsics, px: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Scattered pixels back-projected with the depth read at their nearest pixel.

    Args:
        depth: (H, W) depth, metres (floats) or raw sensor units (integers, 1/depth_scale m);
            0, negative or NaN = no reading.
        intrinsics: pinhole intrinsics of the image.
        px: (N, 2) pixels (u, v); the ray goes through them as given (sub-pixel or not).

    Returns:
        (M, 3) camera-frame points, metres, and the (N,) mask of the pixels they come from
        (inside the image, finite, with a reading).
    """
    px = np.asarray(px, np.float64).reshape(-1, 2)
    h, w = depth.shape[:2]
    ok = np.isfinite(px).all(axis=1)
    u = np.rint(np.where(ok, px[:, 0], -1)).astype(np.int64)
    v = np.rint(np.where(ok, px[:, 1], -1)).astype(np.int64)
    ok &= (u >= 0) & (u < w) & (v >= 0) & (v < h)
    z = np.zeros(len(px))
    z[ok] = depth[v[ok], u[ok]]
    if np.issubdtype(depth.dtype, np.integer):
        z /= float(intrinsics.depth_scale)
    ok &= np.isfinite(z) & (z > 0)
    q, zq = px[ok], z[ok]
    cam = np.stack(
        [
            (q[:, 0] - intrinsics.cx) / intrinsics.fx * zq,
            (q[:, 1] - intrinsics.cy) / intrinsics.fy * zq,
            zq,
        ],
        axis=1,
    )
    return cam, ok


def project(points_cam: np.ndarray, intrinsics: CameraIntrinsics) -> np.ndarray:
    """(N, 3) camera-frame points → (N, 2) pixel coordinates (u, v)."""
    p = np.asarray(points_cam, dtype=np.float64)
    z = p[:, 2]
    return np.stack(
        [intrinsics.fx * p[:, 0] / z + intrinsics.cx, intrinsics.fy * p[:, 1] / z + intrinsics.cy],
        axis=1,
    )
