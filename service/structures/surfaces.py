"""Horizontal surfaces above the floor (desk tops, mattresses) in the organized cloud."""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from .cloud import LevelCloud
from .order import median


@dataclass
class Surface:
    """One horizontal surface: a connected patch of the image at one height.

    Attributes:
        height_m: median height above the floor, metres.
        mask: (R, C) the cloud samples on it.
        centre_xz: (2,) centre of its minimum-area rectangle on the ground, metres.
        yaw_deg: heading of the rectangle's length axis (level x toward z), degrees.
        length_m: rectangle's long side, metres.
        width_m: rectangle's short side, metres.
        area_m2: area of the convex hull of its ground points, square metres.
    """

    height_m: float
    mask: np.ndarray
    centre_xz: np.ndarray
    yaw_deg: float
    length_m: float
    width_m: float
    area_m2: float


def horizontal_mask(
    cloud: LevelCloud, *, max_slope_deg: float = 15.0, max_step_m: float = 0.03, rows: int = 2
) -> np.ndarray:
    """Samples on a horizontal surface: their height barely changes toward the next rows.

    On a vertical face, moving down the image moves down the face; on a horizontal one it moves
    along the ground at the same height. A sample is horizontal when it and the sample `rows`
    rows below (or above) are at heights within `max_step_m` and the slope between them is at
    most `max_slope_deg`.

    Returns:
        (R, C) bool.
    """
    h, gx, gz, ok = cloud.height, cloud.gx, cloud.gz, cloud.valid
    dh = np.abs(h[rows:] - h[:-rows])
    dgx = gx[rows:] - gx[:-rows]
    dgz = gz[rows:] - gz[:-rows]
    dg = np.hypot(dgx, dgz)
    with np.errstate(invalid="ignore"):
        flat = ok[rows:] & ok[:-rows] & (dh <= max_step_m)
        flat &= dh <= math.tan(math.radians(max_slope_deg)) * dg
    out = np.zeros_like(ok)
    out[:-rows] |= flat
    out[rows:] |= flat
    return out


def _horizontal_in(
    cloud: LevelCloud,
    lo: float,
    hi: float,
    *,
    max_slope_deg: float = 15.0,
    max_step_m: float = 0.03,
    rows: int = 2,
) -> np.ndarray:
    """`horizontal_mask(cloud) & (lo <= height <= hi)`, computed only at the samples between
    the two heights (the same pairs and the same tests, by flat index in the grid)."""
    h, gx, gz = cloud.height.ravel(), cloud.gx.ravel(), cloud.gz.ravel()
    ok = cloud.valid.ravel()
    with np.errstate(invalid="ignore"):
        at = np.flatnonzero(ok & (h >= lo) & (h <= hi))
    step = rows * cloud.valid.shape[1]
    tan = math.tan(math.radians(max_slope_deg))
    out = np.zeros(ok.size, bool)
    # The pair with the sample `rows` rows below, then with the one `rows` rows above.
    for a, b in ((at, at + step), (at - step, at)):
        inside = (a >= 0) & (b < ok.size)
        a, b, at_in = a[inside], b[inside], at[inside]
        dh = np.abs(h[b] - h[a])
        with np.errstate(invalid="ignore"):
            step_ok = np.flatnonzero(ok[a] & ok[b] & (dh <= max_step_m))
        a, b = a[step_ok], b[step_ok]
        dg = np.hypot(gx[b] - gx[a], gz[b] - gz[a])
        out[at_in[step_ok][dh[step_ok] <= tan * dg]] = True
    return out.reshape(cloud.valid.shape)


def _peaks(values: np.ndarray, lo: float, hi: float, bin_m: float, min_count: int) -> list[float]:
    """Heights where the histogram of `values` peaks (local maxima of a smoothed count)."""
    edges = np.arange(lo, hi + bin_m, bin_m)
    counts, _ = np.histogram(values, bins=edges)
    smooth = np.convolve(counts, [1, 2, 1], mode="same")
    out: list[float] = []
    for i in np.argsort(-smooth):
        if smooth[i] < 4 * min_count:
            break
        left = smooth[i - 1] if i > 0 else -1
        right = smooth[i + 1] if i + 1 < smooth.size else -1
        if smooth[i] >= left and smooth[i] >= right:
            c = edges[i] + bin_m / 2
            if all(abs(c - p) > 2 * bin_m for p in out):
                out.append(float(c))
    return out


def find_surfaces(
    cloud: LevelCloud,
    *,
    min_height_m: float = 0.30,
    max_height_m: float = 1.00,
    tolerance_m: float = 0.03,
    min_samples: int = 25,
    min_area_m2: float = 0.15,
) -> list[Surface]:
    """Horizontal surfaces between two heights, largest first.

    Args:
        cloud: the frame's levelled sample.
        min_height_m: lowest surface height kept, metres.
        max_height_m: highest, metres.
        tolerance_m: a surface's samples are within this of its height, metres.
        min_samples: fewest cloud samples on a surface.
        min_area_m2: smallest ground area (convex hull), square metres.

    Returns:
        The surfaces, by decreasing area.
    """
    band = _horizontal_in(cloud, min_height_m - tolerance_m, max_height_m + tolerance_m)
    if np.count_nonzero(band) < min_samples:
        return []
    surfaces: list[Surface] = []
    taken = np.zeros_like(band)
    for height in _peaks(cloud.height[band], min_height_m, max_height_m, 0.02, min_samples):
        with np.errstate(invalid="ignore"):
            at = band & ~taken & (np.abs(cloud.height - height) <= tolerance_m)
        # Rows are sampled twice as densely as columns: close a one-sample gap in a row.
        joined = cv2.morphologyEx(at.astype(np.uint8), cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
        n, labels, stats, _ = cv2.connectedComponentsWithStats(joined, connectivity=8)
        for k in range(1, n):
            if stats[k, cv2.CC_STAT_AREA] < min_samples:
                continue
            mask = (labels == k) & at
            if np.count_nonzero(mask) < min_samples:
                continue
            s = _surface_of(cloud, mask)
            if s is not None and s.area_m2 >= min_area_m2:
                surfaces.append(s)
                taken |= mask
    surfaces.sort(key=lambda s: -s.area_m2)
    return surfaces


def _surface_of(cloud: LevelCloud, mask: np.ndarray) -> Surface | None:
    g = cloud.ground_of(mask).astype(np.float32)
    if g.shape[0] < 5:
        return None
    hull = cv2.convexHull(g)
    area = float(cv2.contourArea(hull))
    (cx, cz), (a, b), angle = cv2.minAreaRect(g)
    if a >= b:
        length, width, yaw = a, b, angle
    else:
        length, width, yaw = b, a, angle + 90.0
    yaw = (yaw + 90.0) % 180.0 - 90.0
    return Surface(
        height_m=median(cloud.height[mask]),
        mask=mask,
        centre_xz=np.array([cx, cz], dtype=np.float64),
        yaw_deg=float(yaw),
        length_m=float(length),
        width_m=float(width),
        area_m2=area,
    )


def grazing_completion(
    cloud: LevelCloud,
    surface: Surface,
    *,
    max_elevation_deg: float = 12.0,
    max_extent_m: float = 2.6,
) -> np.ndarray:
    """Ground points where a surface continues unseen because it is seen too obliquely.

    A Kinect returns nothing from a surface met at grazing incidence, so a bed or a table top
    seen from afar ends in a band of missing readings that goes on until whatever stands behind
    it. In each column, the missing samples right above the surface's topmost sample are taken
    as the surface (their rays cut its plane) while the ray meets the plane at grazing
    elevation and before the next reading above it.

    Args:
        cloud: the levelled sample.
        surface: a surface found in it.
        max_elevation_deg: the surface is taken as unseen only below this elevation, degrees.
        max_extent_m: the completion ends this far beyond the surface's topmost sample in
            each column, metres (a bed's longest side).

    Returns:
        (N, 2) ground points of the completed part.
    """
    floor_y = cloud.level.floor_y_m
    assert floor_y is not None
    on = surface.mask
    has_all = np.asarray(on.any(axis=0), dtype=bool)
    if not has_all.any():
        return np.zeros((0, 2))
    # Only the surface's columns, from the image's top down to its lowest topmost sample.
    c0, c1 = int(np.argmax(has_all)), int(has_all.size - np.argmax(has_all[::-1]))
    has = has_all[c0:c1]
    top_row = np.where(has, np.argmax(on[:, c0:c1], axis=0), -1)
    r1 = int(top_row.max()) + 1
    valid = cloud.valid[:r1, c0:c1]
    rows = np.arange(r1)[:, None]
    # The last reading above each column's topmost surface sample.
    valid_rows = np.where(valid, rows, -1)
    last_valid = np.where(valid_rows < top_row[None, :], valid_rows, -1).max(axis=0)
    bound = np.full(top_row.shape, np.inf)
    cols = np.flatnonzero(last_valid >= 0)
    bound[cols] = cloud.range_m[last_valid[cols], c0 + cols]
    # A column with no reading above (an IR shadow, a hole) is bounded like the others, and
    # nothing goes on beyond `max_extent_m` past the surface's own topmost sample.
    if cols.size:
        bound[last_valid < 0] = median(bound[cols])
    top_rng = np.where(has, cloud.range_m[np.maximum(top_row, 0), c0 + np.arange(has.size)], 0.0)
    bound = np.minimum(bound, top_rng + max_extent_m)
    rays = cloud.rays[:r1, c0:c1]
    dy = rays[..., 1]
    below = floor_y - surface.height_m  # the plane's depth below the camera, metres
    with np.errstate(divide="ignore", invalid="ignore"):
        s = below / dy
        hit = s[..., None] * rays[..., [0, 2]]
        rng = np.hypot(hit[..., 0], hit[..., 1])
    # The camera's elevation above the plane, seen from the hit point, below the bound:
    # tan(elev) = below / rng.
    tan_max = math.tan(math.radians(max_elevation_deg))
    take: np.ndarray = (~valid) & (rows > last_valid[None, :]) & (rows < top_row[None, :])
    with np.errstate(invalid="ignore"):
        take &= has[None, :] & (dy > 0) & (rng < bound[None, :]) & (below <= tan_max * rng)
    # A ray level with the plane or above it never cuts it ahead of the camera.
    rng = np.where(dy > 0, rng, np.inf)
    return np.vstack([hit[take], _up_to_occluder(take, rays, rng, last_valid, bound)])


def _up_to_occluder(
    take: np.ndarray, rays: np.ndarray, rng: np.ndarray, last_valid: np.ndarray, bound: np.ndarray
) -> np.ndarray:
    """Where the completed top meets what hides its far end (a headboard, a wall).

    Far away one sampled row spans tens of centimetres of the plane: the last completed row
    stops short of the occluder. When the occluder's own ray would cut the plane only beyond
    the occluder, the occluder stands on the top: the top reaches it.
    """
    cols = np.flatnonzero(take.any(axis=0) & (last_valid >= 0))
    if cols.size == 0:
        return np.zeros((0, 2))
    r_last = np.where(take[:, cols], rng[:, cols], -np.inf).max(axis=0)
    r_occ_ray = rng[last_valid[cols], cols]
    b = bound[cols]
    with np.errstate(invalid="ignore"):
        meet = (b > r_last) & (b <= r_occ_ray)
    ground = rays[last_valid[cols], cols][:, [0, 2]]
    direction = ground / np.linalg.norm(ground, axis=1, keepdims=True)
    return np.asarray(direction[meet] * b[meet, None])
