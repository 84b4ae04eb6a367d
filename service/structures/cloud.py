"""The frame as the structure detectors see it: a strided, levelled, organized cloud."""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

import numpy as np
from wheelchair_perception.schemas.frames import CameraIntrinsics

from ..vision3d.transforms import DOWN_AXIS, GROUND_AXES, LevelFrame

# The sampled rays of one camera pose: with a mount the level rotation is the same every
# frame, so the (R, C, 3) rotation of the rays (a third of the cloud's cost) is done once.
_RAYS: dict[tuple[object, ...], tuple[np.ndarray, ...]] = {}
_RAYS_LOCK = threading.Lock()
_RAYS_MAX = 4  # ~1.8 MB each; a mounted camera needs one


def _sample_rays(
    intrinsics: CameraIntrinsics,
    level: LevelFrame,
    shape: tuple[int, int],
    row_step: int,
    col_step: int,
) -> tuple[np.ndarray, ...]:
    """(rays (R, C, 3), their x, down and z components (R, C) each, contiguous): the level-
    frame rays of the sampled pixels at unit optical depth, cached per pose (read-only)."""
    key = (
        shape,
        row_step,
        col_step,
        intrinsics.fx,
        intrinsics.fy,
        intrinsics.cx,
        intrinsics.cy,
        level.rotation.tobytes(),
    )
    got = _RAYS.get(key)
    if got is not None:
        return got
    u = np.arange(0, shape[1] * col_step, col_step)
    v = np.arange(0, shape[0] * row_step, row_step)
    ray = np.empty((*shape, 3))
    ray[..., 0] = ((u - intrinsics.cx) / intrinsics.fx)[None, :]
    ray[..., 1] = ((v - intrinsics.cy) / intrinsics.fy)[:, None]
    ray[..., 2] = 1.0
    rays = ray @ level.rotation.T
    gx, gz = GROUND_AXES
    out = (
        rays,
        np.ascontiguousarray(rays[..., gx]),
        np.ascontiguousarray(rays[..., DOWN_AXIS]),
        np.ascontiguousarray(rays[..., gz]),
    )
    for a in out:
        a.setflags(write=False)
    with _RAYS_LOCK:
        if len(_RAYS) >= _RAYS_MAX:  # a floor-fitted level frame differs every frame
            _RAYS.pop(next(iter(_RAYS)))
        _RAYS[key] = out
    return out


@dataclass
class FlatSamples:
    """The cloud's valid samples, flattened once for every detector (row-major order).

    Attributes:
        x: (N,) level x (right), metres.
        z: (N,) level z (forward), metres.
        h: (N,) height above the floor, metres.
        rng: (N,) ground distance from the camera, metres.
        row: (N,) sampled row of each.
        index: (N,) flat index of each in the (R, C) grid.
    """

    x: np.ndarray
    z: np.ndarray
    h: np.ndarray
    rng: np.ndarray
    row: np.ndarray
    index: np.ndarray
    _xz: np.ndarray | None = field(default=None, repr=False)

    @property
    def xz(self) -> np.ndarray:
        """(N, 2) ground coordinates (level x, z), metres."""
        if self._xz is None:
            self._xz = np.column_stack((self.x, self.z))
        return self._xz


@dataclass
class LevelCloud:
    """An organized sample of one frame's depth in the level frame.

    Rows are sampled every `row_step` pixels and columns every `col_step` (finer in rows: a
    desk top seen from 3.5 m spans about seven image rows).

    Attributes:
        depth: (R, C) the sampled optical depth, metres (NaN: no reading or out of range).
        rays: (R, C, 3) the samples' rays in the level frame, scaled to unit optical depth
            (a reading at depth z is z * ray); read-only, shared between frames of one pose.
        height: (R, C) height above the floor, metres (NaN: no reading).
        valid: (R, C) True where there is a reading.
        u: (C,) the full-image column of each sample column.
        v: (R,) the full-image row of each sample row.
        level: the level frame (its floor is known: `floor_y_m` is not None).
        image_size: (width, height) of the full image, pixels.
        gx: (R, C) level x (right) of each sample, metres.
        gz: (R, C) level z (forward) of each sample, metres.
    """

    depth: np.ndarray
    rays: np.ndarray
    height: np.ndarray
    valid: np.ndarray
    u: np.ndarray
    v: np.ndarray
    level: LevelFrame
    image_size: tuple[int, int]
    gx: np.ndarray
    gz: np.ndarray
    range_m: np.ndarray
    """(R, C) the points' ground distance from the camera, metres."""
    _ground: np.ndarray | None = field(default=None, repr=False)
    _flat: FlatSamples | None = field(default=None, repr=False)

    @property
    def ground(self) -> np.ndarray:
        """(R, C, 2) the points' ground-plane coordinates (level x right, z forward), metres."""
        if self._ground is None:
            self._ground = np.stack((self.gx, self.gz), axis=-1)
        return self._ground

    @property
    def points(self) -> np.ndarray:
        """(R, C, 3) level-frame points, metres (NaN: no reading)."""
        return self.rays * self.depth[..., None]

    def edge_rays_xz(self) -> np.ndarray:
        """(2, 2) ground directions of the image's first and last columns (mid-image row):
        the horizontal field of view."""
        mid = self.rays.shape[0] // 2
        return np.asarray(self.rays[mid, [0, -1]][:, list(GROUND_AXES)], dtype=np.float64)

    def ground_of(self, mask: np.ndarray) -> np.ndarray:
        """(N, 2) ground coordinates of the samples where `mask` (R, C) is True, metres."""
        return np.column_stack((self.gx[mask], self.gz[mask]))

    def flat(self) -> FlatSamples:
        """The valid samples flattened (computed once per frame, shared by the detectors)."""
        if self._flat is None:
            idx = np.flatnonzero(self.valid)
            self._flat = FlatSamples(
                self.gx.ravel()[idx],
                self.gz.ravel()[idx],
                self.height.ravel()[idx],
                self.range_m.ravel()[idx],
                idx // self.valid.shape[1],
                idx,
            )
        return self._flat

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
        sub = depth_m[::row_step, ::col_step].copy()  # one strided read
        with np.errstate(invalid="ignore"):
            sub[~((sub >= min_depth_m) & (sub <= max_depth_m))] = np.nan
        h, w = depth_m.shape
        rays, rx, ry, rz = _sample_rays(intrinsics, level, sub.shape, row_step, col_step)
        # Each coordinate is its ray component times the depth (the same products as the
        # whole (R, C, 3) point array, one component at a time).
        gx, gz = rx * sub, rz * sub
        height = level.floor_y_m - ry * sub
        # The ground range: sqrt(x² + z²) in place (np.hypot's extra care costs four times
        # as much; the two differ by at most an ulp).
        rng = gx * gx
        rng += gz * gz
        np.sqrt(rng, out=rng)
        return cls(
            sub,
            rays,
            height,
            np.isfinite(sub),
            np.arange(0, w, col_step),
            np.arange(0, h, row_step),
            level,
            (w, h),
            gx,
            gz,
            rng,
        )
