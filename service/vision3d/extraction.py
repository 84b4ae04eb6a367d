"""Object extraction (thesis §5.2): quadrilateral crop → filters → floor removal → clusters."""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Any, Literal

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from wheelchair_perception.schemas.frames import CameraIntrinsics, CameraMount

from .errors import BadInputError, ExtractionError, Vision3dError
from .transforms import (
    DOWN_AXIS,
    GROUND_AXES,
    LevelFrame,
    backproject,
    kinect_sigma_z_m,
    project,
)

log = logging.getLogger(__name__)

Method = Literal["image", "open3d"]
Selection = Literal["iou", "largest", "fill", "farthest", "sides", "plane"]

#: Thesis §6.4 "trade-off parameters based on the class of the object": furniture stands on the
#: floor (its own top is never a support plane to remove) and can be far bigger than the thesis's
#: 25000-point cluster limit at 1 cm; small boxes may sit on a table whose top must go.
DEFAULT_CLASS_OVERRIDES: dict[str, dict[str, Any]] = {
    # What is seen of a desk through its knee space (back legs, modesty panel) stands up to its
    # depth behind the front, seen from the camera.
    "desk": {
        "remove_support_plane": False,
        "max_cluster_size": 200000,
        "footprint_reach_behind_m": 0.7,
    },
    "bed": {"remove_support_plane": False, "max_cluster_size": 200000},
    "cabinet": {"remove_support_plane": False, "max_cluster_size": 200000},
    # A door is part of its wall: no background-plane removal, the wall band is the door.
    "door": {
        "remove_support_plane": False,
        "remove_background_planes": False,
        "max_cluster_size": 200000,
        "merge_depth_m": 0.6,
        "selection": "plane",
        "find_door_frame": True,
    },
    "box": {"min_cluster_size": 50},
}


class ExtractionConfig(BaseModel):
    """Parameters of `extract_object`; defaults are the thesis's (§5.4.1) unless noted."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    method: Method = Field(
        default="image",
        description="'image': organized depth-image operations (default, faster at equal "
        "accuracy); 'open3d': the thesis's PCL pipeline through Open3D.",
    )
    voxel_size: float = Field(
        default=0.01,
        gt=0,
        description="Voxel-grid leaf, metres (thesis 1 cm). The image path "
        "uses it to choose a pixel stride giving about this spacing at the object's depth.",
    )
    passthrough_max_m: float = Field(
        default=4.5,
        gt=0,
        description="Pass-through: drop points farther than this along z, m. Thesis 4 m; "
        "4.5 m (the sensor's range) measured better: 4 m truncates objects straddling it.",
    )
    passthrough_min_m: float = Field(
        default=0.0, ge=0, description="Pass-through: drop points nearer than this along z, m."
    )
    # Normals and plane removal (thesis: normals, then RANSAC of planes perpendicular to up).
    normals_radius_m: float = Field(default=0.03, gt=0, description="Normal-estimation radius.")
    max_nn: int = Field(default=30, ge=3, description="Normal estimation: max neighbours.")
    distance_threshold: float = Field(
        default=0.02, gt=0, description="Plane inlier distance, metres (floor and support)."
    )
    ransac_n: int = Field(default=3, ge=3, description="RANSAC: points per plane hypothesis.")
    num_iterations: int = Field(default=200, ge=1, description="RANSAC iterations.")
    plane_max_tilt_deg: float = Field(
        default=15.0,
        gt=0,
        lt=90,
        description="A plane is horizontal when its normal is within this angle of the vertical.",
    )
    max_planes: int = Field(default=3, ge=0, description="RANSAC plane rounds (open3d path).")
    remove_floor: bool = Field(default=True, description="Remove the floor plane.")
    remove_support_plane: bool = Field(
        default=True, description="Remove a horizontal plane the object stands on (a table top)."
    )
    support_min_above_fraction: float = Field(
        default=0.3,
        gt=0,
        lt=1,
        description="A horizontal plane is a support (not the object's "
        "own top) when at least this fraction of the remaining points lies above it.",
    )
    support_min_points: int = Field(
        default=50, ge=1, description="Fewest horizontal points that make a support plane."
    )
    # Radius outlier removal. Thesis: 50 neighbours in 50 cm; nb 8 in 3 cm keeps the same points
    # in a third of the time on these clouds (measured, docs/RESULTS.md).
    nb_points: int = Field(default=8, ge=0, description="Radius outliers: min neighbours.")
    radius: float = Field(default=0.03, gt=0, description="Radius outliers: radius, metres.")
    # Euclidean clustering.
    eps: float = Field(
        default=0.05, gt=0, description="Cluster tolerance, metres (open3d DBSCAN eps)."
    )
    min_points: int = Field(default=1, ge=1, description="DBSCAN density (1 = Euclidean).")
    min_cluster_size: int = Field(default=100, ge=1, description="Smallest cluster, points.")
    max_cluster_size: int = Field(default=25000, ge=1, description="Largest cluster, points.")
    selection: Selection = Field(
        default="iou",
        description="Which cluster is the object: 'iou' (default: the group of clusters — one "
        "and those standing on its ground footprint — whose pixel mask has the highest "
        "intersection-over-union with the quadrilateral, then the clusters within "
        "footprint_reach_m that raise it; clusters grow into the region dilated by "
        "grow_fraction), 'largest' (thesis), 'fill' (best fills the 2D "
        "region: bounding-box overlap times density), 'farthest' (the farthest of the "
        "clusters at least farthest_min_ratio of the largest — occluders stand in front), "
        "'sides' (the clusters reaching the region's left and right strips) or 'plane' "
        "(doors: the band around the wall line through both side strips). Only 'iou' (and "
        "the door frame search) look beyond the quadrilateral.",
    )
    grow_fraction: float = Field(
        default=0.10,
        ge=0,
        le=0.5,
        description="'iou' selection: the region searched extends this fraction of the quad's "
        "width (height) beyond its left and right (top and bottom) sides, so that a loose, "
        "shifted or too small 2D quad does not cut the object: segmentation bounds it.",
    )
    grow_min_px: int = Field(
        default=4, ge=0, description="'iou' selection: smallest growth of the region, px."
    )
    footprint_cell_m: float = Field(
        default=0.04,
        gt=0,
        description="'iou' selection: ground-grid cell for the footprint test, metres.",
    )
    footprint_merge_fraction: float = Field(
        default=0.3,
        gt=0,
        le=1,
        description="'iou' selection: a cluster joins another when at least this fraction of "
        "its ground cells lie in the other's footprint (a desk's back legs under its top).",
    )
    footprint_reach_m: float = Field(
        default=0.10,
        ge=0,
        description="'iou' selection: a cluster whose footprint comes this close to the "
        "object's joins it when that raises the IoU with the quad, metres.",
    )
    footprint_reach_behind_m: float = Field(
        default=0.0,
        ge=0,
        description="'iou' selection: ... or this close behind it, seen from the camera "
        "(a desk's back legs and modesty panel through its knee space), metres.",
    )
    # Background vertical planes (walls, the side of a wardrobe behind the object).
    remove_background_planes: bool = Field(
        default=True,
        description="Remove vertical planes that are background: their points run past at "
        "least `background_min_sides` sides of the quad (or fill most of it at the far depth) "
        "and almost nothing of the region lies behind them (a wall behind a desk).",
    )
    max_background_planes: int = Field(
        default=3, ge=0, description="Vertical-plane hypotheses examined (RANSAC rounds)."
    )
    background_band_m: float = Field(
        default=0.015,
        gt=0,
        description="Smallest half-width of a background plane's inlier band, metres.",
    )
    background_band_sigmas: float = Field(
        default=1.5,
        gt=0,
        description="Inlier band of a background plane in Kinect sigmas at the point's depth "
        "(the 5-px median leaves about 0.6 sigma: 1.5 sigma is 2.5 of the filtered noise).",
    )
    background_min_sides: int = Field(
        default=2,
        ge=1,
        le=4,
        description="Quad sides the plane must be seen past to be background.",
    )
    background_side_fraction: float = Field(
        default=0.25,
        gt=0,
        le=1,
        description="A plane is seen past a quad side when at least this fraction of the "
        "non-floor points in the strip beyond that side are its inliers.",
    )
    background_max_points: int = Field(
        default=1500,
        ge=100,
        description="Background planes are searched on a sub-grid of about this many points.",
    )
    background_max_behind: float = Field(
        default=0.2,
        ge=0,
        le=1,
        description="A background plane has at most this fraction of the region's "
        "off-plane points behind it (the mattress top lies behind the side of a bed).",
    )
    farthest_min_ratio: float = Field(
        default=0.5,
        gt=0,
        le=1,
        description="'farthest' selection: clusters at least this "
        "fraction of the largest compete; the farthest wins (occluders are in front).",
    )
    side_fraction: float = Field(
        default=0.15,
        gt=0,
        lt=0.5,
        description="'sides' selection: width of the region's side "
        "strips a jamb must reach, as a fraction of the region's width.",
    )
    plane_band_m: float = Field(
        default=0.15, gt=0, description="'plane' selection: half-width of the wall band, m."
    )
    find_door_frame: bool = Field(
        default=False,
        description="'plane' selection: bound the door by its frame's jambs and head, found "
        "standing proud of the wall (doors: on).",
    )
    frame_jamb_width_m: float = Field(
        default=0.06, gt=0, description="Door frame: width of a jamb (and of the search), m."
    )
    frame_min_length_m: float = Field(
        default=0.7, gt=0, description="Door frame: least outer width of the two jambs, m."
    )
    frame_min_proud_m: float = Field(
        default=0.004,
        gt=0,
        description="Door frame: least mean offset of a jamb from the wall, metres.",
    )
    merge_depth_m: float = Field(
        default=0.0,
        ge=0,
        description="Also take clusters whose mean depth is within this of "
        "the selected one (a desk's back legs, a door's two jambs); 0 = off.",
    )
    merge_min_points: int = Field(
        default=30, ge=1, description="Smallest cluster merged, voxel-equivalent points."
    )
    # Image-space path.
    max_region_points: int = Field(
        default=40000,
        ge=100,
        description="Image path: the pixel stride grows beyond the voxel spacing until the "
        "(grown) region has at most this many points (time budget).",
    )
    median_ksize_px: int = Field(
        default=5, ge=0, description="Median filter on the depth crop (0, 3 or 5 px; 0 = off)."
    )
    depth_jump_m: float = Field(
        default=0.02,
        ge=0,
        description="Depth discontinuity between neighbour pixels, constant part, metres.",
    )
    depth_jump_per_m2: float = Field(
        default=0.01,
        ge=0,
        description="Depth discontinuity, part growing with z², 1/m.",
    )
    min_neighbors: int = Field(
        default=3, ge=0, le=8, description="Image path outlier filter: fewest valid 8-neighbours."
    )
    min_quad_area_px: float = Field(
        default=64.0, ge=0, description="Smallest quadrilateral area, px²."
    )
    class_overrides: dict[str, dict[str, Any]] = Field(
        default_factory=lambda: {k: dict(v) for k, v in DEFAULT_CLASS_OVERRIDES.items()},
        description="Per-class parameter overrides, by label.",
    )

    def for_label(self, label: str | None) -> ExtractionConfig:
        """This configuration with the overrides of `label` applied (validated)."""
        over = self.class_overrides.get(label or "", {})
        if not over:
            return self
        data = self.model_dump()
        data.update(over)
        return ExtractionConfig.model_validate(data)


@dataclass
class ExtractedObject:
    """The object cloud cut out of one frame, or a `reason` why there is none.

    Attributes:
        points_cam: (N, 3) camera-frame points, metres.
        points_level: (N, 3) the same points in the level frame, metres.
        pixels_uv: (N, 2) int pixel coordinates of the points in the full image.
        level: the level frame used.
        floor_y_m: floor height (level +y) used for floor removal, or None.
        support_y_m: level-frame height of a removed support plane, or None.
        method: "image" or "open3d".
        timings_ms: stage → milliseconds.
        n_clusters: clusters found before selection.
        reason: None on success; else a short code ("no_depth", "too_few_points", …).
        detail: a human-readable explanation when `reason` is set.
    """

    points_cam: np.ndarray
    points_level: np.ndarray
    pixels_uv: np.ndarray
    level: LevelFrame
    floor_y_m: float | None
    support_y_m: float | None = None
    method: str = "image"
    timings_ms: dict[str, float] = field(default_factory=dict)
    n_clusters: int = 0
    reason: str | None = None
    detail: str | None = None
    image_size: tuple[int, int] = (0, 0)
    step_px: int = 1

    @property
    def borders(self) -> set[str]:
        """Image borders ('left', 'right', 'top', 'bottom') the cloud reaches: it is cut there."""
        out: set[str] = set()
        if self.pixels_uv.shape[0] == 0 or self.image_size == (0, 0):
            return out
        w, h = self.image_size
        m = self.step_px + 1
        u, v = self.pixels_uv[:, 0], self.pixels_uv[:, 1]
        if u.min() < m:
            out.add("left")
        if u.max() >= w - m:
            out.add("right")
        if v.min() < m:
            out.add("top")
        if v.max() >= h - m:
            out.add("bottom")
        return out

    @property
    def ok(self) -> bool:
        """True when a cloud was extracted."""
        return self.reason is None

    @property
    def n_points(self) -> int:
        """Points in the object cloud."""
        return int(self.points_cam.shape[0])

    @property
    def floor_plane_cam(self) -> np.ndarray | None:
        """(4,) floor plane (a, b, c, d), a·x + b·y + c·z + d = 0 in the camera frame, unit
        normal pointing up; None when the floor is unknown."""
        if self.floor_y_m is None:
            return None
        n_cam = self.level.rotation.T @ np.array([0.0, -1.0, 0.0])
        return np.array([*n_cam, self.floor_y_m])

    @property
    def support_level_y_m(self) -> float | None:
        """Level-frame height of the surface the object stands on (support, else floor)."""
        return self.support_y_m if self.support_y_m is not None else self.floor_y_m


class _Timer:
    """Accumulates stage durations in milliseconds."""

    def __init__(self, out: dict[str, float]) -> None:
        self.out = out
        self.t = time.perf_counter()

    def lap(self, stage: str) -> None:
        now = time.perf_counter()
        self.out[stage] = self.out.get(stage, 0.0) + (now - self.t) * 1e3
        self.t = now


@dataclass
class QuadRoi:
    """A quadrilateral's region: a box clipped to the image and the polygon mask in that box.

    The box is the quad's bounding box, grown on each side when `quad_roi` is asked to.

    Attributes:
        u0, v0, u1, v1: the box, pixels (u1, v1 exclusive).
        mask: (v1 - v0, u1 - u0) bool, the quadrilateral's pixels.
        area_px: pixels of the quadrilateral inside the image.
        qu0, qv0, qu1, qv1: the quadrilateral's own bounding box clipped to the image, pixels.
    """

    u0: int
    v0: int
    u1: int
    v1: int
    mask: np.ndarray  # (v1 - v0, u1 - u0) bool
    area_px: float
    qu0: int = 0
    qv0: int = 0
    qu1: int = 0
    qv1: int = 0


def quad_roi(
    corners_px: np.ndarray,
    width: int,
    height: int,
    *,
    min_area_px: float = 64.0,
    grow_fraction: float = 0.0,
    grow_min_px: int = 0,
) -> QuadRoi:
    """The polygon mask of a quadrilateral, clipped to the image, in an optionally grown box.

    Args:
        corners_px: (4, 2) (u, v) pixels, any winding; a self-intersecting quad is replaced
            by its convex hull.
        width: image width, px.
        height: image height, px.
        min_area_px: smallest polygon area (inside the image) accepted, px².
        grow_fraction: the box extends this fraction of the quad's width (height) beyond its
            left and right (top and bottom) sides.
        grow_min_px: smallest growth when grow_fraction > 0, px.

    Raises:
        BadInputError: wrong shape, non-finite corners, entirely outside the image, or degenerate.
    """
    q = np.asarray(corners_px, dtype=np.float64)
    if q.shape != (4, 2):
        raise BadInputError(
            f"corners_px: expected shape (4, 2), got {q.shape}", reason="bad_corners"
        )
    if not np.all(np.isfinite(q)):
        raise BadInputError("corners_px: non-finite corner", reason="bad_corners")
    qu0 = max(0, math.floor(q[:, 0].min()))
    qv0 = max(0, math.floor(q[:, 1].min()))
    qu1 = min(width, math.ceil(q[:, 0].max()) + 1)
    qv1 = min(height, math.ceil(q[:, 1].max()) + 1)
    if qu1 <= qu0 or qv1 <= qv0:
        raise BadInputError(
            f"corners_px: quadrilateral {q.round(1).tolist()} lies outside the {width}x{height} "
            "image",
            reason="outside_image",
        )
    gu = gv = 0
    if grow_fraction > 0:
        gu = max(grow_min_px, math.ceil(grow_fraction * float(np.ptp(q[:, 0]))))
        gv = max(grow_min_px, math.ceil(grow_fraction * float(np.ptp(q[:, 1]))))
    u0, v0 = max(0, qu0 - gu), max(0, qv0 - gv)
    u1, v1 = min(width, qu1 + gu), min(height, qv1 + gv)
    pts: np.ndarray = q.astype(np.float32).reshape(-1, 1, 2)
    if not cv2.isContourConvex(np.round(pts).astype(np.int32)):
        pts = np.asarray(cv2.convexHull(pts))
    mask = np.zeros((v1 - v0, u1 - u0), dtype=np.uint8)
    shifted = np.round((pts.reshape(-1, 2) - [u0, v0]) * 16).astype(np.int32)
    cv2.fillPoly(mask, [shifted], 1, lineType=cv2.LINE_8, shift=4)
    area = float(mask.sum())
    if area < max(min_area_px, 1.0):
        raise BadInputError(
            f"corners_px: degenerate quadrilateral (area {area:.0f} px² inside the image, "
            f"minimum {min_area_px:.0f})",
            reason="degenerate_quad",
        )
    return QuadRoi(u0, v0, u1, v1, mask.astype(bool), area, qu0, qv0, qu1, qv1)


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


def extract_object(
    depth_m: np.ndarray,
    intrinsics: CameraIntrinsics,
    corners_px: np.ndarray,
    *,
    mount: CameraMount | None = None,
    config: ExtractionConfig | None = None,
    level: LevelFrame | None = None,
) -> ExtractedObject:
    """Cut the object inside a quadrilateral out of an organized depth image.

    Never raises on bad input: the returned object carries a `reason` instead.

    Args:
        depth_m: (H, W) float depth, metres, NaN (or 0) = no reading, registered to color.
        intrinsics: the frame's intrinsics (H, W must match).
        corners_px: (4, 2) quadrilateral (u, v) pixels from the 2D stage.
        mount: camera-to-base transform; gives the level frame and the floor.
        config: extraction parameters (use `config.for_label(label)` for class overrides).
        level: a precomputed level frame (from `prepare_frame`); overrides `mount`.

    Returns:
        The object cloud (camera and level frames), the floor used, stage timings.
    """
    cfg = config or ExtractionConfig()
    timings: dict[str, float] = {}
    if level is None:
        if mount is not None:
            level = LevelFrame.from_mount(mount)
        else:
            plane = fit_floor_plane(np.asarray(depth_m, dtype=np.float32), intrinsics)
            level = (
                LevelFrame.from_floor_plane(plane) if plane is not None else LevelFrame.identity()
            )
    empty = np.zeros((0, 3))
    try:
        depth = np.asarray(depth_m)
        if depth.shape != (intrinsics.height, intrinsics.width):
            raise BadInputError(
                f"depth_m: shape {depth.shape} does not match intrinsics "
                f"{intrinsics.height}x{intrinsics.width}",
                reason="bad_depth",
            )
        timer = _Timer(timings)
        grown = cfg.selection == "iou" or (cfg.selection == "plane" and cfg.find_door_frame)
        grow = cfg.grow_fraction if grown else 0.0
        roi = quad_roi(
            corners_px,
            intrinsics.width,
            intrinsics.height,
            min_area_px=cfg.min_quad_area_px,
            grow_fraction=grow,
            grow_min_px=cfg.grow_min_px,
        )
        if cfg.method == "open3d":
            pts, uv, support_y, n_clusters, step = _extract_open3d(
                depth, intrinsics, roi, level, cfg, timer
            )
        else:
            pts, uv, support_y, n_clusters, step = _extract_image(
                depth, intrinsics, roi, level, cfg, timer
            )
        t0 = time.perf_counter()
        pts_level = level.to_level(pts)
        timings["to_level"] = (time.perf_counter() - t0) * 1e3
        timings["total"] = sum(timings.values())
        return ExtractedObject(
            pts,
            pts_level,
            uv,
            level,
            level.floor_y_m if cfg.remove_floor else None,
            support_y,
            cfg.method,
            timings,
            n_clusters,
            image_size=(intrinsics.width, intrinsics.height),
            step_px=step,
        )
    except Vision3dError as exc:
        timings["total"] = sum(timings.values())
        return ExtractedObject(
            empty,
            empty,
            np.zeros((0, 2), dtype=np.int32),
            level,
            level.floor_y_m,
            None,
            cfg.method,
            timings,
            0,
            exc.reason,
            str(exc),
        )


# ---------------------------------------------------------------------------------------------
# Image-space path: every step on the organized depth crop, no kd-tree.


def _median_depth(z: np.ndarray, valid: np.ndarray, ksize: int) -> np.ndarray:
    """Median-filter depth where the whole window is valid; elsewhere keep the raw depth."""
    if ksize not in (3, 5):
        return z
    filled = np.where(valid, z, 0.0).astype(np.float32)
    med = cv2.medianBlur(filled, ksize)
    full = cv2.boxFilter(valid.astype(np.float32), -1, (ksize, ksize), normalize=False)
    return np.where(full >= ksize * ksize - 0.5, med, z)


def _pair_breaks(z: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """(H, W-1) bool: the pair (i, i+1) along axis 1 is a depth discontinuity.

    A pair whose depths differ by more than `tau` is a discontinuity unless either side's
    surface, continued as a plane, predicts the other pixel within `tau`: inverse depth is
    affine in the pixel coordinates on a plane, so a surface seen at a grazing angle (a desk
    top 25 cm under the camera, 3 m away) steps by more than `tau` from row to row without
    being cut into strips.
    """
    with np.errstate(invalid="ignore", divide="ignore"):
        d = z[:, 1:] - z[:, :-1]
        t = np.minimum(tau[:, 1:], tau[:, :-1])
        jump = np.abs(d) > t
        w = 1.0 / z
        smooth = np.zeros(d.shape, dtype=bool)
        if z.shape[1] >= 3:
            # Predict z[i+1] from z[i-1], z[i]; and z[i] from z[i+1], z[i+2].
            fwd = 1.0 / (2.0 * w[:, 1:-1] - w[:, :-2])
            smooth[:, 1:] |= np.abs(z[:, 2:] - fwd) < t[:, 1:]
            bwd = 1.0 / (2.0 * w[:, 1:-1] - w[:, 2:])
            smooth[:, :-1] |= np.abs(z[:, :-2] - bwd) < t[:, :-1]
    return jump & ~smooth


def _jump_broken(z: np.ndarray, cfg: ExtractionConfig) -> np.ndarray:
    """Mask of the farther pixel of every neighbour pair with a depth discontinuity."""
    tau = cfg.depth_jump_m + cfg.depth_jump_per_m2 * z * z
    broken = np.zeros(z.shape, dtype=bool)
    with np.errstate(invalid="ignore"):
        br = _pair_breaks(z, tau)
        far = z[:, 1:] > z[:, :-1]
        broken[:, 1:] |= br & far
        broken[:, :-1] |= br & ~far
        bd = _pair_breaks(z.T, tau.T).T
        far = z[1:, :] > z[:-1, :]
        broken[1:, :] |= bd & far
        broken[:-1, :] |= bd & ~far
    return broken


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


def _background_planes(
    p_level: np.ndarray,
    z: np.ndarray,
    keep: np.ndarray,
    inside: np.ndarray,
    cfg: ExtractionConfig,
) -> tuple[np.ndarray, list[_Plane]]:
    """Points of background vertical planes (walls behind the object) in an organized crop.

    On a sub-grid of at most `background_max_points` points: RANSAC of lines on the ground
    projection of the vertical-surface points (normal within `plane_max_tilt_deg` of
    horizontal), `max_background_planes` rounds, each on the points no earlier plane
    explained. A plane is background when almost nothing of the region lies behind it
    (`background_max_behind`) and either its inliers are seen beyond at least
    `background_min_sides` sides of the quad, or it fills a quarter of the quad with at least
    15% of the quad's points standing in front of it. Its inliers are then removed on the full
    grid, except those whose normal says they are not on the plane (a desk top or a cabinet
    side reaching the wall).

    Args:
        p_level: (H, W, 3) level-frame points, metres (NaN = none).
        z: (H, W) depth, metres, for the noise band.
        keep: (H, W) bool, candidate points (floor already removed).
        inside: (H, W) bool, the quad's pixels.
        cfg: thresholds.

    Returns:
        ((H, W) bool mask of the points to remove, the planes examined).
    """
    with np.errstate(invalid="ignore", divide="ignore"):
        return _background_planes_impl(p_level, z, keep, inside, cfg)


def _background_planes_impl(
    p_level: np.ndarray,
    z: np.ndarray,
    keep: np.ndarray,
    inside: np.ndarray,
    cfg: ExtractionConfig,
) -> tuple[np.ndarray, list[_Plane]]:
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
    gx, gz = ps[..., GROUND_AXES[0]], ps[..., GROUND_AXES[1]]
    gf = np.stack([gx.ravel(), gz.ravel()], axis=1)
    ng = np.stack([normals[..., GROUND_AXES[0]].ravel(), normals[..., GROUND_AXES[1]].ravel()], 1)
    ngf = ng / np.linalg.norm(ng, axis=1, keepdims=True)

    def band_of(zz: np.ndarray) -> np.ndarray:
        return np.maximum(cfg.background_band_m, cfg.background_band_sigmas * kinect_sigma_z_m(zz))

    band = band_of(zs)
    band_f = band.ravel()
    band_full: np.ndarray | None = None
    rng = np.random.default_rng(0)  # deterministic: the same frame gives the same cloud
    sample = flat_idx if flat_idx.size <= 400 else rng.choice(flat_idx, 400, replace=False)
    avail = np.ones(sample.size, dtype=bool)
    strips = _ring_strips(ins)
    kept_in = ks & ins
    n_kept_in = int(np.count_nonzero(kept_in))
    n_hyp = min(cfg.num_iterations, 100)
    for _ in range(cfg.max_background_planes):
        cand = sample[avail]
        if cand.size < 30:
            break
        # Hypotheses are scored and refitted in half the band: a wall 6 cm behind a desk's
        # modesty panel is 4 filtered sigmas away at 4 m, well inside the full band, and a
        # line between them would gather more inliers than either.
        gc, bc, ngc = gf[cand], 0.5 * band_f[cand], ngf[cand]
        # Pairs whose line agrees with both points' normals (within 30°): one surface.
        i = rng.integers(0, cand.size, 10 * n_hyp)
        j = rng.integers(0, cand.size, 10 * n_hyp)
        d = gc[j] - gc[i]
        length = np.sqrt(d[:, 0] ** 2 + d[:, 1] ** 2)
        u = d / length[:, None]
        good = (length > 0.1) & (np.abs(u[:, 0] * ngc[i, 0] + u[:, 1] * ngc[i, 1]) < 0.5)
        good &= np.abs(u[:, 0] * ngc[j, 0] + u[:, 1] * ngc[j, 1]) < 0.5
        sel_h = np.flatnonzero(good)[:n_hyp]
        if sel_h.size == 0:
            break
        nrm = np.stack([-u[sel_h, 1], u[sel_h, 0]], axis=1)
        off = np.sum(gc[i[sel_h]] * nrm, axis=1)
        # float32 and hypotheses along rows: ~8x faster than float64 column reductions.
        res = nrm.astype(np.float32) @ gc.T.astype(np.float32)
        res -= off.astype(np.float32)[:, None]
        np.abs(res, out=res)
        score = (res < bc.astype(np.float32)[None, :]).view(np.uint8).sum(axis=1, dtype=np.int32)
        best = int(np.argmax(score))
        if score[best] < 30:
            break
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
        sd = (gx - centre[0]) * n_w[0] + (gz - centre[1]) * n_w[1]
        inl = ks & (np.abs(sd) < band)
        off_in = kept_in & ~inl
        behind = int(np.count_nonzero(off_in & (sd < -band)))
        front = int(np.count_nonzero(off_in & (sd > band)))
        avail &= ~inl.ravel()[sample]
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
            sides >= cfg.background_min_sides or (fills and (sides >= 1 or not strips))
        )
        planes.append(_Plane(centre, n_w, int(np.count_nonzero(inl)), is_bg, sides, behind_frac))
        if not is_bg:
            continue
        if band_full is None:
            band_full = band_of(z)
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
        removed |= hit[lab]
        if np.count_nonzero(avail) < 0.2 * avail.size:
            break  # the walls explain (almost) every vertical point
    return removed, planes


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


def _select_iou(
    labels: np.ndarray,
    n_labels: int,
    inside: np.ndarray,
    g_level: np.ndarray,
    counts: np.ndarray,
    cfg: ExtractionConfig,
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
    # Footprints: every 4th pixel is plenty for 4 cm cells at about 1 cm spacing.
    pix = np.flatnonzero(kk_all >= 0)[::4]
    kk = kk_all[pix]
    g = g_level.reshape(-1, 2)[pix]
    lo = g.min(axis=0)
    ij = ((g - lo) / cfg.footprint_cell_m).astype(np.int64)
    nx, nz = int(ij[:, 0].max()) + 1, int(ij[:, 1].max()) + 1
    cells_u, inv = np.unique(ij[:, 0] * nz + ij[:, 1], return_inverse=True)
    occ = np.zeros((idx.size, cells_u.size), dtype=np.float32)
    occ[kk, inv.ravel()] = 1.0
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
    kernel = _reach_kernel(
        cfg, g[np.isin(kk, np.flatnonzero(group))].mean(axis=0) if group.any() else lo
    )
    while not group.all():
        new_iou = (g_in + a_in) / (g_all + a_all + q_area - g_in - a_in)
        gain = np.where(~group, new_iou - g_in / (g_all + q_area - g_in), -1.0)
        if gain.max() <= 0:
            break
        foot = np.zeros(nx * nz, dtype=np.uint8)
        foot[cells_u[occ[group].max(axis=0) > 0]] = 1
        dil = cv2.dilate(foot.reshape(nx, nz), kernel).ravel()[cells_u].astype(np.float32)
        gain[(occ @ dil) <= 0] = -1.0
        c = int(np.argmax(gain))
        if gain[c] <= 0:
            break
        group[c] = True
        g_in, g_all = g_in + a_in[c], g_all + a_all[c]
    chosen = [int(idx[best])] + [int(idx[b]) for b in np.flatnonzero(group) if b != best]
    log.debug(
        "event=select_iou clusters=%d best=%d iou=%.3f merged=%d",
        idx.size,
        int(idx[best]),
        g_in / (g_all + q_area - g_in),
        len(chosen) - 1,
    )
    return chosen, int(np.count_nonzero(is_seed))


def _extract_image(
    depth: np.ndarray,
    intrinsics: CameraIntrinsics,
    roi: QuadRoi,
    level: LevelFrame,
    cfg: ExtractionConfig,
    timer: _Timer,
) -> tuple[np.ndarray, np.ndarray, float | None, int, int]:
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
    support_y: float | None = None
    if level.floor_y_m is not None:
        height = level.floor_y_m - p_level[..., DOWN_AXIS]
        if cfg.remove_floor:
            with np.errstate(invalid="ignore"):
                keep &= height > cfg.distance_threshold
        timer.lap("plane")
        if cfg.remove_support_plane and keep.any():
            normals = _unit_normals(p_level, k=2)
            with np.errstate(invalid="ignore"):
                horiz = keep & (
                    np.abs(normals[..., DOWN_AXIS])
                    >= math.cos(math.radians(cfg.plane_max_tilt_deg))
                )
            timer.lap("normals")
            k_in = keep & inside
            h_support = _support_height(height[k_in], horiz[k_in], cfg)
            if h_support is not None:
                with np.errstate(invalid="ignore"):
                    keep &= height > h_support + cfg.distance_threshold
                support_y = level.floor_y_m - h_support
            timer.lap("plane")
    else:
        timer.lap("plane")
    if cfg.selection == "plane":
        wall = _wall_band(p_level, keep & inside, cfg)
        if wall is not None and cfg.find_door_frame:
            # The frame is searched in the grown region (a quad may cut a jamb off); without
            # both jambs the quad bounds the door as before.
            band = _wall_band(p_level, keep & inside, cfg, apply_to=keep)
            framed = (
                _door_frame(p_level, band, inside, level.floor_y_m, cfg)
                if band is not None
                else None
            )
            wall = framed if framed is not None else wall
        if wall is not None:
            rows, cols = np.nonzero(wall)
            timer.lap("cluster")
            out = pts[rows, cols]
            uv = np.stack([cols * step + roi.u0, rows * step + roi.v0], axis=1).astype(np.int32)
            timer.lap("select")
            return out, uv, support_y, 1, step
    if cfg.selection != "iou":
        keep &= inside
    if cfg.remove_background_planes and cfg.max_background_planes > 0 and keep.any():
        bg, planes = _background_planes(p_level, z, keep, inside, cfg)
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
        chosen, n_ok = _select_iou(
            labels, n_labels, inside, p_level[..., list(GROUND_AXES)], counts, cfg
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
    timer.lap("cluster")
    if not chosen:
        n_kept = int(np.count_nonzero(keep))
        raise ExtractionError(
            f"no cluster within [{cfg.min_cluster_size}, {cfg.max_cluster_size}] points "
            f"({n_labels - 1} components, {n_kept * n_eq_per_px:.0f} voxel-equivalent points "
            "after filtering)",
            reason="too_few_points",
        )
    lut = np.zeros(n_labels, dtype=bool)
    lut[np.asarray(chosen) + 1] = True
    rows, cols = np.nonzero(lut[labels])
    out = pts[rows, cols]
    uv = np.stack([cols * step + roi.u0, rows * step + roi.v0], axis=1).astype(np.int32)
    timer.lap("select")
    return out, uv, support_y, n_ok, step


# ---------------------------------------------------------------------------------------------
# The thesis's path through Open3D (PCL equivalents).


def _extract_open3d(
    depth: np.ndarray,
    intrinsics: CameraIntrinsics,
    roi: QuadRoi,
    level: LevelFrame,
    cfg: ExtractionConfig,
    timer: _Timer,
) -> tuple[np.ndarray, np.ndarray, float | None, int, int]:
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
    if cfg.max_planes > 0 and (cfg.remove_floor or cfg.remove_support_plane):
        pcd, support_y = _remove_horizontal_planes(o3d, pcd, level, cfg)
    timer.lap("plane")
    z_probe = crop[roi.mask & valid]
    step = max(1, int(cfg.voxel_size * intrinsics.fx / float(np.percentile(z_probe, 10.0))))
    if cfg.remove_background_planes and cfg.max_background_planes > 0 and len(pcd.points) > 50:
        pcd = _remove_background_o3d(pcd, intrinsics, roi, level, step, cfg)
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
    if not chosen:
        raise ExtractionError(
            f"no cluster within [{cfg.min_cluster_size}, {cfg.max_cluster_size}] points "
            f"({n_lab} clusters from {n} points)",
            reason="too_few_points",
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
) -> Any:
    """The Open3D path's background planes: found as in the image path on the points laid
    back on the pixel grid, then removed point by point (within the band, unless the point's
    own normal says it is a top or a face perpendicular to the wall, outside the band's inner
    half)."""
    pts = np.asarray(pcd.points)
    grid = _Raster.of(pts, intrinsics, roi, level, step)
    keep = np.isfinite(grid.z)
    _, planes = _background_planes(grid.p_level, grid.z, keep, grid.inside, cfg)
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


def _remove_horizontal_planes(
    o3d: Any, pcd: Any, level: LevelFrame, cfg: ExtractionConfig
) -> tuple[Any, float | None]:
    """RANSAC planes perpendicular to the vertical axis: remove the floor and a support plane.

    Each round fits a plane to the points with near-vertical normals that are still candidates;
    the floor (at the known floor height, or the lowest such plane) and a support plane (one with
    enough points above it) are removed with everything below them; the object's own top is
    only taken out of the candidates.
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
            is_floor = abs(plane_y - floor_y) < 0.1
        else:
            is_floor = plane_y >= float(np.percentile(y[alive], 95)) - cfg.distance_threshold
        n_alive = int(np.count_nonzero(alive))
        above = int(np.count_nonzero(alive & (y < plane_y - 2 * cfg.distance_threshold)))
        if is_floor and cfg.remove_floor:
            alive &= y < plane_y - cfg.distance_threshold
        elif (
            not is_floor
            and cfg.remove_support_plane
            and above >= cfg.support_min_above_fraction * n_alive
        ):
            alive &= y < plane_y - cfg.distance_threshold
            support_y = plane_y
        cand[inl] = False
    if floor_y is not None and cfg.remove_floor:
        # Below-the-floor noise and the floor's rim that RANSAC left out.
        alive &= y < floor_y - cfg.distance_threshold
    return pcd.select_by_index(np.flatnonzero(alive)), support_y
