"""Selection seeded by 2D evidence: the clusters the verified keypoints lie on, nothing else.

The 2D stage's homography inliers (and, in tracked mode, the points the tracker carried) are
pixels that lie on the object: their depths say where it is, whatever else fills the
quadrilateral (a training photo's margin makes the quad larger than the object, and the
furniture behind it fills the margin). The selection:

1. each seed is looked up on the filtered crop (the pixel or a neighbour within one stride
   cell still kept after floor, support and background removal); too few seeds on kept depth
   is a `reason` (``too_few_seeds``), never a guess;
2. the cluster holding most seeds is the object, with the clusters that stand with it on the
   ground (seeded ones within `seed_join_m` of its footprint, or `footprint_reach_behind_m`
   behind it; unseeded ones mostly within that reach); when they hold less than
   `seed_agreement` of the seeds, the seeds disagree (``seeds_disagree``: they are spread
   over unrelated objects);
3. within the chosen clusters, creases (neighbour normals more than `crease_deg` apart) split
   the surface into faces: the faces holding a seed are kept, and the unseeded faces whose
   ground footprint lies under a kept face's (a desk's legs under its top, a box's sides under
   its lid); an unseeded face beside the object (a box touching a laptop) goes;
4. points farther than `seed_depth_band_m` beyond the farthest seed (or nearer than it before
   the nearest) are dropped: the object's depth band.
"""

from __future__ import annotations

import logging
import math

import cv2
import numpy as np

from .errors import BadInputError, ExtractionError
from .extraction_config import ExtractionConfig
from .planes import _unit_normals
from .selection import _reach_kernel
from .transforms import DOWN_AXIS, GROUND_AXES, kinect_sigma_z_m

log = logging.getLogger(__name__)


def validate_seeds(seeds_px: object, width: int, height: int) -> np.ndarray | None:
    """(N, 2) float64 seed pixels inside the image, or None when no seeds were given.

    Raises:
        BadInputError: seeds of the wrong shape or type (reason ``bad_seeds``).
    """
    if seeds_px is None:
        return None
    try:
        s = np.asarray(seeds_px, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise BadInputError(f"seeds_px: not numbers ({exc})", reason="bad_seeds") from None
    if s.size == 0:
        return np.zeros((0, 2))
    if s.ndim != 2 or s.shape[1] != 2:
        raise BadInputError(
            f"seeds_px: expected (N, 2) pixels, got shape {s.shape}", reason="bad_seeds"
        )
    ok = np.all(np.isfinite(s), axis=1)
    ok &= (s[:, 0] >= 0) & (s[:, 0] <= width - 1) & (s[:, 1] >= 0) & (s[:, 1] <= height - 1)
    return s[ok]


def seeds_on_grid(
    seeds_px: np.ndarray, u0: int, v0: int, step: int, shape: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray]:
    """The seeds' (row, col) on a crop sampled every `step` pixels from (u0, v0); those
    outside the crop are left out."""
    cols = np.rint((seeds_px[:, 0] - u0) / step).astype(np.int64)
    rows = np.rint((seeds_px[:, 1] - v0) / step).astype(np.int64)
    ok = (rows >= 0) & (rows < shape[0]) & (cols >= 0) & (cols < shape[1])
    return rows[ok], cols[ok]


def _snap(keep: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each seed on a kept pixel: its own, else the first kept one of its 8 neighbours;
    seeds with none are dropped (no reading, floor, background)."""
    h, w = keep.shape
    out_r, out_c = [], []
    offsets = [(0, 0), (0, 1), (1, 0), (0, -1), (-1, 0), (1, 1), (1, -1), (-1, 1), (-1, -1)]
    for r, c in zip(rows.tolist(), cols.tolist(), strict=True):
        for dr, dc in offsets:
            rr, cc = r + dr, c + dc
            if 0 <= rr < h and 0 <= cc < w and keep[rr, cc]:
                out_r.append(rr)
                out_c.append(cc)
                break
    return np.asarray(out_r, dtype=np.int64), np.asarray(out_c, dtype=np.int64)


def _creases(
    p_level: np.ndarray, z: np.ndarray, region: np.ndarray, cfg: ExtractionConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Pixels of `region` where the surface folds (a 4-neighbour's normal more than
    `crease_deg` away, sign-free, or no normal at all), and the (H, W, 3) normals."""
    crease_deg = cfg.crease_deg
    n = _unit_normals(p_level, k=2)
    cos_max = math.cos(math.radians(crease_deg))
    fold = np.zeros(region.shape, dtype=bool)
    with np.errstate(invalid="ignore"):
        dot_u = np.abs(np.sum(n[:, 1:] * n[:, :-1], axis=-1))
        dot_v = np.abs(np.sum(n[1:] * n[:-1], axis=-1))
        bu = ~(dot_u >= cos_max)  # NaN (no normal) counts as a fold
        bv = ~(dot_v >= cos_max)
    fold[:, 1:] |= bu
    fold[:, :-1] |= bu
    fold[1:] |= bv
    fold[:-1] |= bv
    # Off the plane: a neighbour farther from a pixel's tangent plane than the noise (two
    # tops at different heights joined at a grazing edge have the same normal).
    tol = np.asarray(cfg.seed_plane_tol_m + 3.0 * kinect_sigma_z_m(np.nan_to_num(z, nan=1.0)))
    with np.errstate(invalid="ignore"):
        du = p_level[:, 1:] - p_level[:, :-1]
        dv = p_level[1:] - p_level[:-1]
        ou = np.maximum(np.abs(np.sum(n[:, :-1] * du, -1)), np.abs(np.sum(n[:, 1:] * du, -1)))
        ov = np.maximum(np.abs(np.sum(n[:-1] * dv, -1)), np.abs(np.sum(n[1:] * dv, -1)))
        bu = ou > np.minimum(tol[:, 1:], tol[:, :-1])
        bv = ov > np.minimum(tol[1:], tol[:-1])
    fold[:, 1:] |= bu
    fold[:, :-1] |= bu
    fold[1:] |= bv
    fold[:-1] |= bv
    return fold & region, n


def _normals_resolve(
    chosen: np.ndarray, z: np.ndarray, p_level: np.ndarray, cfg: ExtractionConfig
) -> bool:
    """True when the depth noise tilts a normal (central differences 2 grid steps each side)
    by less than half `crease_deg` at the object's median depth (the sensor's sigma after
    the crop's median filter: a median of 9 readings has about 0.42 of their sigma)."""
    zc = z[chosen]
    if zc.size < 20:
        return False
    z_med = float(np.nanmedian(zc))
    both = chosen[:, 1:] & chosen[:, :-1]
    if not both.any():
        return False
    spacing = float(
        np.nanmedian(np.linalg.norm(p_level[:, 1:][both] - p_level[:, :-1][both], axis=-1))
    )
    # The crop's median filter (3x3 at least) leaves about 0.42 of the sensor's sigma.
    sigma = 0.42 * float(kinect_sigma_z_m(z_med))
    tilt = math.degrees(math.atan2(math.sqrt(2.0) * sigma, 4.0 * spacing))
    return tilt < 0.5 * cfg.crease_deg


def _with_rims(
    kept: np.ndarray,
    dropped: np.ndarray,
    chosen: np.ndarray,
    p_level: np.ndarray,
    normals: np.ndarray,
    cfg: ExtractionConfig,
) -> np.ndarray:
    """The kept faces and the pixels between faces that belong with them: nearer a kept
    face than a dropped one and on its tangent plane (or, without normals, near in 3D)."""
    d_kept, near = cv2.distanceTransformWithLabels(
        (~kept).astype(np.uint8), cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL
    )
    d_drop = cv2.distanceTransform((~dropped).astype(np.uint8), cv2.DIST_L2, 5)
    between = chosen & ~kept & ~dropped & (d_kept < d_drop)
    # A pixel between faces joins a kept face only on its plane: the nearest kept pixel's
    # tangent plane passes within the noise of it (the lid's rim does; the narrow end of a
    # box touching it, all fold at this stride, does not).
    kr, kc = np.nonzero(kept)
    at = np.zeros(int(near.max()) + 1, dtype=np.int64)
    at[near[kr, kc]] = np.arange(kr.size)
    br, bc = np.nonzero(between)
    j = at[near[br, bc]]
    p0, n0 = p_level[kr[j], kc[j]], normals[kr[j], kc[j]]
    off = np.abs(np.sum((p_level[br, bc] - p0) * n0, axis=-1))
    tol = cfg.seed_plane_tol_m + 3.0 * kinect_sigma_z_m(np.abs(p0[:, 2]))
    # Where either has no normal, nearness in 3D decides: within the depth-jump threshold
    # per pixel of distance (the shelf's pixels above a box's top edge are not).
    gap = np.linalg.norm(p_level[br, bc] - p0, axis=-1)
    jump = cfg.depth_jump_m + cfg.depth_jump_per_m2 * p0[:, 2] ** 2
    near_3d = gap <= jump * np.maximum(d_kept[br, bc], 1.0)
    with np.errstate(invalid="ignore"):
        on_plane = np.where(np.isfinite(off), off <= tol, near_3d)
    out = kept.copy()
    out[br[on_plane], bc[on_plane]] = True
    return out


def _faces(
    chosen: np.ndarray,
    z: np.ndarray,
    p_level: np.ndarray,
    rows: np.ndarray,
    cols: np.ndarray,
    cfg: ExtractionConfig,
) -> np.ndarray:
    """The seeded faces of `chosen` and the unseeded ones standing under them (step 3).

    Only where the normals can tell faces apart: when the sensor's noise over the normals'
    stencil (two grid steps each side) tilts them by more than half `crease_deg`, noise
    would fold every pixel (a desk 4 m away), and `chosen` is returned whole.
    """
    if not _normals_resolve(chosen, z, p_level, cfg):
        return chosen
    fold, normals = _creases(p_level, z, chosen, cfg)
    n_lab, lab = cv2.connectedComponents((chosen & ~fold).astype(np.uint8), connectivity=4)
    if n_lab <= 2:
        return chosen
    seeded = np.zeros(n_lab, dtype=bool)
    seeded[lab[rows, cols]] = True
    seeded[0] = False
    if not seeded.any():  # every seed on a fold: nothing to split by
        return chosen
    g = p_level[..., list(GROUND_AXES)].reshape(-1, 2)
    flat = lab.ravel()
    on = flat > 0
    flat, g = flat[on], g[on]
    cell = cfg.footprint_cell_m
    lo = g.min(axis=0)
    ij = ((g - lo) / cell).astype(np.int64)
    shape = (int(ij[:, 0].max()) + 1, int(ij[:, 1].max()) + 1)
    seeded_foot = np.zeros(shape, dtype=np.uint8)
    mine = seeded[flat]
    seeded_foot[ij[mine, 0], ij[mine, 1]] = 1
    # One cell of slack: a face's edge and the top above it fall in neighbouring cells.
    foot = np.asarray(cv2.dilate(seeded_foot, np.ones((3, 3), np.uint8)))
    under = np.bincount(flat, weights=foot[ij[:, 0], ij[:, 1]], minlength=n_lab)
    size = np.maximum(np.bincount(flat, minlength=n_lab), 1)
    keep_lab = seeded | (under / size >= cfg.footprint_merge_fraction)
    keep_lab[0] = False
    keep_lab |= _over_kept(flat, ij, shape, keep_lab, size, cfg)
    # Only a substantial face is dropped (a box beside the object); slivers between faces
    # and the rims, where normals straddle the object's outline, go with the nearer side.
    big = size >= max(10.0, cfg.seed_face_min_fraction * float(np.count_nonzero(chosen)))
    drop_lab = ~keep_lab & big
    drop_lab[0] = False
    if not drop_lab.any():
        return chosen
    kept, dropped = keep_lab[lab], drop_lab[lab]
    out = _with_rims(kept, dropped, chosen, p_level, normals, cfg)
    # What the cut left hanging on the dropped side is not connected to a kept face.
    n_out, lab_out = cv2.connectedComponents(out.astype(np.uint8), connectivity=4)
    attached = np.zeros(n_out, dtype=bool)
    attached[lab_out[kept & out]] = True
    attached[0] = False
    out = attached[lab_out]
    log.debug(
        "event=seed_faces faces=%d seeded=%d kept=%d dropped=%d",
        n_lab - 1,
        int(seeded.sum()),
        int(keep_lab.sum()),
        int(drop_lab.sum()),
    )
    return out


def _over_kept(
    flat: np.ndarray,
    ij: np.ndarray,
    shape: tuple[int, int],
    keep_lab: np.ndarray,
    size: np.ndarray,
    cfg: ExtractionConfig,
) -> np.ndarray:
    """(n_faces,) bool: unseeded faces under whose footprint the kept faces stand (an
    object's unseeded top over its textured front).

    Args:
        flat: (N,) face label of each point; ij: (N, 2) its ground cell; shape: the grid's.
        keep_lab: (n_faces,) the faces kept so far; size: (n_faces,) points per face.
    """
    out = np.zeros(keep_lab.shape, dtype=bool)
    kept_pts = keep_lab[flat]
    n_kept = int(np.count_nonzero(kept_pts))
    if n_kept == 0:
        return out
    kept_cells = ij[kept_pts, 0] * shape[1] + ij[kept_pts, 1]
    slack = np.ones((3, 3), np.uint8)
    for k in np.flatnonzero(~keep_lab & (size >= 10)):
        if k == 0:
            continue
        foot = np.zeros(shape, dtype=np.uint8)
        mine = flat == k
        foot[ij[mine, 0], ij[mine, 1]] = 1
        covered = cv2.dilate(foot, slack).ravel()[kept_cells]
        out[k] = float(covered.mean()) >= cfg.footprint_merge_fraction
    return out


def _ground_cells(
    keep: np.ndarray, p_level: np.ndarray, cell: float
) -> tuple[np.ndarray, tuple[int, int], np.ndarray]:
    """Each kept pixel's ground cell (flat index into an (nx, nz) grid; -1 elsewhere), the
    grid's shape and origin (level x, z)."""
    g = p_level[..., list(GROUND_AXES)]
    pts = g[keep]
    lo = pts.min(axis=0)
    ij = ((pts - lo) / cell).astype(np.int64)
    shape = (int(ij[:, 0].max()) + 1, int(ij[:, 1].max()) + 1)
    out = np.full(keep.shape, -1, dtype=np.int64)
    out[keep] = ij[:, 0] * shape[1] + ij[:, 1]
    return out, shape, lo


def _same_top(
    touching: np.ndarray,
    group: np.ndarray,
    labels: np.ndarray,
    p_level: np.ndarray,
    cfg: ExtractionConfig,
) -> np.ndarray:
    """(n_labels,) bool: components touching the group whose top is the group's top, within
    `seed_top_m` (the rest of a desk top the pedestal's edge cut off in the image; a box
    beside a laptop has a lower top)."""
    out = np.zeros(touching.shape, dtype=bool)
    cand = np.flatnonzero(touching & ~group)
    if cand.size == 0:
        return out
    up = -p_level[..., DOWN_AXIS]

    def top(mask: np.ndarray) -> float:
        vals = up[mask]
        return float(np.percentile(vals, 98)) if vals.size >= 10 else math.nan

    g_top = top(np.isin(labels, np.flatnonzero(group)))
    for k in cand:
        out[k] = abs(top(labels == k) - g_top) <= cfg.seed_top_m
    return out


def _object_clusters(
    picked: np.ndarray,
    labels: np.ndarray,
    n_labels: int,
    keep: np.ndarray,
    p_level: np.ndarray,
    cfg: ExtractionConfig,
) -> np.ndarray:
    """The components that make one object with the best-supported one (`picked[0]`).

    From the best one, the group grows, a round at a time: a supported component joins when
    its ground footprint reaches the group's within `seed_join_m` (or
    `footprint_reach_behind_m` behind it, seen from the camera: a desk's modesty panel through
    its knee space); an unseeded one when `footprint_merge_fraction` of it stands in that
    reach (a desk's bare legs), or that share of the group stands under it (the desk's top
    over the modesty panel the keypoints were on), or it touches the group with the same top
    (the rest of a desk top). A supported component that never joins is
    another object: its seeds count against the agreement.
    """
    cells, shape, _ = _ground_cells(keep, p_level, cfg.footprint_cell_m)
    on = cells >= 0
    lab_on, cell_on = labels[on], cells[on]
    best = labels == picked[0]
    centre = p_level[best][:, list(GROUND_AXES)].mean(axis=0)
    kernel = _reach_kernel(cfg.model_copy(update={"footprint_reach_m": cfg.seed_join_m}), centre)
    seeded = np.zeros(n_labels, dtype=bool)
    seeded[picked] = True
    size = np.maximum(np.bincount(lab_on, minlength=n_labels), 1)
    # Each component's footprint, as unique (component, cell) pairs.
    pairs = np.unique(lab_on * (shape[0] * shape[1]) + cell_on)
    p_lab, p_cell = pairs // (shape[0] * shape[1]), pairs % (shape[0] * shape[1])
    group = np.zeros(n_labels, dtype=bool)
    group[picked[0]] = True
    for _ in range(8):
        foot = np.zeros(shape[0] * shape[1], dtype=np.uint8)
        foot[cell_on[group[lab_on]]] = 1
        reach = (cv2.dilate(foot.reshape(shape), kernel) > 0).ravel()
        share = np.bincount(lab_on, weights=reach[cell_on], minlength=n_labels) / size
        # The group's cells under each component's footprint, over the group's cells.
        g_cells = np.flatnonzero(foot)
        over_n = np.bincount(p_lab, weights=np.isin(p_cell, g_cells), minlength=n_labels)
        over = over_n / max(g_cells.size, 1)
        join = np.where(
            seeded,
            share > 0,
            (share >= cfg.footprint_merge_fraction) | (over >= cfg.footprint_merge_fraction),
        )
        join |= _same_top(share > 0, group, labels, p_level, cfg)
        join[0] = False
        new = join & ~group
        if not new.any():
            break
        group |= new
    return np.flatnonzero(group)


def _stragglers(
    z: np.ndarray, chosen: np.ndarray, z_lo: float, z_hi: float, cfg: ExtractionConfig
) -> np.ndarray:
    """(H, W) bool: the few chosen points beyond an empty depth gap past the seeds.

    Past the farthest seed (or before the nearest), a gap of at least `seed_gap_m` in depth
    with at most `seed_gap_max_fraction` of the points beyond it: pixels of the surface
    behind, joined at a grazing edge (what grows from the object itself is not a sliver
    behind a gap).
    """
    out = np.zeros(chosen.shape, dtype=bool)
    zc = z[chosen]
    n = zc.size
    if n < 20:
        return out
    order = np.sort(zc)
    for side in (1, -1):
        vals = order if side == 1 else -order[::-1]
        start = z_hi if side == 1 else -z_lo
        past = vals[vals > start]
        if past.size == 0 or past.size > cfg.seed_gap_max_fraction * n:
            continue
        steps = np.diff(np.concatenate([[start], past]))
        big = np.flatnonzero(steps >= cfg.seed_gap_m)
        if big.size == 0:
            continue
        cut = past[big[0]]
        with np.errstate(invalid="ignore"):
            out |= chosen & ((z >= cut) if side == 1 else (z <= -cut))
    return out


def _the_object(
    r: np.ndarray,
    c: np.ndarray,
    labels: np.ndarray,
    n_labels: int,
    keep: np.ndarray,
    p_level: np.ndarray,
    cfg: ExtractionConfig,
    proposal: np.ndarray | None,
) -> tuple[np.ndarray, int, bool]:
    """The object's components: the proposal when the seeds confirm it, else the group of
    the best-supported one. Returns (labels, seeds held, confirmed).

    Raises:
        ExtractionError: ``seeds_disagree``.
    """
    support = np.bincount(labels[r, c], minlength=n_labels)
    support[0] = 0
    confirmed = proposal is not None and support[proposal].sum() >= cfg.seed_agreement * r.size
    if confirmed:
        assert proposal is not None
        joined = np.asarray(proposal, dtype=np.int64)
    else:
        picked = np.flatnonzero(support >= cfg.seed_min_per_cluster)
        picked = picked[np.argsort(-support[picked], kind="stable")]
        joined = picked
        if picked.size:
            joined = _object_clusters(picked, labels, n_labels, keep, p_level, cfg)
    held = int(support[joined].sum())
    if held < cfg.seed_agreement * r.size:
        raise ExtractionError(
            f"the seeds disagree: the best-supported object holds {held} of {r.size} seeds "
            f"(at least {cfg.seed_agreement:.0%} needed), the rest lie on "
            f"{int(np.count_nonzero(support[1:])) - int(np.count_nonzero(support[joined]))} "
            "other surfaces",
            reason="seeds_disagree",
        )
    return joined, held, bool(confirmed)


def select_seeded(
    keep: np.ndarray,
    labels: np.ndarray,
    n_labels: int,
    z: np.ndarray,
    p_level: np.ndarray,
    rows: np.ndarray,
    cols: np.ndarray,
    n_given: int,
    cfg: ExtractionConfig,
    proposal: np.ndarray | None = None,
) -> tuple[np.ndarray, int]:
    """The object's pixels among the components `labels` of `keep`, by the seeds.

    `proposal` (labels) is what the quadrilateral-based selection chose: it stands when it
    holds `seed_agreement` of the seeds (the evidence confirms it), and the seeds choose
    otherwise (it took the furniture behind the object). Either way the seeds then trim it
    (faces beside it, stragglers, the depth band).

    Args:
        keep: (H, W) bool, the filtered points.
        labels: (H, W) int connected components of `keep` (0 = none).
        n_labels: number of labels including 0.
        z: (H, W) depth, metres (NaN = none).
        p_level: (H, W, 3) level-frame points.
        rows, cols: the seeds on the grid (`seeds_on_grid`).
        n_given: seeds the 2D stage gave (for the messages).
        cfg: `min_seeds`, `seed_cluster_fraction`, `seed_agreement`, `crease_deg`,
            `seed_depth_band_m`, `footprint_*`.

    Returns:
        ((H, W) bool chosen pixels, number of clusters chosen).

    Raises:
        ExtractionError: ``too_few_seeds`` or ``seeds_disagree``.
    """
    r, c = _snap(keep, rows, cols)
    if r.size < cfg.min_seeds:
        raise ExtractionError(
            f"{r.size} of {n_given} seeds lie on the object's depth (at least {cfg.min_seeds} "
            "needed): the rest fall on no reading, beyond the pass-through range, on the floor or "
            "on a background plane",
            reason="too_few_seeds",
        )
    joined, held, confirmed = _the_object(r, c, labels, n_labels, keep, p_level, cfg, proposal)
    lut = np.zeros(n_labels, dtype=bool)
    lut[joined] = True
    chosen = lut[labels]
    on = lut[labels[r, c]]
    if cfg.seed_split_faces:
        chosen = _faces(chosen, z, p_level, r[on], c[on], cfg)
    zs = z[r[on], c[on]]
    with np.errstate(invalid="ignore"):
        band = (z >= float(np.min(zs)) - cfg.seed_depth_band_m) & (
            z <= float(np.max(zs)) + cfg.seed_depth_band_m
        )
    chosen &= band
    chosen &= ~_stragglers(z, chosen, float(np.min(zs)), float(np.max(zs)), cfg)
    log.debug(
        "event=select_seeded seeds=%d on_depth=%d clusters=%d held=%d points=%d proposal=%s",
        n_given,
        r.size,
        joined.size,
        held,
        int(np.count_nonzero(chosen)),
        "confirmed" if confirmed else ("replaced" if proposal is not None else "none"),
    )
    return chosen, int(joined.size)
