"""The thesis's extraction path through Open3D (PCL equivalents)."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from wheelchair_perception.schemas.frames import CameraIntrinsics

from .errors import ExtractionError
from .extraction_config import ExtractionConfig
from .neighbours import neighbour_mask, top_role
from .planes import _background_planes
from .region import Job, QuadRoi
from .seeds import seeds_on_grid, select_seeded
from .selection import _select_iou, no_cluster_reason, select_clusters
from .transforms import (
    DOWN_AXIS,
    GROUND_AXES,
    LevelFrame,
    backproject,
    backproject_pixels,
    kinect_sigma_z_m,
    project,
)

log = logging.getLogger(__name__)


def _choose_o3d(
    pts: np.ndarray,
    labels: np.ndarray,
    intrinsics: CameraIntrinsics,
    roi: QuadRoi,
    level: LevelFrame,
    step: int,
    cfg: ExtractionConfig,
) -> tuple[list[int], int, int]:
    """The chosen DBSCAN clusters (labels), the number admissible, the number of clusters."""
    n_lab = int(labels.max()) + 1 if labels.size else 0
    good = labels >= 0
    counts = np.bincount(labels[good], minlength=n_lab).astype(np.float64)
    mean_z = np.bincount(labels[good], weights=pts[good, 2], minlength=n_lab) / np.maximum(
        counts, 1
    )
    fill = np.zeros(n_lab)
    if cfg.selection == "fill":
        quad_area = float(roi.mask.size)
        for lab in range(n_lab):
            uvl = project(pts[labels == lab], intrinsics)
            w = float(np.ptp(uvl[:, 0])) + 1.0
            h = float(np.ptp(uvl[:, 1])) + 1.0
            px_per_pt = (cfg.voxel_size * intrinsics.fx / max(mean_z[lab], 1e-3)) ** 2
            fill[lab] = (w * h / quad_area) * math.sqrt(min(1.0, counts[lab] * px_per_pt / (w * h)))
    sides = np.zeros((n_lab, 2), dtype=bool)
    if cfg.selection in ("sides", "plane"):
        w_roi = float(roi.u1 - roi.u0)
        for lab in range(n_lab):
            uu = project(pts[labels == lab], intrinsics)[:, 0] - roi.u0
            sides[lab] = [uu.min() < cfg.side_fraction * w_roi,
                          uu.max() > (1 - cfg.side_fraction) * w_roi]  # fmt: skip
    if cfg.selection == "iou":
        grid = _Raster.of(pts, intrinsics, roi, level, step)
        lab_grid = np.zeros(grid.shape, dtype=np.int32)
        lab_grid[grid.rows, grid.cols] = labels + 1  # -1 (noise) → 0
        chosen, n_ok = _select_iou(lab_grid, n_lab + 1, grid.inside, grid.ground(), counts, cfg)
    else:
        chosen, n_ok = select_clusters(counts, mean_z, fill, cfg, sides)
    return chosen, n_ok, n_lab


def _choose_seeded_o3d(
    pts: np.ndarray,
    labels: np.ndarray,
    seeds_px: np.ndarray,
    intrinsics: CameraIntrinsics,
    roi: QuadRoi,
    level: LevelFrame,
    step: int,
    cfg: ExtractionConfig,
    proposal: list[int] | None = None,
) -> tuple[np.ndarray, int]:
    """The seeded selection of the image path (`seeds.select_seeded`) on the DBSCAN clusters
    laid back on the pixel grid: the same seeds give the same object on both paths.
    `proposal`: the clusters the quadrilateral-based selection chose.

    Returns ((N,) bool, the points chosen; clusters chosen).
    """
    grid = _Raster.of(pts, intrinsics, roi, level, step)
    lab = np.zeros(grid.shape, dtype=np.int32)
    lab[grid.rows, grid.cols] = labels + 1  # DBSCAN noise (-1) is no cluster
    rows, cols = seeds_on_grid(seeds_px, roi.u0, roi.v0, step, grid.shape)
    chosen, n_ok = select_seeded(
        lab > 0,
        lab,
        int(labels.max()) + 2,
        grid.z,
        grid.p_level,
        rows,
        cols,
        int(seeds_px.shape[0]),
        cfg,
        proposal=np.asarray(proposal, dtype=np.int64) + 1 if proposal else None,
    )
    # A cell holds the last of its points: a point of another cluster sharing a chosen cell
    # (a shelf point behind a box's edge) is not taken with it.
    in_cell = chosen[grid.rows, grid.cols]
    won = in_cell & (lab[grid.rows, grid.cols] == labels + 1)
    return in_cell & np.isin(labels, np.unique(labels[won])) & (labels >= 0), n_ok


def _extract_open3d(job: Job) -> tuple[np.ndarray, np.ndarray, float | None, int, int]:
    depth, intrinsics, roi, level, cfg, timer, seeds_px = job
    import open3d as o3d  # lazy: 0.5-1.2 s and ~210 MB

    crop = np.asarray(depth[roi.v0 : roi.v1, roi.u0 : roi.u1], dtype=np.float64)
    valid = np.isfinite(crop) & (crop > 0)
    if not (roi.mask & valid).any():
        raise ExtractionError("no depth reading inside the quadrilateral", reason="no_depth")
    # 'iou' takes the grown region, the other selections the quadrilateral (thesis).
    grown = cfg.selection == "iou"
    sel = valid if grown else roi.mask & valid
    pts_img = backproject(crop, intrinsics, roi.u0, roi.v0, 1)
    pts = pts_img[sel]
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    timer.lap("crop")
    pcd = pcd.voxel_down_sample(voxel_size=cfg.voxel_size)
    timer.lap("downsample")
    p = np.asarray(pcd.points)
    keep = (p[:, 2] <= cfg.passthrough_max_m) & (p[:, 2] >= cfg.passthrough_min_m)
    pcd = pcd.select_by_index(np.flatnonzero(keep).tolist())
    timer.lap("passthrough")
    if len(pcd.points) < max(cfg.min_cluster_size, cfg.ransac_n):
        raise ExtractionError(
            f"{len(pcd.points)} points after the pass-through, fewer than {cfg.min_cluster_size}",
            reason="too_few_points",
        )
    pcd.estimate_normals(
        search_param=o3d.geometry.KDTreeSearchParamHybrid(
            radius=cfg.normals_radius_m, max_nn=cfg.max_nn
        )
    )
    pcd.orient_normals_towards_camera_location(camera_location=np.zeros(3))
    timer.lap("normals")
    support_y: float | None = None
    seed_pl = None if seeds_px is None else _seed_points(depth, intrinsics, seeds_px, level)
    if cfg.max_planes > 0 and (cfg.remove_floor or cfg.remove_support_plane):
        pcd, support_y = _remove_horizontal_planes(o3d, pcd, level, cfg, seed_pl)
    timer.lap("plane")
    z_probe = crop[roi.mask & valid]
    step = max(1, int(cfg.voxel_size * intrinsics.fx / float(np.percentile(z_probe, 10.0))))
    if cfg.remove_background_planes and cfg.max_background_planes > 0 and len(pcd.points) > 50:
        pcd = _remove_background_o3d(
            pcd, intrinsics, roi, level, step, cfg, seed_pl if cfg.selection != "plane" else None
        )
    timer.lap("background")
    if cfg.nb_points > 0 and len(pcd.points) > 0:
        pcd, _ = pcd.remove_radius_outlier(nb_points=cfg.nb_points, radius=cfg.radius)
    timer.lap("outliers")
    n = len(pcd.points)
    if n < cfg.min_cluster_size:
        raise ExtractionError(
            f"{n} points after filtering, fewer than {cfg.min_cluster_size}",
            reason="too_few_points",
        )
    labels = np.asarray(pcd.cluster_dbscan(eps=cfg.eps, min_points=cfg.min_points))
    timer.lap("cluster")
    pts = np.asarray(pcd.points)
    chosen, n_ok, n_lab = _choose_o3d(pts, labels, intrinsics, roi, level, step, cfg)
    if seeds_px is not None and cfg.selection != "plane":
        mask, n_ok = _choose_seeded_o3d(
            pts, labels, seeds_px, intrinsics, roi, level, step, cfg, chosen
        )
        out = pts[mask]
        uv = np.round(project(out, intrinsics)).astype(np.int32)
        timer.lap("select")
        return out, uv, support_y, n_ok, step
    if not chosen:
        raise ExtractionError(
            f"no cluster within [{cfg.min_cluster_size}, {cfg.max_cluster_size}] points "
            f"({n_lab} clusters from {n} points)",
            reason=no_cluster_reason(np.bincount(labels[labels >= 0], minlength=n_lab), cfg),
        )
    out = pts[np.isin(labels, chosen)]
    uv = np.round(project(out, intrinsics)).astype(np.int32)
    timer.lap("select")
    return out, uv, support_y, n_ok, step


@dataclass
class _Raster:
    """Unorganized points laid back on the strided pixel grid of a region (last point wins).

    Attributes:
        shape: (H, W) of the grid (the region at `step`).
        rows, cols: (N,) each point's cell.
        p_level: (H, W, 3) level-frame points, NaN where no point.
        z: (H, W) camera depth, NaN where no point.
        inside: (H, W) bool, the quad's cells.
    """

    shape: tuple[int, int]
    rows: np.ndarray
    cols: np.ndarray
    p_level: np.ndarray
    z: np.ndarray
    inside: np.ndarray

    @classmethod
    def of(
        cls,
        pts_cam: np.ndarray,
        intrinsics: CameraIntrinsics,
        roi: QuadRoi,
        level: LevelFrame,
        step: int,
    ) -> _Raster:
        inside = roi.mask[::step, ::step]
        h, w = inside.shape
        uv = project(pts_cam, intrinsics)
        cols = np.clip(np.round((uv[:, 0] - roi.u0) / step).astype(np.int64), 0, w - 1)
        rows = np.clip(np.round((uv[:, 1] - roi.v0) / step).astype(np.int64), 0, h - 1)
        p_level = np.full((h, w, 3), np.nan)
        p_level[rows, cols] = level.to_level(pts_cam)
        z = np.full((h, w), np.nan)
        z[rows, cols] = pts_cam[:, 2]
        return cls((h, w), rows, cols, p_level, z, inside)

    def ground(self) -> np.ndarray:
        """(H, W, 2) ground coordinates (level x, z) of the cells."""
        return self.p_level[..., list(GROUND_AXES)]


def _remove_background_o3d(
    pcd: Any,
    intrinsics: CameraIntrinsics,
    roi: QuadRoi,
    level: LevelFrame,
    step: int,
    cfg: ExtractionConfig,
    seed_pl: np.ndarray | None = None,
) -> Any:
    """The Open3D path's background planes: found as in the image path on the points laid
    back on the pixel grid, then removed point by point (within the band, unless the point's
    own normal says it is a top or a face perpendicular to the wall, outside the band's inner
    half)."""
    pts = np.asarray(pcd.points)
    grid = _Raster.of(pts, intrinsics, roi, level, step)
    keep = np.isfinite(grid.z)
    seeds = None
    if seed_pl is not None:
        seeds = (seed_pl[:, list(GROUND_AXES)], level.to_camera(seed_pl)[:, 2])
    _, planes = _background_planes(grid.p_level, grid.z, keep, grid.inside, cfg, seeds)
    bg = [pl for pl in planes if pl.background]
    if not bg:
        return pcd
    pl_pts = level.to_level(pts)
    g = pl_pts[:, list(GROUND_AXES)]
    n_l = np.asarray(pcd.normals) @ level.rotation.T if pcd.has_normals() else None
    band = np.maximum(
        cfg.background_band_m, cfg.background_band_sigmas * kinect_sigma_z_m(pts[:, 2])
    )
    drop = np.zeros(pts.shape[0], dtype=bool)
    for pl in bg:
        sd = np.abs((g - pl.point_xz) @ pl.normal_xz)
        inl = sd < band
        if n_l is not None:
            ng = n_l[:, list(GROUND_AXES)] @ pl.normal_xz
            prot = (np.abs(n_l[:, DOWN_AXIS]) >= math.cos(math.radians(45.0))) | (np.abs(ng) < 0.3)
            inl &= ~(prot & (sd > 0.5 * band))
        drop |= inl
    log.debug("event=background_o3d planes=%d removed=%d", len(bg), int(np.count_nonzero(drop)))
    return pcd.select_by_index(np.flatnonzero(~drop).tolist())


def _seed_points(
    depth: np.ndarray, intrinsics: CameraIntrinsics, seeds_px: np.ndarray, level: LevelFrame
) -> np.ndarray:
    """(M, 3) level-frame points of the seeds with a depth reading, at their pixels' centres
    (the ray of the depth pixel read)."""
    return level.to_level(backproject_pixels(depth, intrinsics, np.rint(seeds_px))[0])


def _support_or_neighbour_o3d(
    pl: np.ndarray,
    alive: np.ndarray,
    inl: np.ndarray,
    plane_y: float,
    cfg: ExtractionConfig,
    seed_pl: np.ndarray | None,
    enough_above: bool,
) -> bool:
    """Removes the horizontal plane at `plane_y` (level down axis) from `alive` (in place) as
    the object's support (with everything below it; only with `enough_above`) or as a
    neighbour's top (`neighbours.top_role`); True when it was the support."""
    y = pl[:, DOWN_AXIS]
    g = pl[:, list(GROUND_AXES)]
    over = alive & (y < plane_y - 2 * cfg.distance_threshold)
    role, outline = top_role(
        g[inl],
        -plane_y,
        g[over],
        cfg,
        None if seed_pl is None else -seed_pl[:, DOWN_AXIS],
        None if seed_pl is None else seed_pl[:, list(GROUND_AXES)],
        # Horizontal normals stop about a normal radius inside the top's edge.
        edge_m=cfg.normals_radius_m,
    )
    log.debug("event=horizontal_surface up_m=%.3f role=%s", -plane_y, role)
    if role == "support" and enough_above:
        alive &= y < plane_y - cfg.distance_threshold
        return True
    if role == "neighbour" and outline is not None:
        alive &= ~neighbour_mask(g, -y, outline, -plane_y, cfg.distance_threshold)
    return False


def _remove_horizontal_planes(
    o3d: Any,
    pcd: Any,
    level: LevelFrame,
    cfg: ExtractionConfig,
    seed_pl: np.ndarray | None = None,
) -> tuple[Any, float | None]:
    """RANSAC planes perpendicular to the vertical axis: remove the floor and a support plane.

    Each round fits a plane to the points with near-vertical normals that are still candidates;
    the floor (at the known floor height, or the lowest such plane) and a support plane (one with
    enough points above it, standing over its outline) are removed with everything below them;
    the object's own top is only taken out of the candidates, a neighbour's top (beside the
    object) is removed with what stands under its outline (`neighbours.top_role`, as on the
    image path). With `seed_pl` (the seeds' level points) the seeds above a plane are the
    object's footprint, and a plane with more than `seed_cluster_fraction` of the seeds below
    it is not a support.
    """
    cos_max = math.cos(math.radians(cfg.plane_max_tilt_deg))
    support_y: float | None = None
    p = np.asarray(pcd.points)
    pl = p @ level.rotation.T
    nl = np.asarray(pcd.normals) @ level.rotation.T
    alive = np.ones(p.shape[0], dtype=bool)
    cand = np.abs(nl[:, DOWN_AXIS]) >= cos_max
    y = pl[:, DOWN_AXIS]
    floor_y = level.floor_y_m
    for _ in range(cfg.max_planes):
        idx = np.flatnonzero(cand & alive)
        if idx.size < max(cfg.support_min_points, cfg.ransac_n):
            break
        plane, inliers = pcd.select_by_index(idx).segment_plane(
            distance_threshold=cfg.distance_threshold,
            ransac_n=cfg.ransac_n,
            num_iterations=cfg.num_iterations,
        )
        inl = idx[np.asarray(inliers, dtype=np.int64)]
        if inl.size < cfg.support_min_points:
            break
        normal_l = level.rotation @ np.asarray(plane[:3])
        if abs(normal_l[DOWN_AXIS]) < cos_max * float(np.linalg.norm(normal_l)):
            cand[inl] = False
            continue
        plane_y = float(np.median(y[inl]))
        if floor_y is not None:
            # Near the known floor (a mount's error allows 10 cm) and with nothing under it: a
            # box's top 9 cm up, over the floor's points, is not the floor.
            below = np.count_nonzero(alive & (y > plane_y + 2 * cfg.distance_threshold))
            is_floor = bool(abs(plane_y - floor_y) < 0.1 and below < cfg.support_min_points)
        else:
            is_floor = bool(plane_y >= float(np.percentile(y[alive], 95)) - cfg.distance_threshold)
        n_alive = int(np.count_nonzero(alive))
        above = int(np.count_nonzero(alive & (y < plane_y - 2 * cfg.distance_threshold)))
        enough = above >= cfg.support_min_above_fraction * n_alive
        if is_floor and cfg.remove_floor:
            alive &= y < plane_y - cfg.distance_threshold
        elif (
            not is_floor
            and cfg.remove_support_plane
            # Enough above it to be a support; with seeds, those above it decide.
            and (seed_pl is not None or enough)
            and _support_or_neighbour_o3d(pl, alive, inl, plane_y, cfg, seed_pl, enough)
        ):
            support_y = plane_y
        cand[inl] = False
    if floor_y is not None and cfg.remove_floor:
        # Below-the-floor noise and the floor's rim that RANSAC left out.
        alive &= y < floor_y - cfg.distance_threshold
    return pcd.select_by_index(np.flatnonzero(alive)), support_y
