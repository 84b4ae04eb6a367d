"""The object followed through the frames; crops kept at distinct viewpoints, masked by depth."""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Literal

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from wheelchair_perception.schemas.frames import RgbdFrame

from ..vision2d.quadtrack import QuadTracker, QuadTrackerConfig, Track2D
from ..vision3d.errors import GeometryError
from ..vision3d.extraction import ExtractedObject, extract_object
from ..vision3d.extraction_config import ExtractionConfig
from ..vision3d.geometry import estimate_box
from ..vision3d.transforms import LevelFrame
from .errors import EnrollError
from .target import Target, check_depth, object_mask
from .viewpoint import Reference, reference_of, viewpoint_deg

logger = logging.getLogger(__name__)

#: Grey the background is painted with in a kept crop (no keypoints there).
BACKGROUND_GREY = 128


class FollowConfig(BaseModel):
    """How views are chosen while following the object."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    spacing_deg: float = Field(
        default=15.0, gt=0, le=90, description="Smallest angle between kept views (thesis 15°)."
    )
    max_views: int = Field(default=40, ge=1, le=1000, description="Views kept at most.")
    min_inside: float = Field(
        default=0.9, gt=0, le=1, description="Fraction of the quadrilateral inside the image."
    )
    margin_px: int = Field(default=8, ge=0, le=100, description="Crop margin around the object.")
    mask_grow: float = Field(
        default=1.0,
        ge=0,
        le=5,
        description="The region a later frame's depth mask is searched in: the tracked "
        "quadrilateral's box grown by this fraction of its width (height) beyond each side. "
        "The quadrilateral is the dominant plane's, so an oblique view's side lies outside it; "
        "the tracked points (seeds) say which cluster is the object, the region only bounds "
        "the search (0: the quadrilateral alone, which cuts the side off).",
    )
    view_corners: Literal["quad", "silhouette"] = Field(
        default="silhouette",
        description="A kept view's corners: the box around its depth mask (the whole object "
        "as seen from there, sides included: what the 3D stage needs from a detection) or the "
        "tracked quadrilateral (the dominant plane's: what the first frame's box became; "
        "`perception bench enroll` compares both).",
    )
    tracker: QuadTrackerConfig = Field(
        default_factory=lambda: QuadTrackerConfig(max_points=200, min_points=12, max_tracks=1)
    )


@dataclass
class KeptView:
    """One crop of the object.

    Attributes:
        frame: index of its frame in the input.
        image: BGR crop, background painted grey.
        mask: (h, w) bool, the object's pixels in the crop.
        corners_px: (4, 2) the tracked quadrilateral in the crop, pixels.
        yaw_deg, pitch_deg: viewpoint relative to the first frame.
        offset_px: (u, v) of the crop's top-left corner in the frame.
        size_lwh_m: the 3D stage's box of the view's depth mask (length, width, height),
            metres, or None where no box could be made.
    """

    frame: int
    image: np.ndarray
    mask: np.ndarray
    corners_px: np.ndarray
    yaw_deg: float
    pitch_deg: float
    offset_px: tuple[int, int]
    size_lwh_m: tuple[float, float, float] | None = None


@dataclass
class FollowResult:
    """What following gave: the kept views and what happened on the way."""

    views: list[KeptView]
    frames: int = 0
    tracked_frames: int = 0
    lost_at: int | None = None
    skipped: dict[str, int] = field(default_factory=dict)


def _inside_fraction(quad: np.ndarray, width: int, height: int) -> float:
    area = abs(float(cv2.contourArea(quad.astype(np.float32))))
    if area <= 0:
        return 0.0
    rect = np.array([[0, 0], [width, 0], [width, height], [0, height]], np.float32)
    inter, _ = cv2.intersectConvexConvex(quad.astype(np.float32), rect)
    return float(inter) / area


def crop_view(
    color: np.ndarray, mask: np.ndarray, quad: np.ndarray, margin_px: int, corners: str = "quad"
) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[int, int]]:
    """The object's crop (background grey), its mask, corners in the crop and the offset.

    ``corners``: "quad" (the tracked quadrilateral) or "silhouette" (the mask's box).
    """
    h, w = mask.shape
    vs, us = np.nonzero(mask)
    u0 = int(max(0, min(us.min(), quad[:, 0].min()) - margin_px))
    v0 = int(max(0, min(vs.min(), quad[:, 1].min()) - margin_px))
    u1 = int(min(w, max(us.max(), quad[:, 0].max()) + margin_px + 1))
    v1 = int(min(h, max(vs.max(), quad[:, 1].max()) + margin_px + 1))
    crop = color[v0:v1, u0:u1].copy()
    m = mask[v0:v1, u0:u1]
    crop[~m] = BACKGROUND_GREY
    if corners == "silhouette":
        x0, x1, y0, y1 = float(us.min()), float(us.max()), float(vs.min()), float(vs.max())
        quad = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
    return crop, m.copy(), (quad - [u0, v0]).astype(np.float32), (u0, v0)


def _far_enough(yaw: float, pitch: float, kept: list[KeptView], spacing: float) -> bool:
    return all(math.hypot(yaw - v.yaw_deg, pitch - v.pitch_deg) >= spacing for v in kept)


def search_region(quad: np.ndarray, width: int, height: int, grow: float) -> np.ndarray:
    """The box around ``quad`` grown by ``grow`` of its width (height) on every side, clipped
    to the image: corners TL, TR, BR, BL, pixels."""
    q = np.asarray(quad, np.float64)
    (u0, v0), (u1, v1) = q.min(axis=0), q.max(axis=0)
    du, dv = grow * (u1 - u0), grow * (v1 - v0)
    u0, u1 = max(0.0, u0 - du), min(width - 1.0, u1 + du)
    v0, v1 = max(0.0, v0 - dv), min(height - 1.0, v1 + dv)
    return np.array([[u0, v0], [u1, v0], [u1, v1], [u0, v1]], np.float64)


def measured_size(ex: ExtractedObject) -> tuple[float, float, float] | None:
    """The 3D stage's box of an extracted cloud (length, width, height), metres, measured
    alone (no class prior), or None where none can be made."""
    try:
        box = estimate_box(
            ex.points_level, support_y_m=ex.support_level_y_m, bottom_unseen="bottom" in ex.borders
        )
    except GeometryError:
        return None
    length, width, height = (float(v) for v in box.size_lwh_m)
    return length, width, height


#: Fewest kept views with a box for the object's size to be recorded.
MIN_SIZE_VIEWS = 2


def object_size(views: list[KeptView], thin_width_m: float) -> tuple[float, float, float] | None:
    """The object's size from its kept views' boxes (length, width, height), metres, or None
    when fewer than MIN_SIZE_VIEWS views gave one.

    Each view's box is a lower bound on the object's length and width (a face seen at a grazing
    angle loses its far end at the silhouette's edge), so both are the 75th percentile over the
    views, the width over the views that saw one (a footprint at least ``thin_width_m`` wide:
    seen from one face a box shows none; when no view saw one the object is that thin). The
    height stands on the support in every view: its median.
    """
    sizes = np.array([v.size_lwh_m for v in views if v.size_lwh_m is not None], np.float64)
    if sizes.shape[0] < MIN_SIZE_VIEWS:
        return None
    wide = sizes[sizes[:, 1] >= thin_width_m, 1]
    length = float(np.percentile(sizes[:, 0], 75))
    width = float(np.percentile(wide if wide.size else sizes[:, 1], 75))
    return max(length, width), min(length, width), float(np.median(sizes[:, 2]))


def _frame_mask(
    frame: RgbdFrame, quad: np.ndarray, seeds: np.ndarray, cfg: ExtractionConfig, grow: float
) -> tuple[np.ndarray, ExtractedObject] | None:
    """The object's pixels in a frame by depth, and its cloud: the tracked points as seeds,
    searched in the tracked quad's box grown by ``grow`` (the object's sides lie beyond the
    quad)."""
    w, h = frame.intrinsics.width, frame.intrinsics.height
    region = search_region(quad, w, h, grow) if grow > 0 else quad
    ex = extract_object(
        frame.depth_m(), frame.intrinsics, region, mount=frame.mount, config=cfg, seeds_px=seeds
    )
    if not ex.ok or ex.n_points == 0:
        return None
    return object_mask(ex, (frame.intrinsics.height, frame.intrinsics.width)), ex


def _view_at(
    i: int,
    frame: RgbdFrame,
    track: Track2D,
    vp: tuple[float, float],
    cfg: FollowConfig,
    ecfg: ExtractionConfig,
    skipped: dict[str, int],
) -> KeptView | None:
    """The view of a frame at a new viewpoint, or None (why counted in ``skipped``)."""
    quad = track.corners_px
    w, h = frame.intrinsics.width, frame.intrinsics.height
    if _inside_fraction(quad, w, h) < cfg.min_inside:
        skipped["outside"] = skipped.get("outside", 0) + 1
        return None
    try:
        check_depth(frame.depth_m(), f"frame {i}")
    except EnrollError:
        skipped["no_depth"] = skipped.get("no_depth", 0) + 1
        return None
    found = _frame_mask(frame, quad, track.pts / cfg.tracker.scale, ecfg, cfg.mask_grow)
    if found is None or not found[0].any():
        skipped["no_cloud"] = skipped.get("no_cloud", 0) + 1
        return None
    mask, ex = found
    image, m, corners, offset = crop_view(
        frame.color_array(), mask, quad, cfg.margin_px, cfg.view_corners
    )
    return KeptView(i, image, m, corners, vp[0], vp[1], offset, measured_size(ex))


def follow(
    first: RgbdFrame,
    target: Target,
    frames: Iterable[RgbdFrame],
    *,
    level: LevelFrame,
    config: FollowConfig | None = None,
    extraction: ExtractionConfig | None = None,
) -> FollowResult:
    """Follow the object from the first frame through ``frames``, keeping distinct views.

    The first frame's view is always kept; a later frame is kept when its viewpoint is at
    least ``spacing_deg`` from every kept one, its quadrilateral is at least ``min_inside``
    in the image, and its depth gives the object's pixels (the mask). Following stops when the
    tracker loses the object.

    Args:
        first: the first frame.
        target: the object in it.
        frames: the frames after it, in order.
        level: the first frame's level frame.
        config: view selection.
        extraction: the 3D module's extraction parameters (for the masks).
    """
    cfg = config or FollowConfig()
    ecfg = extraction or ExtractionConfig()
    tracker = QuadTracker(cfg.tracker)
    quad0 = np.asarray(target.corners_px, np.float64)
    ref: Reference | None = reference_of(target.extracted.points_cam, level.rotation)
    K = first.intrinsics.matrix()
    tracker.step(0, first.color_array())
    tracker.recognized(0, [{"label": "target", "score": 1.0, "corners_px": quad0}])
    out = FollowResult(views=[], frames=1)
    if not tracker.tracks:
        return out
    image, m, corners, offset = crop_view(
        first.color_array(), target.mask, quad0, cfg.margin_px, cfg.view_corners
    )
    size0 = measured_size(target.extracted)
    out.views.append(KeptView(0, image, m, corners, 0.0, 0.0, offset, size0))
    out.tracked_frames = 1
    for i, frame in enumerate(frames, start=1):
        out.frames += 1
        tracks = tracker.step(i, frame.color_array())
        if not tracks:
            out.lost_at = i
            logger.info("event=target_lost frame=%d stats=%s", i, tracker.stats)
            break
        out.tracked_frames += 1
        quad = tracks[0].corners_px
        if len(out.views) >= cfg.max_views or ref is None:
            continue
        vp = viewpoint_deg(quad0, quad, K, ref)
        if vp is None:
            out.skipped["viewpoint"] = out.skipped.get("viewpoint", 0) + 1
            continue
        if not _far_enough(vp[0], vp[1], out.views, cfg.spacing_deg):
            continue
        view = _view_at(i, frame, tracks[0], vp, cfg, ecfg, out.skipped)
        if view is not None:
            out.views.append(view)
            logger.info("event=view_kept frame=%d yaw_deg=%.1f pitch_deg=%.1f", i, *vp)
    return out
