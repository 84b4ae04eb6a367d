"""Cluster selection: connected components, the wall band, the door frame, the IoU choice."""

from __future__ import annotations

import logging
import math

import cv2
import numpy as np

from .extraction_config import ExtractionConfig
from .transforms import DOWN_AXIS, GROUND_AXES

log = logging.getLogger(__name__)


def no_cluster_reason(counts: np.ndarray, cfg: ExtractionConfig) -> str:
    """The reason code when no cluster was chosen: which side of the size test failed.

    ``too_many_points``: no cluster is within [min_cluster_size, max_cluster_size] and the
    largest is above the cap (the object fills the view: too close, or merged with a wall
    or the floor); ``too_few_points`` otherwise.

    Args:
        counts: (K,) points (voxel-equivalent on the image path) per cluster.
        cfg: the size limits.
    """
    counts = np.asarray(counts, dtype=np.float64)
    admissible = (counts >= cfg.min_cluster_size) & (counts <= cfg.max_cluster_size)
    if counts.size and not admissible.any() and counts.max() > cfg.max_cluster_size:
        return "too_many_points"
    return "too_few_points"


def select_clusters(
    counts: np.ndarray,
    mean_z: np.ndarray,
    fill: np.ndarray,
    cfg: ExtractionConfig,
    sides: np.ndarray | None = None,
) -> tuple[list[int], int]:
    """Choose the object's cluster(s) among candidates.

    Args:
        counts: (K,) voxel-equivalent points per cluster.
        mean_z: (K,) mean depth per cluster, metres.
        fill: (K,) how well each cluster fills the 2D region (0..1).
        cfg: selection parameters.
        sides: (K, 2) bool, the cluster reaches the left / right `side_fraction` of the region
            (for 'sides': a door's jambs stand at the quadrilateral's sides, what is seen
            through the opening in its middle).

    Returns:
        (indices of the chosen clusters — the selected one first, then those merged with it
        — and the number of admissible clusters).
    """
    ok = (counts >= cfg.min_cluster_size) & (counts <= cfg.max_cluster_size)
    n_ok = int(np.count_nonzero(ok))
    if n_ok == 0:
        return [], 0
    idx = np.flatnonzero(ok)
    if cfg.selection == "fill":
        best = int(idx[np.argmax(fill[idx])])
    elif cfg.selection in ("sides", "plane") and sides is not None and np.any(sides[idx]):
        picks = []
        for j in (0, 1):
            on = idx[sides[idx, j]]
            if on.size:
                picks.append(int(on[np.argmax(counts[on])]))
        best = max(picks, key=lambda i: counts[i])
        chosen = [best]
        chosen += [
            i for i in picks
            if i != best and abs(mean_z[i] - mean_z[best]) <= max(cfg.merge_depth_m, 0.0)
        ]  # fmt: skip
        return chosen, n_ok
    elif cfg.selection == "farthest":
        # Occluders stand in front of the object: among the big clusters take the farthest.
        big = idx[counts[idx] >= cfg.farthest_min_ratio * counts[idx].max()]
        best = int(big[np.argmax(mean_z[big])])
    else:
        best = int(idx[np.argmax(counts[idx])])
    chosen = [best]
    if cfg.merge_depth_m > 0:
        near = (np.abs(mean_z - mean_z[best]) <= cfg.merge_depth_m) & (
            counts >= cfg.merge_min_points
        )
        near &= counts <= cfg.max_cluster_size
        chosen += [int(i) for i in np.flatnonzero(near) if i != best]
    return chosen, n_ok


def _wall_band(
    p_level: np.ndarray,
    keep: np.ndarray,
    cfg: ExtractionConfig,
    apply_to: np.ndarray | None = None,
) -> np.ndarray | None:
    """'plane' selection (doors): the points near the wall line through both side strips.

    A door's jambs stand at the quadrilateral's left and right sides; the line on the ground
    through the median points of the two side strips is the wall, and the points within
    `plane_band_m` of it are the door (what is seen through the opening is farther).

    Args:
        p_level: (H, W, 3) level-frame points.
        keep: (H, W) bool, the candidate points whose side strips give the line.
        cfg: band parameters.
        apply_to: (H, W) bool, the points the band is taken from (default `keep`).
    """
    w = keep.shape[1]
    strip = max(1, int(cfg.side_fraction * w))
    g = p_level[..., [0, 2]]
    meds = []
    for sl in (slice(0, strip), slice(w - strip, w)):
        sel = keep[:, sl]
        if np.count_nonzero(sel) < 20:
            return None
        pts = g[:, sl][sel]
        # The nearest dense layer of the strip: the jamb / wall, not what is seen past it.
        zq = np.percentile(pts[:, 1], 25)
        pts = pts[np.abs(pts[:, 1] - zq) < 0.3]
        meds.append(np.median(pts, axis=0))
    d = meds[1] - meds[0]
    n_len = float(np.linalg.norm(d))
    if n_len < 0.2:
        return None
    normal = np.array([-d[1], d[0]]) / n_len
    dist = np.abs((g - meds[0]) @ normal)
    with np.errstate(invalid="ignore"):
        return (keep if apply_to is None else apply_to) & (dist < cfg.plane_band_m)


def _proud_band(
    coord: np.ndarray,
    offset: np.ndarray,
    lo: float,
    hi: float,
    width_m: float,
    cfg: ExtractionConfig,
) -> float | None:
    """Where a band `width_m` wide standing proud of its surroundings begins, within [lo, hi].

    A matched filter on the profile of median offsets (1 cm bins): the band's mean minus the
    mean of the band's width on either side. Returns the band's start (its low-coordinate
    edge), or None when no band stands out by `frame_min_proud_m` and by 3 noise levels.
    """
    b = 0.01
    edges = np.arange(lo - 2 * width_m, hi + 2 * width_m + b, b)
    if edges.size < 8:
        return None
    idx = np.clip(((coord - edges[0]) / b).astype(np.int64), 0, edges.size - 1)
    # Median per bin, vectorized: sort by (bin, offset), take each bin's middle element.
    order = np.lexsort((offset, idx))
    counts = np.bincount(idx, minlength=edges.size)
    starts_b = np.concatenate([[0], np.cumsum(counts)[:-1]])
    mid_val = offset[order][np.minimum(starts_b + counts // 2, max(offset.size - 1, 0))]
    prof = np.where(counts >= 10, mid_val, np.nan)
    w = max(2, round(width_m / b))
    base = np.nanmedian(prof)
    d = np.nan_to_num(prof - base)
    cs = np.concatenate([[0.0], np.cumsum(d)])
    starts = np.arange(w, edges.size - 2 * w)
    if starts.size == 0:
        return None
    inner = (cs[starts + w] - cs[starts]) / w
    flank = (cs[starts] - cs[starts - w] + cs[starts + 2 * w] - cs[starts + w]) / (2 * w)
    score = inner - flank
    ok = (edges[starts] >= lo - b) & (edges[starts] + width_m <= hi + b)
    if not ok.any():
        return None
    score = np.where(ok, score, -np.inf)
    i = int(np.argmax(score))
    # The score's noise from the bins' spread about the wall (robust to the bands themselves):
    # a mean of w bins less a mean of 2w.
    inr = np.isfinite(prof) & (edges >= lo) & (edges <= hi)
    noise = 1.4826 * float(np.median(np.abs(prof[inr] - base))) if inr.any() else math.inf
    need = max(cfg.frame_min_proud_m, 3.0 * noise * math.sqrt(1.5 / w))
    if not score[i] >= need:
        return None
    return float(edges[starts[i]])


def _door_frame(
    p_level: np.ndarray,
    wall: np.ndarray,
    inside: np.ndarray,
    floor_y_m: float | None,
    cfg: ExtractionConfig,
) -> np.ndarray | None:
    """The door-plane points between the outer edges of the frame's jambs.

    A closed door is flush with its wall: only the frame, standing proud of the wall by a
    centimetre or two, tells where the door ends. Its jambs are found as bands
    `frame_jamb_width_m` wide standing proud of the wall in the outer thirds of the band
    (profile of offsets toward the camera at 0.3-1.8 m height), its head as such a band in the
    upper part; without a head the quad (`inside`) bounds the top. None when the two jambs
    are not found.
    """
    rows, cols = np.nonzero(wall)
    if rows.size < 200 or floor_y_m is None:
        return None
    p = p_level[rows, cols]
    g = p[:, list(GROUND_AXES)]
    c = g.mean(axis=0)
    _, _, vt = np.linalg.svd(g - c, full_matrices=False)
    e, n = vt[0], vt[1]
    if float(n @ -c) < 0:
        n = -n  # toward the camera
    u, off = (g - c) @ e, (g - c) @ n
    h = floor_y_m - p[:, DOWN_AXIS]
    mid = (h > 0.3) & (h < 1.8)
    if np.count_nonzero(mid) < 200:
        return None
    lo, hi = np.percentile(u[mid], [0.5, 99.5])
    span = hi - lo
    wj = cfg.frame_jamb_width_m
    left = _proud_band(u[mid], off[mid], lo, lo + span / 3, wj, cfg)
    right = _proud_band(u[mid], off[mid], hi - span / 3, hi, wj, cfg)
    if left is None or right is None or right + wj - left < cfg.frame_min_length_m:
        log.debug("event=door_frame_not_found left=%s right=%s", left, right)
        return None
    keep = (u >= left) & (u <= right + wj)
    between = keep & (u > left + wj) & (u < right)
    top = np.percentile(h[keep], 99.5)
    head = None
    if np.count_nonzero(between) > 200:
        head = _proud_band(h[between], off[between], top - 0.6, top, 0.05, cfg)
    if head is not None:
        keep &= h <= head + 0.05
    else:
        in_q = inside[rows, cols]
        if in_q.any():
            keep &= h <= float(np.max(h[in_q]))
    log.debug(
        "event=door_frame left_m=%.3f right_m=%.3f kept=%d of=%d",
        left,
        right + wj,
        int(np.count_nonzero(keep)),
        keep.size,
    )
    out = np.zeros_like(wall)
    out[rows[keep], cols[keep]] = True
    return out


def _reach_kernel(cfg: ExtractionConfig, toward_xz: np.ndarray) -> np.ndarray:
    """Dilation kernel of the 'iou' merge on the ground grid (axes level x, z).

    Every cell within `footprint_reach_m`, and those up to `footprint_reach_behind_m` farther
    away from the camera (along the direction of `toward_xz` from the level origin): what is
    seen of a desk through its knee space stands behind its front, a neighbour beside it.
    """
    c = cfg.footprint_cell_m
    r_lat = cfg.footprint_reach_m / c
    r_far = max(cfg.footprint_reach_behind_m, cfg.footprint_reach_m) / c
    big = math.ceil(max(r_lat, r_far))
    o = np.arange(-big, big + 1, dtype=np.float64)
    ox, oz = np.meshgrid(o, o, indexing="ij")
    norm = float(np.hypot(*toward_xz))
    d = np.asarray(toward_xz, dtype=np.float64) / norm if norm > 1e-9 else np.array([0.0, 1.0])
    along = ox * d[0] + oz * d[1]
    perp = np.abs(-ox * d[1] + oz * d[0])
    # dst(p) = max src(p + o): a cell t behind the footprint is reached through o = -t d.
    k = (np.maximum(np.abs(ox), np.abs(oz)) <= r_lat) | (
        (perp <= r_lat) & (along >= -r_far) & (along <= r_lat)
    )
    return k.astype(np.uint8)


#: Width of the columns across the view in which `_behind_kernel` measures a group's depth, m.
_BEHIND_COLUMN_M = 0.1


def _behind_kernel(
    cfg: ExtractionConfig, toward: np.ndarray, cells: np.ndarray, shape: tuple[int, int]
) -> np.ndarray:
    """The reach kernel with `footprint_reach_behind_m` counted from the group's front.

    What is seen of a desk through its knee space stands within its depth behind its front:
    once the group holds the top (its footprint the desk's whole depth), nothing far behind it
    is the desk's (the bookcase behind a desk, seen through the knee space, within 0.7 m of
    the top's back edge).

    Args:
        cfg: `footprint_reach_m`, `footprint_reach_behind_m`, `footprint_cell_m`.
        toward: (2,) the direction away from the camera on the ground (level x, z).
        cells: flat indices of the group's cells in a grid of `shape` (axes level x, z).
    """
    c = cfg.footprint_cell_m
    d = toward / max(float(np.hypot(*toward)), 1e-9)
    x, z = (cells // shape[1]) * c, (cells % shape[1]) * c
    along, across = x * d[0] + z * d[1], -x * d[1] + z * d[0]
    depth = 0.0
    if along.size:
        # The group's depth seen from the camera, column by column across the view (a desk
        # turned 30° spans 1.1 m along the view over its width, 0.7 m at any one place):
        # where the top is seen whole, the desk's depth is known.
        col = np.floor((across - across.min()) / _BEHIND_COLUMN_M).astype(np.int64)
        lo = np.full(col.max() + 1, np.inf)
        hi = np.full(col.max() + 1, -np.inf)
        np.minimum.at(lo, col, along)
        np.maximum.at(hi, col, along)
        depth = float(np.percentile((hi - lo)[np.isfinite(lo)], 90.0))
    behind = max(cfg.footprint_reach_behind_m - depth, 0.0)
    return _reach_kernel(cfg.model_copy(update={"footprint_reach_behind_m": behind}), toward)


def _grow_group(
    group: np.ndarray,
    g_in: float,
    g_all: float,
    a_in: np.ndarray,
    a_all: np.ndarray,
    q_area: float,
    occ: np.ndarray,
    cells_u: np.ndarray,
    shape: tuple[int, int],
    kernel: np.ndarray,
    behind: tuple[ExtractionConfig, np.ndarray, np.ndarray] | None = None,
) -> tuple[float, float]:
    """Adds to `group` (in place), one at a time, the cluster within the reach kernel of the
    group's footprint that raises the IoU most, while one does; returns the group's pixels
    inside the quad and in all. `behind` (config, direction away from the camera, (K,) bool
    candidates the seeds lie on) counts the reach behind from the group's front for the
    unseeded candidates (`_behind_kernel`); a seeded one (the desk's half beyond an occluder)
    keeps the whole reach."""
    nx, nz = shape
    while not group.all():
        new_iou = (g_in + a_in) / (g_all + a_all + q_area - g_in - a_in)
        gain = np.where(~group, new_iou - g_in / (g_all + q_area - g_in), -1.0)
        if gain.max() <= 0:
            break
        foot = np.zeros(nx * nz, dtype=np.uint8)
        foot[cells_u[occ[group].max(axis=0) > 0]] = 1
        dil = cv2.dilate(foot.reshape(nx, nz), kernel).ravel()[cells_u].astype(np.float32)
        reached = (occ @ dil) > 0
        if behind is not None:
            front = _behind_kernel(behind[0], behind[1], np.flatnonzero(foot), (nx, nz))
            dil_f = cv2.dilate(foot.reshape(nx, nz), front).ravel()[cells_u].astype(np.float32)
            reached = np.where(behind[2], reached, (occ @ dil_f) > 0)
        gain[~reached] = -1.0
        c = int(np.argmax(gain))
        if gain[c] <= 0:
            break
        group[c] = True
        g_in, g_all = g_in + a_in[c], g_all + a_all[c]
    return g_in, g_all


def _footprint_cells(
    kk_all: np.ndarray, g_level: np.ndarray, k: int, cfg: ExtractionConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[int, int], np.ndarray, np.ndarray]:
    """The ground cells of `k` candidates' footprints.

    Returns (kk, g, lo, (nx, nz), cells_u, occ): the sampled pixels' candidates and ground
    points, the grid's origin and shape, the occupied cells' flat indices, and the (k, cells)
    occupancy.
    """
    # Footprints: every 4th pixel is plenty for 4 cm cells at about 1 cm spacing.
    pix = np.flatnonzero(kk_all >= 0)[::4]
    kk = kk_all[pix]
    g = g_level.reshape(-1, 2)[pix]
    lo = g.min(axis=0)
    ij = ((g - lo) / cfg.footprint_cell_m).astype(np.int64)
    nx, nz = int(ij[:, 0].max()) + 1, int(ij[:, 1].max()) + 1
    cells_u, inv = np.unique(ij[:, 0] * nz + ij[:, 1], return_inverse=True)
    occ = np.zeros((k, cells_u.size), dtype=np.float32)
    occ[kk, inv.ravel()] = 1.0
    return kk, g, lo, (nx, nz), cells_u, occ


def _select_iou(
    labels: np.ndarray,
    n_labels: int,
    inside: np.ndarray,
    g_level: np.ndarray,
    counts: np.ndarray,
    cfg: ExtractionConfig,
    seeded: np.ndarray | None = None,
) -> tuple[list[int], int]:
    """'iou' selection: the group of clusters whose pixels best match the quadrilateral.

    Each admissible cluster (size within the limits, touching the quad) forms a group with the
    clusters at least `footprint_merge_fraction` of whose ground cells lie in its footprint
    (what the image separates but stands on one footprint: a desk's back legs under its top);
    the group whose pixel mask has the largest intersection-over-union with the quad is the
    seed. Clusters whose footprint comes within `footprint_reach_m` of the group's are then
    added one at a time while that raises the IoU (a leg the image cut off at a thin, partly
    unseen edge). A neighbour partly inside the quad loses by what it has outside; the
    background planes were removed before.

    Args:
        labels: (H, W) int component labels, 0 = none.
        n_labels: number of labels including 0.
        inside: (H, W) bool, the quad's pixels.
        g_level: (H, W, 2) ground coordinates (level x, z), metres.
        counts: (n_labels - 1,) voxel-equivalent points per component.
        cfg: selection parameters.
        seeded: (n_labels,) bool, components the 2D stage's seeds lie on, or None: with it,
            unseeded ones reach only `footprint_reach_behind_m` behind the group's front.

    Returns:
        (chosen component indices — 0-based, the seed first — and the number admissible).
    """
    flat = labels.ravel()
    area = np.bincount(flat, minlength=n_labels)[1:].astype(np.float64)
    area_in = np.bincount(flat[inside.ravel()], minlength=n_labels)[1:].astype(np.float64)
    seed_ok = (counts >= cfg.min_cluster_size) & (counts <= cfg.max_cluster_size) & (area_in > 0)
    if not seed_ok.any():
        return [], 0
    # Candidates: the admissible clusters and smaller pieces that may belong to them.
    cand_ok = (counts >= min(cfg.merge_min_points, cfg.min_cluster_size)) & (area_in > 0)
    cand_ok &= counts <= cfg.max_cluster_size
    idx = np.flatnonzero(cand_ok)
    is_seed = seed_ok[idx]
    a_in, a_all = area_in[idx], area[idx]
    q_area = float(np.count_nonzero(inside))
    if idx.size == 1:
        return [int(idx[0])], 1
    remap = np.full(n_labels, -1, dtype=np.int64)
    remap[idx + 1] = np.arange(idx.size)
    kk_all = remap[flat]
    kk, g, lo, (nx, nz), cells_u, occ = _footprint_cells(kk_all, g_level, idx.size, cfg)
    shared = occ @ occ.T  # (K, K) ground cells in common
    n_cells = np.maximum(np.diag(shared), 1.0)
    member = shared / n_cells[None, :] >= cfg.footprint_merge_fraction  # [a, b]: b under a
    inter = member @ a_in
    iou = inter / (member @ a_all + q_area - inter)
    iou[~is_seed] = -1.0
    best = int(np.argmax(iou))
    group = member[best].copy()
    group[best] = True
    g_in, g_all = float(a_in[group].sum()), float(a_all[group].sum())
    toward = g[np.isin(kk, np.flatnonzero(group))].mean(axis=0) if group.any() else lo
    behind = None
    if seeded is not None and cfg.footprint_reach_behind_m > 0:
        behind = (cfg, toward, seeded[idx + 1])
    g_in, g_all = _grow_group(
        group, g_in, g_all, a_in, a_all, q_area, occ, cells_u, (nx, nz),
        _reach_kernel(cfg, toward), behind,
    )  # fmt: skip
    chosen = [int(idx[best])] + [int(idx[b]) for b in np.flatnonzero(group) if b != best]
    log.debug(
        "event=select_iou clusters=%d best=%d iou=%.3f merged=%d",
        idx.size,
        int(idx[best]),
        g_in / (g_all + q_area - g_in),
        len(chosen) - 1,
    )
    return chosen, int(np.count_nonzero(is_seed))
