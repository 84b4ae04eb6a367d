"""Object extraction (thesis §5.2): quadrilateral crop → filters → floor removal → clusters."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from wheelchair_perception.schemas.frames import CameraIntrinsics, CameraMount

from .errors import BadInputError, Vision3DError
from .extract_image import _extract_image
from .extract_open3d import _extract_open3d
from .extraction_config import ExtractionConfig
from .planes import fit_floor_plane
from .region import Job, QuadRoi, _Timer, quad_roi
from .seeds import validate_seeds
from .transforms import LevelFrame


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


def _level_of(
    depth_m: np.ndarray, intrinsics: CameraIntrinsics, mount: CameraMount | None
) -> LevelFrame:
    """The level frame from the mount, else from the frame's floor, else the camera's own."""
    if mount is not None:
        return LevelFrame.from_mount(mount)
    plane = fit_floor_plane(np.asarray(depth_m, dtype=np.float32), intrinsics)
    return LevelFrame.from_floor_plane(plane) if plane is not None else LevelFrame.identity()


def _roi_of(corners_px: np.ndarray, intrinsics: CameraIntrinsics, cfg: ExtractionConfig) -> QuadRoi:
    """The quadrilateral's region, grown for the selections that look beyond it."""
    grown = cfg.selection == "iou" or (cfg.selection == "plane" and cfg.find_door_frame)
    grow = cfg.grow_fraction if grown else 0.0
    return quad_roi(
        corners_px,
        intrinsics.width,
        intrinsics.height,
        min_area_px=cfg.min_quad_area_px,
        grow_fraction=grow,
        grow_min_px=cfg.grow_min_px,
    )


def extract_object(
    depth_m: np.ndarray,
    intrinsics: CameraIntrinsics,
    corners_px: np.ndarray,
    *,
    mount: CameraMount | None = None,
    config: ExtractionConfig | None = None,
    level: LevelFrame | None = None,
    seeds_px: np.ndarray | None = None,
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
        seeds_px: (N, 2) (u, v) pixels the 2D stage verified on the object (homography
            inliers, tracked points): the selection keeps what they support (`seeds.py`).
            None: no evidence, `config.selection` decides alone.

    Returns:
        The object cloud (camera and level frames), the floor used, stage timings.
    """
    cfg = config or ExtractionConfig()
    timings: dict[str, float] = {}
    if level is None:
        level = _level_of(depth_m, intrinsics, mount)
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
        roi = _roi_of(corners_px, intrinsics, cfg)
        backend = _extract_open3d if cfg.method == "open3d" else _extract_image
        seeds = validate_seeds(seeds_px, intrinsics.width, intrinsics.height)
        job = Job(depth, intrinsics, roi, level, cfg, timer, seeds if cfg.use_seeds else None)
        pts, uv, support_y, n_clusters, step = backend(job)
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
    except Vision3DError as exc:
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
