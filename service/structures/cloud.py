"""The frame as the structure detectors see it: a strided, levelled, organized cloud."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from wheelchair_perception.schemas.frames import CameraIntrinsics

from ..vision3d.transforms import DOWN_AXIS, GROUND_AXES, LevelFrame


@dataclass
class LevelCloud:
    """An organized sample of one frame's depth in the level frame.

    Rows are sampled every `row_step` pixels and columns every `col_step` (finer in rows: a
    desk top seen from 3.5 m spans about seven image rows).

    Attributes:
        points: (R, C, 3) level-frame points, metres (NaN: no reading).
        rays: (R, C, 3) the samples' rays in the level frame, scaled to unit optical depth
            (a reading at depth z is z * ray).
        height: (R, C) height above the floor, metres (NaN: no reading).
        valid: (R, C) True where there is a reading.
        u: (C,) the full-image column of each sample column.
        v: (R,) the full-image row of each sample row.
        level: the level frame (its floor is known: `floor_y_m` is not None).
        image_size: (width, height) of the full image, pixels.
    """

    points: np.ndarray
    rays: np.ndarray
    height: np.ndarray
    valid: np.ndarray
    u: np.ndarray
    v: np.ndarray
    level: LevelFrame
    image_size: tuple[int, int]

    ground: np.ndarray
    """(R, C, 2) the points' ground-plane coordinates (level x right, z forward), metres."""
    range_m: np.ndarray
    """(R, C) the points' ground distance from the camera, metres."""
    _flat: tuple[np.ndarray, ...] | None = None

    def edge_rays_xz(self) -> np.ndarray:
        """(2, 2) ground directions of the image's first and last columns (mid-image row):
        the horizontal field of view."""
        mid = self.rays.shape[0] // 2
        return np.asarray(self.rays[mid, [0, -1]][:, list(GROUND_AXES)], dtype=np.float64)

    def flat(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The valid samples flattened once for every detector: (xz (N, 2), height (N,),
        range (N,), sampled row (N,))."""
        if self._flat is None:
            ok = self.valid
            self._flat = (self.ground[ok], self.height[ok], self.range_m[ok], np.nonzero(ok)[0])
        xz, h, rng, rows = self._flat
        return xz, h, rng, rows

    @classmethod
    def from_depth(
        cls,
        depth_m: np.ndarray,
        intrinsics: CameraIntrinsics,
        level: LevelFrame,
        *,
        row_step: int = 2,
        col_step: int = 4,
        min_depth_m: float = 0.4,
        max_depth_m: float = 6.0,
    ) -> LevelCloud | None:
        """Sample and level a depth frame; None when the floor is unknown (no mount, no fit).

        Args:
            depth_m: (H, W) depth, metres, NaN = no reading.
            intrinsics: the frame's CameraIntrinsics.
            level: the frame's level frame.
            row_step: row stride, pixels.
            col_step: column stride, pixels.
            min_depth_m: nearer readings are dropped (below the sensor's range), metres.
            max_depth_m: farther readings are dropped (too noisy), metres.
        """
        if level.floor_y_m is None:
            return None
        sub = depth_m[::row_step, ::col_step]
        sub = np.where((sub >= min_depth_m) & (sub <= max_depth_m), sub, np.nan)
        h, w = depth_m.shape
        u = np.arange(0, w, col_step)
        v = np.arange(0, h, row_step)
        ray = np.empty((*sub.shape, 3))
        ray[..., 0] = ((u - intrinsics.cx) / intrinsics.fx)[None, :]
        ray[..., 1] = ((v - intrinsics.cy) / intrinsics.fy)[:, None]
        ray[..., 2] = 1.0
        rays = ray @ level.rotation.T
        pts = rays * sub[..., None]
        height = level.floor_y_m - pts[..., DOWN_AXIS]
        ground = np.ascontiguousarray(pts[..., list(GROUND_AXES)])
        rng = np.hypot(ground[..., 0], ground[..., 1])
        return cls(pts, rays, height, np.isfinite(sub), u, v, level, (w, h), ground, rng)
