"""Wall planes: vertical planes found as lines in the top view of the jamb-height band."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..vision3d.transforms import kinect_sigma_z_m
from .order import percentiles


@dataclass
class Wall:
    """A vertical plane seen as a line on the ground.

    Attributes:
        origin_xz: (2,) a point of the line, metres (level x, z).
        along: (2,) unit direction of the line.
        normal: (2,) unit normal, pointing from the wall toward the camera.
        n_inliers: samples of the band on it.
        t_range: (lo, hi) extent of its inliers along `along`, metres.
    """

    origin_xz: np.ndarray
    along: np.ndarray
    normal: np.ndarray
    n_inliers: int
    t_range: tuple[float, float]

    def coords(self, xz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(..., 2) ground points → t along the wall and d behind it (negative: in front), m."""
        return self.coords_xz(xz[..., 0], xz[..., 1])

    def coords_xz(self, x: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`coords` of points given by their x and z arrays (any shape), metres."""
        # Component arrays, not (N, 2) rows: numpy's row-wise ops on two columns cost ~10x;
        # in place, as few fresh arrays as possible (each costs its pages).
        rx, rz = x - self.origin_xz[0], z - self.origin_xz[1]
        (ax, az), (nx, nz) = self.along, self.normal
        t = rx * ax
        t += rz * az
        rx *= nx
        rz *= nz
        rx += rz
        return t, np.negative(rx, out=rx)

    def behind_xz(self, x: np.ndarray, z: np.ndarray) -> np.ndarray:
        """d of `coords_xz` alone: how far behind the wall (negative: in front), metres."""
        (nx, nz) = self.normal
        d = x - self.origin_xz[0]
        d *= nx
        rz = z - self.origin_xz[1]
        rz *= nz
        d += rz
        return np.negative(d, out=d)

    def crossing_t(self, xz: np.ndarray) -> np.ndarray:
        """t where the rays from the camera (ground origin) to `xz` (N, 2) cross the wall line
        (NaN for a ray parallel to it)."""
        return self.crossing_t_xz(xz[:, 0], xz[:, 1])

    def crossing_t_xz(self, x: np.ndarray, z: np.ndarray) -> np.ndarray:
        """`crossing_t` of points given by their x and z arrays, metres."""
        (ox, oz), (ax, az), (nx, nz) = self.origin_xz, self.along, self.normal
        denom = x * nx + z * nz
        with np.errstate(divide="ignore", invalid="ignore"):
            s = float(self.origin_xz @ self.normal) / denom
            t = (s * x - ox) * ax + (s * z - oz) * az
        return np.where(np.abs(denom) > 1e-9, t, np.nan)

    def view_t(self, edge_rays_xz: np.ndarray) -> tuple[float, float]:
        """The part of the line inside the field of view bounded by two ground rays from the
        camera (`LevelCloud.edge_rays_xz`), metres along it (unbounded where a ray misses)."""
        t = self.crossing_t(edge_rays_xz)
        if not np.all(np.isfinite(t)):
            return (-math.inf, math.inf)
        return (float(t.min()), float(t.max()))

    @property
    def yaw_deg(self) -> float:
        """Heading of the wall line (level x toward z), wrapped to (-90, 90]."""
        a = math.degrees(math.atan2(self.along[1], self.along[0]))
        return (a + 90.0) % 180.0 - 90.0 if a != 90.0 else 90.0


def band_threshold_m(range_m: np.ndarray | float, floor_m: float = 0.03) -> np.ndarray:
    """How far off a wall line a sample may lie and still be on it: 2.5 σ of depth, ≥ floor_m
    (`kinect_sigma_z_m`'s formula, 0.0012 + 0.0019 (z - 0.4)², computed in place)."""
    r = np.asarray(range_m, dtype=np.float64)
    if r.ndim == 0:
        return np.maximum(floor_m, 2.5 * np.asarray(kinect_sigma_z_m(r)))
    s = r - 0.4
    s *= s
    s *= 0.0019
    s += 0.0012
    s *= 2.5
    return np.maximum(s, floor_m, out=s)


def find_walls(
    ground_xz: np.ndarray | tuple[np.ndarray, np.ndarray],
    *,
    max_walls: int = 4,
    min_inliers: int = 60,
    min_extent_m: float = 0.3,
    iterations: int = 150,
    seed: int = 0,
) -> list[Wall]:
    """Vertical planes among the band's samples, most supported first (sequential RANSAC).

    Args:
        ground_xz: (N, 2) ground coordinates of the samples between jamb heights, metres, or
            their (x (N,), z (N,)) arrays.
        max_walls: at most this many walls.
        min_inliers: a wall has at least this many samples on it.
        min_extent_m: and spans at least this length, metres.
        iterations: RANSAC hypotheses per wall.
        seed: random seed (the detectors are deterministic per frame).

    Returns:
        The walls, by decreasing support.
    """
    if isinstance(ground_xz, tuple):
        x, z = (np.asarray(c, dtype=np.float64) for c in ground_xz)
    else:
        pts = np.asarray(ground_xz, dtype=np.float64)
        x, z = np.ascontiguousarray(pts[:, 0]), np.ascontiguousarray(pts[:, 1])
    rng = np.random.default_rng(seed)
    thr = band_threshold_m(np.sqrt(x * x + z * z))
    alive = np.ones(x.shape[0], bool)
    walls: list[Wall] = []
    for _ in range(max_walls):
        idx = np.flatnonzero(alive)
        if idx.size < min_inliers:
            break
        wall = _best_line(x, z, thr, idx, rng, iterations, min_inliers, min_extent_m)
        if wall is None:
            break
        alive &= ~(np.abs(wall.behind_xz(x, z)) <= thr)
        walls.append(wall)
    return walls


def _best_line(
    x: np.ndarray,
    z: np.ndarray,
    thr: np.ndarray,
    idx: np.ndarray,
    rng: np.random.Generator,
    iterations: int,
    min_inliers: int,
    min_extent_m: float,
) -> Wall | None:
    sub = idx[:: max(1, idx.size // 800)]
    pick = rng.integers(0, idx.size, size=(2, iterations))
    i0, i1 = idx[pick[0]], idx[pick[1]]
    ax, az = x[i0], z[i0]
    vx, vz = x[i1] - ax, z[i1] - az
    norm = np.hypot(vx, vz)
    ok = norm > min(0.3, 0.5 * min_extent_m)  # hypotheses from well separated pairs
    if not ok.any():
        return None
    ax, az, norm = ax[ok], az[ok], norm[ok]
    nx, nz = -(vz[ok] / norm), vx[ok] / norm  # the unit normal of each hypothesis
    # |p·n - a·n| of every subsample to every hypothesis, in place (the matrix is ~2 MB: each
    # temporary of that size costs fresh pages), one row per hypothesis: the counts then sum
    # contiguous rows (three times faster than down the columns).
    dist = np.column_stack((nx, nz)) @ np.vstack((x[sub], z[sub]))
    dist -= (ax * nx + az * nz)[:, None]
    np.abs(dist, out=dist)
    counts = np.count_nonzero(dist <= thr[sub][None, :], axis=1)
    px, pz, pt = x[idx], z[idx], thr[idx]
    # The best-supported hypotheses in turn (three): a line that spans too little (a stub, or two
    # far apart blobs) must not hide a real one.
    for best in np.argsort(-counts)[:3]:
        a, n = (ax[best], az[best]), (nx[best], nz[best])
        wall = _refine(px, pz, pt, a, n, min_inliers, min_extent_m)
        if wall is not None:
            return wall
    return None


def _refine(
    x: np.ndarray,
    z: np.ndarray,
    thr: np.ndarray,
    a: tuple[float, float],
    n: tuple[float, float],
    min_inliers: int,
    min_extent_m: float,
) -> Wall | None:
    """Least-squares line through a hypothesis's inliers, and its checks."""
    # |(p - a)·n| <= thr, in place.
    dist = x - a[0]
    dist *= n[0]
    dz = z - a[1]
    dz *= n[1]
    dist += dz
    inl = np.abs(dist, out=dist) <= thr
    if np.count_nonzero(inl) < min_inliers:
        return None
    xi, zi = x[inl], z[inl]
    cx, cz = float(xi.mean()), float(zi.mean())
    qx, qz = xi - cx, zi - cz
    # The line's direction: the principal axis of the inliers (2x2 scatter, closed form).
    sxx, syy, sxy = float(qx @ qx), float(qz @ qz), float(qx @ qz)
    ang = 0.5 * math.atan2(2 * sxy, sxx - syy)
    along = np.array([math.cos(ang), math.sin(ang)])
    normal = np.array([-along[1], along[0]])
    if -(cx * normal[0] + cz * normal[1]) < 0:  # toward the camera at the ground origin
        normal = -normal
    # Re-collect the inliers of the refined line.
    rx, rz = x - cx, z - cz
    np.multiply(rx, normal[0], out=dist)
    np.multiply(rz, normal[1], out=dz)
    dist += dz
    on = np.abs(dist, out=dist) <= thr
    n_on = int(np.count_nonzero(on))
    if n_on < min_inliers:
        return None
    t_on = rx[on] * along[0] + rz[on] * along[1]
    lo, hi = percentiles(t_on[:: max(1, t_on.size // 1500)], (1, 99))
    if hi - lo < min_extent_m:
        return None
    return Wall(np.array([cx, cz]), along, normal, n_on, (float(lo), float(hi)))
