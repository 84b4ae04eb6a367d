"""Planes in the crop: the floor by RANSAC, a support plane, background (wall) planes."""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from wheelchair_perception.schemas.frames import CameraIntrinsics

from .extraction_config import ExtractionConfig
from .transforms import DOWN_AXIS, GROUND_AXES, backproject, kinect_sigma_z_m


def fit_floor_plane(
    depth_m: np.ndarray,
    intrinsics: CameraIntrinsics,
    *,
    stride_px: int = 4,
    distance_threshold: float = 0.02,
    num_iterations: int = 200,
    max_tilt_deg: float = 40.0,
    seed: int = 0,
) -> np.ndarray | None:
    """Floor plane of a whole frame by RANSAC, for when no mount is given.

    Only planes whose normal is within `max_tilt_deg` of the camera's up (-y) axis are
    hypotheses; among them the one with most inliers wins and is refined by least squares.

    Args:
        depth_m: (H, W) depth, metres, NaN = no reading.
        intrinsics: the frame's intrinsics.
        stride_px: pixel stride of the sample.
        distance_threshold: inlier distance, metres.
        num_iterations: RANSAC hypotheses.
        max_tilt_deg: largest angle between the plane normal and camera -y, degrees.
        seed: random seed.

    Returns:
        (4,) plane (a, b, c, d), unit normal toward the camera (d > 0), or None.
    """
    h = depth_m.shape[0]
    v_start = h // 3  # the floor is in the lower part of the image of a forward camera
    sub = depth_m[v_start::stride_px, ::stride_px]
    pts = backproject(sub, intrinsics, 0, v_start, stride_px).reshape(-1, 3)
    pts = pts[np.isfinite(pts[:, 2])]
    if pts.shape[0] < 100:
        return None
    rng = np.random.default_rng(seed)
    cos_max = math.cos(math.radians(max_tilt_deg))
    idx = rng.integers(0, pts.shape[0], size=(num_iterations, 3))
    a, b, c = pts[idx[:, 0]], pts[idx[:, 1]], pts[idx[:, 2]]
    n = np.cross(b - a, c - a)
    norm = np.linalg.norm(n, axis=1)
    ok = norm > 1e-9
    n[ok] /= norm[ok, None]
    n[n[:, 1] > 0] *= -1  # point up (camera -y)
    ok &= -n[:, 1] >= cos_max
    if not ok.any():
        return None
    n, a = n[ok], a[ok]
    d = -np.sum(n * a, axis=1)
    eval_pts = pts[:: max(1, pts.shape[0] // 3000)]
    counts = (np.abs(eval_pts @ n.T + d) < distance_threshold).sum(axis=0)
    best = int(np.argmax(counts))
    if counts[best] < 0.05 * eval_pts.shape[0]:
        return None
    inl = pts[np.abs(pts @ n[best] + d[best]) < distance_threshold]
    centroid = inl.mean(axis=0)
    _, _, vt = np.linalg.svd(inl - centroid, full_matrices=False)
    normal = vt[2]
    if normal[1] > 0:
        normal = -normal
    plane = np.array([*normal, -float(normal @ centroid)])
    if plane[3] < 0:
        return None  # the camera is below this "floor": not a floor
    return plane


def _support_height(
    height: np.ndarray, horizontal: np.ndarray, cfg: ExtractionConfig
) -> float | None:
    """Height (above the floor) of the highest horizontal plane with enough points above it.

    Args:
        height: (N,) heights above the floor of the remaining points, metres.
        horizontal: (N,) bool, points whose normal is near vertical.
        cfg: thresholds.
    """
    hz = height[horizontal]
    if hz.size < cfg.support_min_points:
        return None
    bin_m = cfg.distance_threshold
    lo = float(np.min(hz))
    idx = ((hz - lo) / bin_m).astype(np.int64)
    counts = np.bincount(idx)
    # A plane straddles two bins: score windows of two.
    pair = counts.astype(np.float64)
    pair[1:] += counts[:-1]
    min_count = max(cfg.support_min_points, 0.05 * height.size)
    for b in range(pair.size - 1, -1, -1):  # highest first
        if pair[b] < min_count:
            continue
        in_plane = (idx == b) | (idx == b - 1)
        h_plane = float(np.median(hz[in_plane]))
        above = int(np.count_nonzero(height > h_plane + 2 * cfg.distance_threshold))
        if above >= cfg.support_min_above_fraction * height.size:
            return h_plane
    return None


def _unit_normals(p_level: np.ndarray, k: int = 3) -> np.ndarray:
    """(H, W, 3) unit normals of an organized cloud by central differences `k` pixels apart.

    NaN on the `k`-pixel border and wherever a neighbour has no reading. The sign is arbitrary
    (only |n·axis| is used).
    """
    out = np.full(p_level.shape, np.nan, dtype=np.float64)
    if p_level.shape[0] <= 2 * k or p_level.shape[1] <= 2 * k:
        return out
    du = p_level[k:-k, 2 * k :] - p_level[k:-k, : -2 * k]
    dv = p_level[2 * k :, k:-k] - p_level[: -2 * k, k:-k]
    n = np.cross(du, dv)
    with np.errstate(invalid="ignore", divide="ignore"):
        out[k:-k, k:-k] = n / np.linalg.norm(n, axis=-1, keepdims=True)
    return out


def _bend_ok_at(
    p: np.ndarray, rows: np.ndarray, cols: np.ndarray, k: int, max_bend_m: float
) -> np.ndarray:
    """(N,) bool: the surface bends by at most `max_bend_m` over the normals' stencil there.

    The second difference along u and v, `k` pixels apart, at the given organized points: at
    an edge between two surfaces the normal is of neither (False there and near the border).
    """
    h, w = p.shape[:2]
    ok = (rows >= k) & (rows < h - k) & (cols >= k) & (cols < w - k)
    out = np.zeros(rows.shape, dtype=bool)
    r, c = rows[ok], cols[ok]
    c2 = 2.0 * p[r, c]
    bend = np.maximum(
        np.linalg.norm(p[r, c + k] + p[r, c - k] - c2, axis=-1),
        np.linalg.norm(p[r + k, c] + p[r - k, c] - c2, axis=-1),
    )
    out[ok] = bend <= max_bend_m
    return out


def _ring_strips(inside: np.ndarray) -> list[tuple[slice, slice]]:
    """The parts of the grown region beyond each side of the quad (those that exist).

    Args:
        inside: (H, W) bool, the quad's pixels in the (strided) grown region.

    Returns:
        Up to four (rows, cols) slices: the left, right, top and bottom strips, each spanning
        the quad's extent along its side.
    """
    rows = np.flatnonzero(inside.any(axis=1))
    cols = np.flatnonzero(inside.any(axis=0))
    if rows.size == 0 or cols.size == 0:
        return []
    r0, r1, c0, c1 = int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1
    h, w = inside.shape
    out = []
    for rs, cs in (
        (slice(r0, r1), slice(0, c0)),
        (slice(r0, r1), slice(c1, w)),
        (slice(0, r0), slice(c0, c1)),
        (slice(r1, h), slice(c0, c1)),
    ):
        if (rs.stop - rs.start) * (cs.stop - cs.start) >= 4:
            out.append((rs, cs))
    return out


@dataclass
class _Plane:
    """A vertical plane: a ground line (level x, z), unit normal toward the camera."""

    point_xz: np.ndarray
    normal_xz: np.ndarray
    n_inliers: int
    background: bool
    sides: int
    behind_fraction: float


def _fit_wall_line(
    gc: np.ndarray, bc: np.ndarray, ngc: np.ndarray, rng: np.random.Generator, n_hyp: int
) -> tuple[np.ndarray, np.ndarray] | None:
    """The best vertical plane through ground points `gc` (N, 2) with unit ground normals `ngc`
    by sampled pairs, refitted to its inliers within `bc` (N,) metres: (centre, unit normal)
    toward the camera, or None."""
    # Pairs whose line agrees with both points' normals (within 30°): one surface.
    i = rng.integers(0, gc.shape[0], 10 * n_hyp)
    j = rng.integers(0, gc.shape[0], 10 * n_hyp)
    d = gc[j] - gc[i]
    length = np.sqrt(d[:, 0] ** 2 + d[:, 1] ** 2)
    u = d / np.maximum(length, 1e-9)[:, None]  # i == j: length 0, dropped just below
    good = (length > 0.1) & (np.abs(u[:, 0] * ngc[i, 0] + u[:, 1] * ngc[i, 1]) < 0.5)
    good &= np.abs(u[:, 0] * ngc[j, 0] + u[:, 1] * ngc[j, 1]) < 0.5
    sel_h = np.flatnonzero(good)[:n_hyp]
    if sel_h.size == 0:
        return None
    nrm = np.stack([-u[sel_h, 1], u[sel_h, 0]], axis=1)
    off = np.sum(gc[i[sel_h]] * nrm, axis=1)
    # float32 and hypotheses along rows: ~8x faster than float64 column reductions.
    res = nrm.astype(np.float32) @ gc.T.astype(np.float32)
    res -= off.astype(np.float32)[:, None]
    np.abs(res, out=res)
    score = (res < bc.astype(np.float32)[None, :]).view(np.uint8).sum(axis=1, dtype=np.int32)
    best = int(np.argmax(score))
    if score[best] < 30:
        return None
    n_w, c_off = nrm[best], float(off[best])
    centre = np.zeros(2)
    for _ in range(2):  # refit to the inliers (least squares), twice
        pts = gc[np.abs(gc @ n_w - c_off) < bc]
        if pts.shape[0] < 3:
            break
        centre = pts.mean(axis=0)
        _, _, vt = np.linalg.svd(pts - centre, full_matrices=False)
        n_w = np.array([-vt[0, 1], vt[0, 0]])
        c_off = float(n_w @ centre)
    if float(n_w @ -centre) < 0:
        n_w = -n_w  # toward the camera (the level origin)
    return centre, n_w


def _wall_cut(
    p_level: np.ndarray,
    keep: np.ndarray,
    band_full: np.ndarray,
    ps: np.ndarray,
    zs: np.ndarray,
    ks: np.ndarray,
    normals: np.ndarray,
    f: int,
    k_n: int,
    centre: np.ndarray,
    n_w: np.ndarray,
) -> np.ndarray:
    """The full-resolution points of a background plane (centre, n_w): those within its band
    connected to the ones within half of it, surfaces bending away from it spared."""
    sd_full = np.abs(
        (p_level[..., GROUND_AXES[0]] - centre[0]) * n_w[0]
        + (p_level[..., GROUND_AXES[1]] - centre[1]) * n_w[1]
    )
    # Hysteresis: points within twice the band connected to the inliers go too (the wall
    # under a desk's modesty panel, pulled toward it by the filters).
    weak = keep & (sd_full < 2.0 * band_full)
    strong = weak & (sd_full < band_full)
    # Not on the plane though within its band: horizontal surfaces (a desk top ending at
    # the wall) and faces perpendicular to it (a cabinet side touching the wall); only
    # where the normal is not of an edge, and never in the inner half of the band.
    rr, cc = np.nonzero(weak & (sd_full > 0.5 * band_full))
    rs_, cs_ = rr // f, cc // f
    nrm_p = normals[rs_, cs_]
    prot = (np.abs(nrm_p[:, DOWN_AXIS]) >= math.cos(math.radians(45.0))) | (
        np.abs(nrm_p[:, GROUND_AXES[0]] * n_w[0] + nrm_p[:, GROUND_AXES[1]] * n_w[1]) < 0.3
    )
    if prot.any():
        bend_m = 0.01 + 1.8 * float(kinect_sigma_z_m(float(np.nanmedian(zs[ks]))))
        prot[prot] = _bend_ok_at(ps, rs_[prot], cs_[prot], k_n, bend_m)
    weak[rr[prot], cc[prot]] = False
    strong &= weak
    n_lab, lab = cv2.connectedComponents(weak.astype(np.uint8), connectivity=4)
    hit = np.zeros(n_lab, dtype=bool)
    hit[lab[strong]] = True
    hit[0] = False
    return hit[lab]


def _judge_plane(
    centre: np.ndarray,
    n_w: np.ndarray,
    sd: np.ndarray,
    band: np.ndarray,
    inl: np.ndarray,
    ks: np.ndarray,
    ins: np.ndarray,
    strips: list[tuple[slice, slice]],
    cfg: ExtractionConfig,
    seeds: tuple[np.ndarray, np.ndarray] | None = None,
    ground: tuple[np.ndarray, np.ndarray] | None = None,
) -> _Plane:
    """A candidate plane with its verdict: background or not (see `_background_planes`)."""
    kept_in = ks & ins
    n_kept_in = int(np.count_nonzero(kept_in))
    off_in = kept_in & ~inl
    behind = int(np.count_nonzero(off_in & (sd < -band)))
    front = int(np.count_nonzero(off_in & (sd > band)))
    n_off = behind + front
    behind_frac = behind / n_off if n_off else 0.0
    sides = 0
    for rs, cs in strips:
        k_s = int(np.count_nonzero(ks[rs, cs]))
        if k_s >= 8 and np.count_nonzero(inl[rs, cs]) >= cfg.background_side_fraction * k_s:
            sides += 1
    n_on_in = int(np.count_nonzero(inl & ins))
    fills = n_on_in >= 0.25 * n_kept_in and front >= 0.15 * n_kept_in
    is_bg = behind_frac <= cfg.background_max_behind and (
        sides >= cfg.background_min_sides
        or (fills and (sides >= 1 or not strips))
        or (
            seeds is not None
            and ground is not None
            and _behind_the_seeds(centre, n_w, inl, ground, seeds, cfg)
        )
    )
    return _Plane(centre, n_w, int(np.count_nonzero(inl)), is_bg, sides, behind_frac)


def _seed_bands(
    seeds: tuple[np.ndarray, np.ndarray] | None, cfg: ExtractionConfig
) -> tuple[np.ndarray, np.ndarray] | None:
    """The seeds with a reading: (ground positions, their background band), or None."""
    if seeds is None:
        return None
    ok = np.all(np.isfinite(seeds[0]), axis=1) & np.isfinite(seeds[1])
    return seeds[0][ok], _band_of(seeds[1][ok], cfg)


def _behind_the_seeds(
    centre: np.ndarray,
    n_w: np.ndarray,
    inl: np.ndarray,
    ground: tuple[np.ndarray, np.ndarray],
    seeds: tuple[np.ndarray, np.ndarray],
    cfg: ExtractionConfig,
) -> bool:
    """A wall behind the object by the 2D evidence: (almost) every seed stands in front of the
    plane, none on it, and the plane reaches past the seeds on both sides along its line.

    A frame-filling object's grown quad covers the whole image, so no wall is seen beyond its
    sides; the seeds still say where the object is. An object's own faces are not walls: a
    convex object lies behind each of its visible faces, and a desk's modesty panel spans
    between the legs the seeds lie on.

    Args:
        centre, n_w: the plane's ground line (level x, z) and unit normal toward the camera.
        inl: (h, w) bool, its inliers on the sub-grid; `ground` their grid's (x, z) arrays.
        seeds: ((M, 2) the seeds' ground positions, (M,) their band, metres).
    """
    sg, sband = seeds
    if sg.shape[0] < cfg.min_seeds:
        return False
    sd = (sg - centre) @ n_w
    if np.mean(sd > sband) < cfg.background_seed_front_fraction:
        return False
    if np.mean(np.abs(sd) <= sband) > 1.0 - cfg.background_seed_front_fraction:
        return False
    t_dir = np.array([-n_w[1], n_w[0]])
    gx, gz = ground
    t_in = (np.stack([gx[inl], gz[inl]], axis=1) - centre) @ t_dir
    t_in = t_in[np.isfinite(t_in)]
    if t_in.size < 10:
        return False
    t_s = (sg - centre) @ t_dir
    reach = cfg.background_seed_reach_m
    lo, hi = np.percentile(t_in, [2.0, 98.0])
    return bool(lo < float(np.min(t_s)) - reach and hi > float(np.max(t_s)) + reach)


def _band_of(zz: np.ndarray, cfg: ExtractionConfig) -> np.ndarray:
    """A background plane's inlier band at depths `zz`, metres."""
    return np.maximum(cfg.background_band_m, cfg.background_band_sigmas * kinect_sigma_z_m(zz))


@np.errstate(invalid="ignore", divide="ignore")
def _ground_arrays(
    ps: np.ndarray, normals: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(ground x, ground z) grids, the flat (N, 2) ground positions and unit ground normals."""
    gx, gz = ps[..., GROUND_AXES[0]], ps[..., GROUND_AXES[1]]
    gf = np.stack([gx.ravel(), gz.ravel()], axis=1)
    ng = np.stack([normals[..., GROUND_AXES[0]].ravel(), normals[..., GROUND_AXES[1]].ravel()], 1)
    return gx, gz, gf, ng / np.linalg.norm(ng, axis=1, keepdims=True)


def _background_planes(
    p_level: np.ndarray,
    z: np.ndarray,
    keep: np.ndarray,
    inside: np.ndarray,
    cfg: ExtractionConfig,
    seeds: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, list[_Plane]]:
    """Points of background vertical planes (walls behind the object) in an organized crop.

    On a sub-grid of at most `background_max_points` points: RANSAC of lines on the ground
    projection of the vertical-surface points (normal within `plane_max_tilt_deg` of
    horizontal), `max_background_planes` rounds, each on the points no earlier plane
    explained. A plane is background when almost nothing of the region lies behind it
    (`background_max_behind`) and its inliers are seen beyond `background_min_sides` sides of
    the quad, or it fills a quarter of the quad with 15% of the quad's points before it. Its
    inliers are then removed on the full grid, but for those whose normal says they are not
    on it (a desk top reaching the wall).

    Args:
        p_level: (H, W, 3) level-frame points, metres (NaN = none).
        z: (H, W) depth, metres, for the noise band.
        keep: (H, W) bool, candidate points (floor already removed).
        inside: (H, W) bool, the quad's pixels.
        cfg: thresholds.
        seeds: the 2D stage's seeds ((M, 2) level ground positions, (M,) depths, m) or
            None; a wall behind all of them is background too (`_behind_the_seeds`).

    Returns:
        ((H, W) bool mask of the points to remove, the planes examined).
    """
    removed = np.zeros(keep.shape, dtype=bool)
    planes: list[_Plane] = []
    n_keep = int(np.count_nonzero(keep))
    if n_keep < 50:
        return removed, planes
    f = max(1, math.ceil(math.sqrt(n_keep / cfg.background_max_points)))
    ps, zs, ks, ins = p_level[::f, ::f], z[::f, ::f], keep[::f, ::f], inside[::f, ::f]
    k_n = max(1, round(3 / f))
    normals = _unit_normals(ps, k=k_n)
    vert = ks & (np.abs(normals[..., DOWN_AXIS]) <= math.sin(math.radians(cfg.plane_max_tilt_deg)))
    flat_idx = np.flatnonzero(vert)
    if flat_idx.size < 50:
        return removed, planes
    gx, gz, gf, ngf = _ground_arrays(ps, normals)
    band = _band_of(zs, cfg)
    band_f = band.ravel()
    band_full: np.ndarray | None = None
    rng = np.random.default_rng(0)  # deterministic: the same frame gives the same cloud
    sample = flat_idx if flat_idx.size <= 400 else rng.choice(flat_idx, 400, replace=False)
    avail = np.ones(sample.size, dtype=bool)
    strips = _ring_strips(ins)
    seeds_g = _seed_bands(seeds, cfg)
    n_hyp = min(cfg.num_iterations, 100)
    for _ in range(cfg.max_background_planes):
        cand = sample[avail]
        if cand.size < 30:
            break
        # Hypotheses are scored and refitted in half the band: a wall 6 cm behind a desk's
        # modesty panel is 4 filtered sigmas away at 4 m, well inside the full band, and a
        # line between them would gather more inliers than either.
        fit = _fit_wall_line(gf[cand], 0.5 * band_f[cand], ngf[cand], rng, n_hyp)
        if fit is None:
            break
        centre, n_w = fit
        sd = (gx - centre[0]) * n_w[0] + (gz - centre[1]) * n_w[1]
        inl = ks & (np.abs(sd) < band)
        avail &= ~inl.ravel()[sample]
        plane = _judge_plane(centre, n_w, sd, band, inl, ks, ins, strips, cfg, seeds_g, (gx, gz))
        planes.append(plane)
        if not plane.background:
            continue
        if band_full is None:
            band_full = _band_of(z, cfg)
        removed |= _wall_cut(p_level, keep, band_full, ps, zs, ks, normals, f, k_n, centre, n_w)
        if np.count_nonzero(avail) < 0.2 * avail.size:
            break  # the walls explain (almost) every vertical point
    return removed, planes
