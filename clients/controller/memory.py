"""What the controller remembers in the odometry frame: its poses and the obstacles it saw."""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

import numpy as np

from .geometry import Pose2, wrap_angle


class OdomHistory:
    """Recent chair poses by time, to place a detection where the chair was at its capture.

    Args:
        horizon_s: how long poses are kept, seconds.
    """

    def __init__(self, horizon_s: float = 5.0) -> None:
        self.horizon_s = horizon_s
        self._t: list[float] = []
        self._p: list[Pose2] = []

    def add(self, t_s: float, pose: Pose2) -> None:
        """Record a pose (times must not go backwards; an older one is ignored)."""
        if self._t and t_s < self._t[-1]:
            return
        self._t.append(t_s)
        self._p.append(pose)
        cut = bisect.bisect_left(self._t, t_s - self.horizon_s)
        if cut > 0:
            del self._t[:cut], self._p[:cut]

    def at(self, t_s: float) -> Pose2 | None:
        """The pose at t (linear interpolation; the nearest end outside the kept span)."""
        if not self._t:
            return None
        i = bisect.bisect_left(self._t, t_s)
        if i <= 0:
            return self._p[0]
        if i >= len(self._t):
            return self._p[-1]
        t0, t1 = self._t[i - 1], self._t[i]
        a, b = self._p[i - 1], self._p[i]
        f = 0.0 if t1 <= t0 else (t_s - t0) / (t1 - t0)
        return Pose2(
            a.x + f * (b.x - a.x),
            a.y + f * (b.y - a.y),
            wrap_angle(a.yaw + f * wrap_angle(b.yaw - a.yaw)),
        )


@dataclass(frozen=True)
class CameraView:
    """Where the depth camera looks from, on the floor plan of the chair's base frame.

    Attributes:
        x_m: camera ahead of the rotation centre, metres.
        half_fov_rad: half the horizontal field of view, radians.
        min_range_m: nearest reading, metres.
    """

    x_m: float = 0.45
    half_fov_rad: float = math.radians(28.5)
    min_range_m: float = 0.5

    def sees(self, xy_base: np.ndarray) -> np.ndarray:
        """(N,) True where a base-frame floor point is in the camera's view."""
        rel = np.asarray(xy_base, dtype=np.float64).reshape(-1, 2) - [self.x_m, 0.0]
        r = np.hypot(rel[:, 0], rel[:, 1])
        return (np.abs(np.arctan2(rel[:, 1], rel[:, 0])) <= self.half_fov_rad) & (
            r >= self.min_range_m
        )


class ObstacleMemory:
    """Obstacle points kept in the odometry frame for a while (the camera sees only ahead).

    A sparse voxel map: one point per floor cell and height band, the newest, with the time it
    was seen; cells not seen again within memory_s are dropped, except those within
    keep_near_m of the chair that its camera cannot see now: they cannot be seen again, and a
    chair that stood still longer than memory_s (a user pushing at a closed door) would
    otherwise turn on the spot into a wall it saw on the way.

    Args:
        memory_s: how long a cell is kept, seconds.
        cell_m: cell side, metres.
        band_m: height band, metres.
        keep_near_m: radius around the chair where cells out of view are kept, metres (0: off).
        view: the camera's view (None: the default CameraView).
    """

    def __init__(
        self,
        memory_s: float,
        cell_m: float = 0.025,
        band_m: float = 0.25,
        keep_near_m: float = 0.0,
        view: CameraView | None = None,
    ) -> None:
        self.memory_s = memory_s
        self.cell_m = cell_m
        self.band_m = band_m
        self.keep_near_m = keep_near_m
        self.view = view or CameraView()
        self._cells: dict[tuple[int, int, int], tuple[float, float, float, float]] = {}
        self._last_prune = -math.inf

    def add(self, t_s: float, points_odom: np.ndarray) -> None:
        """Store (N, 3) odom-frame points (x, y, height) seen at t."""
        p = np.asarray(points_odom, dtype=np.float64).reshape(-1, 3)
        if p.shape[0] == 0:
            return
        ix = np.floor(p[:, 0] / self.cell_m).astype(np.int64)
        iy = np.floor(p[:, 1] / self.cell_m).astype(np.int64)
        iz = np.floor(p[:, 2] / self.band_m).astype(np.int64)
        cells = self._cells
        for k0, k1, k2, x, y, z in zip(
            ix.tolist(),
            iy.tolist(),
            iz.tolist(),
            p[:, 0].tolist(),
            p[:, 1].tolist(),
            p[:, 2].tolist(),
            strict=True,
        ):
            cells[(k0, k1, k2)] = (x, y, z, t_s)

    def _kept(self, arr: np.ndarray, now_s: float, pose: Pose2) -> np.ndarray:
        """(N,) which cells (rows x, y, z, t in the odom frame) are still remembered."""
        keep = arr[:, 3] >= now_s - self.memory_s
        if self.keep_near_m > 0 and not np.all(keep):
            xy = pose.to_local(arr[:, :2])
            near = np.hypot(xy[:, 0], xy[:, 1]) <= self.keep_near_m
            keep |= near & ~self.view.sees(xy)
        return np.asarray(keep)

    def points(self, now_s: float, pose: Pose2) -> np.ndarray:
        """(N, 3) remembered points in the base frame of `pose`."""
        if not self._cells:
            return np.zeros((0, 3))
        keys = list(self._cells)
        arr = np.array(list(self._cells.values()), dtype=np.float64)
        keep = self._kept(arr, now_s, pose)
        if now_s - self._last_prune > 0.5:
            for i in np.flatnonzero(~keep).tolist():
                del self._cells[keys[i]]
            self._last_prune = now_s
        arr = arr[keep]
        xy = pose.to_local(arr[:, :2])
        return np.concatenate([xy, arr[:, 2:3]], axis=1)

    def __len__(self) -> int:
        return len(self._cells)

    def clear(self) -> None:
        """Forget everything."""
        self._cells.clear()
