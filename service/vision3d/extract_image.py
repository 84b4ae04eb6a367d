"""Image-space extraction path (default): every step on the organized depth crop, no kd-tree."""

from __future__ import annotations

import logging
import math

import cv2
import numpy as np
from wheelchair_perception.schemas.frames import CameraIntrinsics

from .errors import ExtractionError
from .extraction_config import ExtractionConfig
from .neighbours import neighbour_mask, top_role
from .planes import _background_planes, _support_height, _unit_normals
from .region import Job, QuadRoi, _jump_broken, _median_depth, _Timer
from .seeds import seeds_on_grid, select_seeded
from .selection import _door_frame, _select_iou, _wall_band, no_cluster_reason, select_clusters
from .transforms import DOWN_AXIS, GROUND_AXES, LevelFrame, backproject

log = logging.getLogger(__name__)


def _crop_depth(
    depth: np.ndarray,
    intrinsics: CameraIntrinsics,
    roi: QuadRoi,
    cfg: ExtractionConfig,
    timer: _Timer,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, float]:
    """The crop at the object's stride, pass-through and median filtered.

    Returns (z, inside, valid, step, z_med): depth (NaN = none), the quad mask and the valid
    mask at the stride, the stride in pixels and the object's depth in metres.
    """
    crop = depth[roi.v0 : roi.v1, roi.u0 : roi.u1]
    probe = crop[::4, ::4][roi.mask[::4, ::4]]
    probe = probe[np.isfinite(probe) & (probe > 0)]
    if probe.size == 0:
        probe = crop[roi.mask]
        probe = probe[np.isfinite(probe) & (probe > 0)]
    if probe.size == 0:
        raise ExtractionError("no depth reading inside the quadrilateral", reason="no_depth")
    # The object's depth: the nearer part of the quad (the wall behind a desk fills much of
    # its quad and would halve the stride).
    z_med = float(np.percentile(probe, 10.0))
    # The pixel stride that gives about one point per voxel_size at the object's depth.
    step_voxel = max(1, int(cfg.voxel_size * intrinsics.fx / z_med))
    # ... and no more points than the budget allows (a desk 3 m away fills 250 x 170 px).
    step = max(step_voxel, math.ceil(math.sqrt(crop.size / cfg.max_region_points)))
    # The median's window in image pixels stays about the same when the budget coarsens the
    # stride (5 px at stride 1 would be 10 px at stride 2: a far desk's legs are 8 px wide).
    ksize = cfg.median_ksize_px if step == step_voxel else min(cfg.median_ksize_px, 3)
    z = np.array(crop[::step, ::step], dtype=np.float32)
    inside = roi.mask[::step, ::step]
    valid = np.isfinite(z) & (z > 0)
    z[~valid] = np.nan
    timer.lap("crop")
    valid &= (z <= cfg.passthrough_max_m) & (z >= cfg.passthrough_min_m)
    z = np.where(valid, z, np.nan).astype(np.float32)
    timer.lap("passthrough")
    if ksize:
        z = np.where(valid, _median_depth(z, valid, ksize), np.nan).astype(np.float32)
    timer.lap("downsample")
    return z, inside, valid, step, z_med


def _remove_floor_and_support(
    p_level: np.ndarray,
    keep: np.ndarray,
    inside: np.ndarray,
    level: LevelFrame,
    cfg: ExtractionConfig,
    timer: _Timer,
    seeds: tuple[np.ndarray, np.ndarray] | None = None,
    pixel_m: float = 0.0,
) -> float | None:
    """Clears the floor's and a support plane's points from `keep` (in place).

    A horizontal surface is the object's support only when what stands above it stands over
    its outline (`neighbours.top_role`; with `seeds`, grid rows and cols on the object: the
    seeds above it). One with seeds below it and none over it is the object's own top; one
    beside the object is a neighbour's top (a box beside a laptop): the neighbour alone goes.

    `pixel_m` is a grid step's size at the object's depth, metres.

    Returns the support plane's level-frame height, or None.
    """
    support_y: float | None = None
    if level.floor_y_m is None:
        timer.lap("plane")
        return support_y
    height = level.floor_y_m - p_level[..., DOWN_AXIS]
    if cfg.remove_floor:
        with np.errstate(invalid="ignore"):
            keep &= height > cfg.distance_threshold
    timer.lap("plane")
    if cfg.remove_support_plane and keep.any():
        normals = _unit_normals(p_level, k=2)
        with np.errstate(invalid="ignore"):
            horiz = keep & (
                np.abs(normals[..., DOWN_AXIS]) >= math.cos(math.radians(cfg.plane_max_tilt_deg))
            )
        timer.lap("normals")
        k_in = keep & inside
        h_support = _support_height(height[k_in], horiz[k_in], cfg)
        if h_support is not None:
            support_y = _support_or_neighbour(
                p_level, height, (keep, horiz, k_in), h_support, cfg, seeds, pixel_m
            )
            if support_y is not None:
                support_y = level.floor_y_m - support_y
        timer.lap("plane")
    return support_y


def _support_or_neighbour(
    p_level: np.ndarray,
    height: np.ndarray,
    masks: tuple[np.ndarray, np.ndarray, np.ndarray],
    h_top: float,
    cfg: ExtractionConfig,
    seeds: tuple[np.ndarray, np.ndarray] | None,
    pixel_m: float,
) -> float | None:
    """Removes the surface at `h_top` (above the floor) as a support or as a neighbour's top
    from `keep` (in place); the support's height, or None.

    `masks` are (keep, horizontal, kept inside the quadrilateral).
    """
    keep, horiz, k_in = masks
    ground = p_level[..., list(GROUND_AXES)]
    thr = cfg.distance_threshold
    with np.errstate(invalid="ignore"):
        plane = keep & horiz & (np.abs(height - h_top) <= thr)
        above = k_in & (height > h_top + 2 * thr)
    seeds_up = seeds_g = None
    if seeds is not None:
        seeds_up, seeds_g = height[seeds], ground[seeds]
    # The normals span 2 grid steps on each side: the top's horizontal points stop that far
    # inside its edge.
    role, outline = top_role(
        ground[plane], h_top, ground[above], cfg, seeds_up, seeds_g, edge_m=2 * pixel_m
    )
    log.debug("event=horizontal_surface height_m=%.3f role=%s", h_top, role)
    if role == "support":
        with np.errstate(invalid="ignore"):
            keep &= height > h_top + thr
        return h_top
    if role == "neighbour" and outline is not None:
        keep &= ~neighbour_mask(ground, height, outline, h_top, thr)
    return None


def _plane_selection(
    p_level: np.ndarray,
    keep: np.ndarray,
    inside: np.ndarray,
    level: LevelFrame,
    cfg: ExtractionConfig,
) -> np.ndarray | None:
    """The 'plane' selection: the wall band (the door frame within it when asked), or None."""
    wall = _wall_band(p_level, keep & inside, cfg)
    if wall is not None and cfg.find_door_frame:
        # The frame is searched in the grown region (a quad may cut a jamb off); without
        # both jambs the quad bounds the door as before.
        band = _wall_band(p_level, keep & inside, cfg, apply_to=keep)
        framed = (
            _door_frame(p_level, band, inside, level.floor_y_m, cfg) if band is not None else None
        )
        wall = framed if framed is not None else wall
    return wall


def _remove_clutter(
    p_level: np.ndarray,
    z: np.ndarray,
    keep: np.ndarray,
    inside: np.ndarray,
    cfg: ExtractionConfig,
    timer: _Timer,
    seeds: tuple[np.ndarray, np.ndarray] | None = None,
) -> None:
    """Clears background planes, depth-jump edges and isolated points from `keep` (in place).

    `seeds` (grid rows, cols) are the 2D stage's seeds: a wall they all stand in front of is
    background even where the quad covers the whole image.
    """
    if cfg.remove_background_planes and cfg.max_background_planes > 0 and keep.any():
        seeds_gz = None
        if seeds is not None:
            seeds_gz = (p_level[seeds][:, list(GROUND_AXES)], z[seeds])
        bg, planes = _background_planes(p_level, z, keep, inside, cfg, seeds_gz)
        keep &= ~bg
        if planes:
            log.debug(
                "event=background_planes examined=%d removed=%d points=%d",
                len(planes),
                sum(pl.background for pl in planes),
                int(np.count_nonzero(bg)),
            )
        timer.lap("background")
    keep &= ~_jump_broken(z, cfg)
    if cfg.min_neighbors > 0:
        k8 = keep.astype(np.uint8)
        nbrs = cv2.boxFilter(
            k8, cv2.CV_16S, (3, 3), normalize=False, borderType=cv2.BORDER_CONSTANT
        )
        keep &= (nbrs - k8) >= cfg.min_neighbors
    timer.lap("outliers")


def _choose_clusters(
    keep: np.ndarray,
    z: np.ndarray,
    inside: np.ndarray,
    p_level: np.ndarray,
    intrinsics: CameraIntrinsics,
    step: int,
    z_med: float,
    cfg: ExtractionConfig,
    timer: _Timer,
    seeds: tuple[np.ndarray, np.ndarray, int] | None = None,
) -> tuple[np.ndarray, int]:
    """The chosen clusters' pixels among the connected components of `keep`, and how many
    clusters passed the size test (were chosen, with `seeds`: their grid rows, cols, and the
    number the 2D stage gave)."""
    n_labels, labels, stats, _ = cv2.connectedComponentsWithStats(
        keep.astype(np.uint8), connectivity=4, ltype=cv2.CV_32S
    )
    pixel_m = step * z_med / intrinsics.fx
    n_eq_per_px = (pixel_m / cfg.voxel_size) ** 2
    flat = labels.ravel()
    zsum = np.bincount(flat, weights=np.nan_to_num(z.ravel()), minlength=n_labels)
    area = stats[:, cv2.CC_STAT_AREA].astype(np.float64)
    mean_z = zsum[1:] / np.maximum(area[1:], 1.0)
    # Surface area in voxel-equivalent points: a pixel at depth z covers (step z / f)^2.
    counts = area[1:] * (step * mean_z / intrinsics.fx / cfg.voxel_size) ** 2
    if cfg.selection == "iou":
        seeded = None
        if seeds is not None:
            on = np.bincount(labels[seeds[0], seeds[1]], minlength=n_labels)
            seeded = on >= cfg.seed_min_per_cluster
            seeded[0] = False
        chosen, n_ok = _select_iou(
            labels, n_labels, inside, p_level[..., list(GROUND_AXES)], counts, cfg, seeded
        )
    else:
        bbox = (stats[:, cv2.CC_STAT_WIDTH] * stats[:, cv2.CC_STAT_HEIGHT]).astype(np.float64)
        fill = (bbox / float(keep.size)) * np.sqrt(area / np.maximum(bbox, 1.0))
        w_crop = keep.shape[1]
        left = stats[1:, cv2.CC_STAT_LEFT]
        right = left + stats[1:, cv2.CC_STAT_WIDTH]
        sides = np.stack(
            [left < cfg.side_fraction * w_crop, right > (1 - cfg.side_fraction) * w_crop], axis=1
        )
        chosen, n_ok = select_clusters(counts, mean_z, fill[1:], cfg, sides)
    if seeds is not None:
        proposal = np.asarray(chosen, dtype=np.int64) + 1 if chosen else None
        chosen_px, n_sel = select_seeded(
            keep, labels, n_labels, z, p_level, *seeds, cfg, proposal=proposal
        )
        timer.lap("cluster")
        return chosen_px, n_sel
    timer.lap("cluster")
    if not chosen:
        n_kept = int(np.count_nonzero(keep))
        raise ExtractionError(
            f"no cluster within [{cfg.min_cluster_size}, {cfg.max_cluster_size}] points "
            f"({n_labels - 1} components, {n_kept * n_eq_per_px:.0f} voxel-equivalent points "
            "after filtering)",
            reason=no_cluster_reason(counts, cfg),
        )
    lut = np.zeros(n_labels, dtype=bool)
    lut[np.asarray(chosen) + 1] = True
    return lut[labels], n_ok


def _gather(
    pts: np.ndarray, chosen: np.ndarray, roi: QuadRoi, step: int
) -> tuple[np.ndarray, np.ndarray]:
    """The chosen pixels' points and their (u, v) in the full image."""
    rows, cols = np.nonzero(chosen)
    out = pts[rows, cols]
    uv = np.stack([cols * step + roi.u0, rows * step + roi.v0], axis=1).astype(np.int32)
    return out, uv


def _extract_image(job: Job) -> tuple[np.ndarray, np.ndarray, float | None, int, int]:
    depth, intrinsics, roi, level, cfg, timer, seeds_px = job
    z, inside, valid, step, z_med = _crop_depth(depth, intrinsics, roi, cfg, timer)
    grown = cfg.selection == "iou" or (cfg.selection == "plane" and cfg.find_door_frame)
    # Only the 'iou' selection and the door frame look beyond the quadrilateral (their region
    # is grown).
    keep = valid if grown else valid & inside
    if not (keep & inside).any():
        raise ExtractionError(
            f"no depth within the pass-through [{cfg.passthrough_min_m}, "
            f"{cfg.passthrough_max_m}] m inside the quadrilateral",
            reason="no_depth",
        )
    pts = backproject(z, intrinsics, roi.u0, roi.v0, step)
    p_level = pts @ level.rotation.T
    grid_seeds = None
    if seeds_px is not None:
        grid_seeds = seeds_on_grid(seeds_px, roi.u0, roi.v0, step, keep.shape)
    support_y = _remove_floor_and_support(
        p_level, keep, inside, level, cfg, timer, grid_seeds, step * z_med / intrinsics.fx
    )
    if cfg.selection == "plane":
        wall = _plane_selection(p_level, keep, inside, level, cfg)
        if wall is not None:
            timer.lap("cluster")
            out, uv = _gather(pts, wall, roi, step)
            timer.lap("select")
            return out, uv, support_y, 1, step
    if cfg.selection != "iou":
        keep &= inside
    _remove_clutter(
        p_level, z, keep, inside, cfg, timer, grid_seeds if cfg.selection != "plane" else None
    )
    seeds = None
    # Doors keep their wall-band selection (the fallback above included): their keypoints
    # lie on a leaf or a frame, the band is what bounds the door.
    if seeds_px is not None and grid_seeds is not None and cfg.selection != "plane":
        seeds = (*grid_seeds, int(seeds_px.shape[0]))
    chosen, n_ok = _choose_clusters(
        keep, z, inside, p_level, intrinsics, step, z_med, cfg, timer, seeds
    )
    out, uv = _gather(pts, chosen, roi, step)
    timer.lap("select")
    return out, uv, support_y, n_ok, step
