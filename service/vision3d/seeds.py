"""Selection seeded by 2D evidence: the clusters the verified keypoints lie on, nothing else.

The 2D stage's homography inliers (and, in tracked mode, the points the tracker carried) are
pixels that lie on the object: their depths say where it is, whatever else fills the
quadrilateral (a training photo's margin makes the quad larger than the object, and the
furniture behind it fills the margin). The selection:

1. each seed is looked up on the filtered crop (the pixel or a neighbour within one stride
   cell still kept after floor, support and background removal); too few seeds on kept depth
   is a `reason` (``too_few_seeds``), never a guess; a horizontal surface with seeds below it
   is not the object's support (`seeds_below`);
2. the quad-based selection's clusters stand when they hold `seed_agreement` of the seeds;
   otherwise the cluster holding most seeds is the object, with the clusters that stand with
   it on the ground (seeded ones within `seed_join_m` of its footprint, or
   `footprint_reach_behind_m` behind it; unseeded ones mostly within that reach, over it, or
   touching it with the same top); when the object holds less than `seed_agreement` of the
   seeds, they disagree (``seeds_disagree``: they are spread over unrelated objects);
3. the few points past an empty depth gap beyond the seeds (the shelf a grazing top edge
   joined), and those farther than `seed_depth_band_m` from the seeds' depths, are dropped.
"""

from __future__ import annotations

import logging
import math

import cv2
import numpy as np

from .errors import BadInputError, ExtractionError, as_numbers
from .extraction_config import ExtractionConfig
from .selection import _behind_kernel, _reach_kernel
from .transforms import DOWN_AXIS, GROUND_AXES

log = logging.getLogger(__name__)


def validate_seeds(seeds_px: object, width: int, height: int) -> np.ndarray | None:
    """(N, 2) float64 seed pixels inside the image, or None when no seeds were given.

    Raises:
        BadInputError: seeds of the wrong shape or type (reason ``bad_seeds``).
    """
    if seeds_px is None:
        return None
    s = as_numbers(seeds_px, "seeds_px", "bad_seeds")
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


def seeds_below(
    seed_up_m: np.ndarray, surface_up_m: float, margin_m: float, cfg: ExtractionConfig
) -> bool:
    """True when more than `seed_cluster_fraction` of the seeds lie below a horizontal
    surface (heights upward, metres; within `margin_m` above it counts as below): it is not
    the seeds' support but a neighbour's top, or the object's own."""
    up = np.asarray(seed_up_m, dtype=np.float64)
    up = up[np.isfinite(up)]
    if up.size == 0:
        return False
    return float(np.mean(up <= surface_up_m + margin_m)) > cfg.seed_cluster_fraction


def _ground_cells(
    keep: np.ndarray, p_level: np.ndarray, cell: float
) -> tuple[np.ndarray, tuple[int, int]]:
    """Each kept pixel's ground cell (flat index into an (nx, nz) grid; -1 elsewhere) and
    the grid's shape."""
    g = p_level[..., list(GROUND_AXES)]
    pts = g[keep]
    lo = pts.min(axis=0)
    ij = ((pts - lo) / cell).astype(np.int64)
    shape = (int(ij[:, 0].max()) + 1, int(ij[:, 1].max()) + 1)
    out = np.full(keep.shape, -1, dtype=np.int64)
    out[keep] = ij[:, 0] * shape[1] + ij[:, 1]
    return out, shape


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
    g_top = _top(np.isin(labels, np.flatnonzero(group)), p_level)
    for k in cand:
        out[k] = abs(_top(labels == k, p_level) - g_top) <= cfg.seed_top_m
    return out


def _top(mask: np.ndarray, p_level: np.ndarray) -> float:
    """The 98th percentile of the masked points' heights (level frame, upward; NaN under
    10 points)."""
    vals = -p_level[..., DOWN_AXIS][mask]
    return float(np.percentile(vals, 98)) if vals.size >= 10 else math.nan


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
    cells, shape = _ground_cells(keep, p_level, cfg.footprint_cell_m)
    on = cells >= 0
    lab_on, cell_on = labels[on], cells[on]
    best = labels == picked[0]
    centre = p_level[best][:, list(GROUND_AXES)].mean(axis=0)
    join_cfg = cfg.model_copy(update={"footprint_reach_m": cfg.seed_join_m})
    kernel = _reach_kernel(join_cfg, centre)
    toward = centre / max(float(np.hypot(*centre)), 1e-9)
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
        share_u = share
        if cfg.footprint_reach_behind_m > 0:
            # Unseeded components reach only a desk's depth behind its front (not the
            # bookcase behind it); seeded ones keep the whole reach.
            front = _behind_kernel(join_cfg, toward, np.flatnonzero(foot), shape)
            reach_f = (cv2.dilate(foot.reshape(shape), front) > 0).ravel()
            share_u = np.bincount(lab_on, weights=reach_f[cell_on], minlength=n_labels) / size
        # The group's cells under each component's footprint, over the group's cells.
        g_cells = np.flatnonzero(foot)
        over_n = np.bincount(p_lab, weights=np.isin(p_cell, g_cells), minlength=n_labels)
        over = over_n / max(g_cells.size, 1)
        join = np.where(
            seeded,
            share > 0,
            (share_u >= cfg.footprint_merge_fraction) | (over >= cfg.footprint_merge_fraction),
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
    (stragglers past a depth gap, the depth band).

    Args:
        keep: (H, W) bool, the filtered points.
        labels: (H, W) int connected components of `keep` (0 = none).
        n_labels: number of labels including 0.
        z: (H, W) depth, metres (NaN = none).
        p_level: (H, W, 3) level-frame points.
        rows, cols: the seeds on the grid (`seeds_on_grid`).
        n_given: seeds the 2D stage gave (for the messages).
        cfg: `min_seeds`, `seed_min_per_cluster`, `seed_agreement`, `seed_join_m`,
            `seed_top_m`, `seed_gap_*`, `seed_depth_band_m`, `footprint_*`.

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
