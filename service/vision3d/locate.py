"""The 3D stage: 2D results (label, quadrilateral) + a depth frame → Detections with 3D boxes."""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from wheelchair_perception.schemas.chair import ChairConfig
from wheelchair_perception.schemas.detections import Detection
from wheelchair_perception.schemas.frames import CameraIntrinsics, CameraMount, RgbdFrame

from . import affordances
from .affordances import AffordanceConfig
from .errors import BadInputError, Vision3DError, as_numbers
from .extraction import ExtractedObject, extract_object
from .extraction_config import ExtractionConfig
from .geometry import BoxEstimate, GeometryConfig, estimate_box
from .planes import fit_floor_plane
from .transforms import LevelFrame

log = logging.getLogger(__name__)


class LocateConfig(BaseModel):
    """Everything the 3D stage is tuned by."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    extraction: ExtractionConfig = Field(default_factory=ExtractionConfig)
    geometry: GeometryConfig = Field(default_factory=GeometryConfig)
    chair: ChairConfig = Field(default_factory=ChairConfig)
    affordances: AffordanceConfig = Field(default_factory=AffordanceConfig)
    fit_floor_without_mount: bool = Field(
        default=True, description="Without a mount, fit the floor plane to level the frame."
    )


@dataclass
class FrameArrays:
    """A frame as plain arrays (what a test or a non-wire caller has).

    Attributes:
        depth_m: (H, W) depth, metres; NaN or 0 = no reading. A uint16 array is read in
            1/intrinsics.depth_scale metres.
        intrinsics: the frame's intrinsics.
        mount: camera-to-base transform, when known.
        color: (H, W, 3) uint8 BGR, optional (only drawing needs it).
    """

    depth_m: np.ndarray
    intrinsics: CameraIntrinsics
    mount: CameraMount | None = None
    color: np.ndarray | None = None


@dataclass
class PreparedFrame:
    """The per-frame part of the 3D stage, computed once and shared by every object.

    Attributes:
        depth_m: (H, W) float32 depth, metres, NaN = no reading.
        intrinsics: the frame's intrinsics.
        mount: camera mount, or None.
        level: the level frame (from the mount, a floor fit, or identity).
        timings_ms: per-frame stage timings.
    """

    depth_m: np.ndarray
    intrinsics: CameraIntrinsics
    mount: CameraMount | None
    level: LevelFrame
    timings_ms: dict[str, float] = field(default_factory=dict)
    _ground: affordances.GroundGrid | None = None

    def ground_grid(self, config: AffordanceConfig | None = None) -> affordances.GroundGrid:
        """The frame's floor / obstacle grid (built on first use; benign race if threaded)."""
        if self._ground is None:
            self._ground = affordances.GroundGrid.from_depth(
                self.depth_m, self.intrinsics, self.level, config or AffordanceConfig()
            )
        return self._ground


def _as_arrays(frame_or_arrays: Any) -> FrameArrays:
    """Accept an RgbdFrame, a FrameArrays, or a (depth_m, intrinsics[, mount]) tuple."""
    if isinstance(frame_or_arrays, FrameArrays):
        return frame_or_arrays
    if isinstance(frame_or_arrays, RgbdFrame):
        return FrameArrays(
            frame_or_arrays.depth_m(), frame_or_arrays.intrinsics, frame_or_arrays.mount
        )
    if isinstance(frame_or_arrays, tuple | list) and 2 <= len(frame_or_arrays) <= 3:
        return FrameArrays(*frame_or_arrays)
    raise BadInputError(
        f"frame: expected RgbdFrame, FrameArrays or (depth_m, intrinsics[, mount]), got "
        f"{type(frame_or_arrays).__name__}",
        reason="bad_frame",
    )


def _depth_metres(depth: np.ndarray, intrinsics: CameraIntrinsics) -> np.ndarray:
    d = np.asarray(depth)
    if d.shape != (intrinsics.height, intrinsics.width):
        raise BadInputError(
            f"depth: shape {d.shape} does not match intrinsics {intrinsics.height}x"
            f"{intrinsics.width}",
            reason="bad_depth",
        )
    if np.issubdtype(d.dtype, np.integer):
        out = d.astype(np.float32) / np.float32(intrinsics.depth_scale)
    else:
        out = d.astype(np.float32, copy=True)
    out[~(out > 0)] = np.nan  # 0, negatives and NaN: no reading
    return out


def prepare_frame(frame_or_arrays: Any, *, config: LocateConfig | None = None) -> PreparedFrame:
    """The per-frame part: depth in metres and the level frame (mount, else a floor fit).

    Args:
        frame_or_arrays: an RgbdFrame, a FrameArrays or (depth_m, intrinsics[, mount]).
        config: 3D-stage configuration.

    Returns:
        The prepared frame, to pass to `locate_object` (thread-safe: read only).

    Raises:
        BadInputError: the frame is not usable at all (wrong type or shape).
    """
    cfg = config or LocateConfig()
    t0 = time.perf_counter()
    fa = _as_arrays(frame_or_arrays)
    depth = _depth_metres(fa.depth_m, fa.intrinsics)
    t1 = time.perf_counter()
    if fa.mount is not None:
        level = LevelFrame.from_mount(fa.mount)
    elif cfg.fit_floor_without_mount:
        plane = fit_floor_plane(depth, fa.intrinsics)
        level = LevelFrame.from_floor_plane(plane) if plane is not None else LevelFrame.identity()
        log.debug("event=floor_fit source=%s", level.source)
    else:
        level = LevelFrame.identity()
    t2 = time.perf_counter()
    return PreparedFrame(
        depth,
        fa.intrinsics,
        fa.mount,
        level,
        {"depth": (t1 - t0) * 1e3, "level": (t2 - t1) * 1e3},
    )


def _field(det: Any, name: str, default: Any = None) -> Any:
    if isinstance(det, Mapping):
        return det.get(name, default)
    return getattr(det, name, default)


def two_d_part(det: Any) -> tuple[dict[str, Any], np.ndarray | None, str | None]:
    """The Detection fields of a 2D result, its corners array, and a reason if unusable."""
    label = str(_field(det, "label", "") or "unknown")[:64]
    try:
        score = float(_field(det, "score", 0.0))
        score = min(1.0, max(0.0, score)) if math.isfinite(score) else 0.0
    except (TypeError, ValueError):
        score = 0.0
    try:
        inliers = max(0, int(_field(det, "inliers", 0) or 0))
    except (TypeError, ValueError):
        inliers = 0
    try:
        det_id = max(0, int(_field(det, "id", 0) or 0))
    except (TypeError, ValueError):
        det_id = 0
    corners: np.ndarray | None
    reason = None
    try:
        corners = np.asarray(_field(det, "corners_px"), dtype=np.float64)
        if corners.shape != (4, 2):
            reason = f"bad_corners: expected (4, 2) corners_px, got shape {corners.shape}"
            corners = None
        elif not np.all(np.isfinite(corners)):
            reason = "bad_corners: non-finite corners_px"
    except (TypeError, ValueError) as exc:
        corners, reason = None, f"bad_corners: {exc}"
    shown = corners if corners is not None and np.all(np.isfinite(corners)) else np.zeros((4, 2))
    part = {
        "id": det_id,
        "label": label,
        "score": score,
        "corners_px": [(float(u), float(v)) for u, v in shown],
        "inliers": inliers,
    }
    return part, corners, reason


def seeds_of(det: Any) -> Any:
    """A 2D result's seeds: its `seeds_px`, else a detector result's inliers (`inlier_xy`),
    else None (no evidence: the quad-based selection decides alone)."""
    seeds = _field(det, "seeds_px")
    return _field(det, "inlier_xy") if seeds is None else seeds


#: Largest known size accepted from a 2D result, metres (a room's span).
MAX_KNOWN_SIZE_M = 20.0


def known_size_of(det: Any) -> tuple[float, float, float] | None:
    """A 2D result's ``known_size_m`` (the instance's length, width, height as its model
    knows them, from enrolment), or None when it has none.

    Raises:
        BadInputError: not three finite sizes in (0, MAX_KNOWN_SIZE_M] (``bad_known_size``).
    """
    raw = _field(det, "known_size_m")
    if raw is None:
        return None
    v = as_numbers(raw, "known_size_m", "bad_known_size")
    if (
        v.shape != (3,)
        or not np.all(np.isfinite(v))
        or np.any(v <= 0)
        or np.any(v > MAX_KNOWN_SIZE_M)
    ):
        raise BadInputError(
            f"known_size_m: expected 3 sizes in (0, {MAX_KNOWN_SIZE_M:g}] m, got {raw!r}",
            reason="bad_known_size",
        )
    return float(v[0]), float(v[1]), float(v[2])


def _tup(v: np.ndarray) -> tuple[float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]))


def _fill(part: dict[str, Any], ex: ExtractedObject, box: BoxEstimate) -> dict[str, Any]:
    assert box.center_cam is not None and box.corners_cam is not None
    out = dict(part)
    out.update(
        center_m=_tup(box.center_cam),
        size_m=_tup(box.size_lwh_m),
        yaw_deg=float(box.yaw_deg),
        distance_m=float(box.distance_m),
        corners_m=[_tup(c) for c in box.corners_cam],
        n_points=ex.n_points,
        uncertainty_m=float(box.uncertainty_m),
        reason=None,
    )
    if box.center_base is not None:
        out["base_position_m"] = _tup(box.center_base)
        out["base_yaw_deg"] = box.base_yaw_deg
    return out


@dataclass
class LocatedObject:
    """Everything `locate_object` computed for one 2D result (for tools and benchmarks)."""

    detection: Detection
    extracted: ExtractedObject | None = None
    box: BoxEstimate | None = None
    timings_ms: dict[str, float] = field(default_factory=dict)


def locate_object_full(
    prepared: PreparedFrame, det2d: Any, *, config: LocateConfig | None = None
) -> LocatedObject:
    """`locate_object`, also returning the extracted cloud and the box estimate."""
    cfg = config or LocateConfig()
    part, corners, reason = two_d_part(det2d)
    timings: dict[str, float] = {}
    if reason is not None or corners is None:
        log.info("event=locate_skipped label=%s reason=%s", part["label"], reason)
        return LocatedObject(Detection(**part, reason=reason), timings_ms=timings)
    ex: ExtractedObject | None = None
    try:
        known = known_size_of(det2d)
        ecfg = cfg.extraction.for_label(part["label"])
        ex = extract_object(
            prepared.depth_m,
            prepared.intrinsics,
            corners,
            config=ecfg,
            level=prepared.level,
            seeds_px=seeds_of(det2d),
        )
        timings.update({f"extract.{k}": v for k, v in ex.timings_ms.items()})
        if not ex.ok:
            log.info(
                "event=locate_no_cloud label=%s reason=%s detail=%r",
                part["label"],
                ex.reason,
                ex.detail,
            )
            return LocatedObject(
                Detection(**part, reason=f"{ex.reason}: {ex.detail}"), ex, timings_ms=timings
            )
        t0 = time.perf_counter()
        box = estimate_box(
            ex.points_level,
            config=cfg.geometry,
            support_y_m=ex.support_level_y_m,
            level=prepared.level,
            bottom_unseen="bottom" in ex.borders,
            label=part["label"],
            known_size_m=known,
        )
        t1 = time.perf_counter()
        timings["geometry"] = (t1 - t0) * 1e3
        fields = _fill(part, ex, box)
        fields.update(
            affordances.for_label(
                part["label"], ex, box, prepared, chair=cfg.chair, config=cfg.affordances
            )
        )
        timings["affordance"] = (time.perf_counter() - t1) * 1e3
        return LocatedObject(Detection(**fields), ex, box, timings)
    except Vision3DError as exc:
        log.info(
            "event=locate_failed label=%s reason=%s detail=%r", part["label"], exc.reason, str(exc)
        )
        return LocatedObject(
            Detection(**part, reason=f"{exc.reason}: {exc}"), ex, timings_ms=timings
        )
    except Exception as exc:  # the daemon goes on: count, log once, report a reason
        log.warning(
            "event=locate_error label=%s error=%s detail=%r",
            part["label"],
            type(exc).__name__,
            str(exc),
            exc_info=log.isEnabledFor(logging.DEBUG),
        )
        return LocatedObject(
            Detection(**part, reason=f"internal_error: {type(exc).__name__}: {exc}"),
            ex,
            timings_ms=timings,
        )


def locate_object(
    prepared: PreparedFrame,
    det2d: Any,
    *,
    config: LocateConfig | None = None,
    timings: dict[str, float] | None = None,
) -> Detection:
    """The per-object part: extraction, geometry and affordances for one 2D result.

    Never raises: on bad input the Detection keeps its 2D part and carries a `reason`.
    Thread-safe for concurrent calls on the same `prepared` frame.

    Args:
        prepared: from `prepare_frame`.
        det2d: anything with label, score, corners_px (4, 2) pixels TL, TR, BR, BL, and
            optionally inliers, id, seeds_px and known_size_m (the instance's size, from
            enrolment) (a vision2d Detection2D, a schemas Detection, a dict).
        config: 3D-stage configuration (class overrides applied by label).
        timings: if given, stage milliseconds are added to it ("extract.<stage>", "geometry",
            "affordance").

    Returns:
        The Detection, with its 3D fields when a box could be made.
    """
    res = locate_object_full(prepared, det2d, config=config)
    if timings is not None:
        for k, v in res.timings_ms.items():
            timings[k] = timings.get(k, 0.0) + v
    return res.detection


def locate(
    frame_or_arrays: Any,
    detections2d: Iterable[Any],
    *,
    config: LocateConfig | None = None,
    timings: dict[str, float] | None = None,
) -> list[Detection]:
    """The 3D stage for a list of 2D results; never raises.

    Args:
        frame_or_arrays: an RgbdFrame, a FrameArrays or (depth_m, intrinsics[, mount]); depth
            registered to color (1:1 pixels).
        detections2d: 2D results (label, score, corners_px (4, 2) pixels, inliers).
        config: 3D-stage configuration.
        timings: if given, per-stage milliseconds summed over the objects are added to it.

    Returns:
        One Detection per 2D result, in order; those without a 3D box carry a `reason`.
    """
    dets: Sequence[Any] = list(detections2d)
    try:
        prepared = prepare_frame(frame_or_arrays, config=config)
    except Exception as exc:  # bad frame: every detection keeps its 2D part
        reason = exc.reason if isinstance(exc, Vision3DError) else "internal_error"
        log.warning("event=prepare_failed reason=%s detail=%r", reason, str(exc))
        out = []
        for d in dets:
            part, _, r = two_d_part(d)
            out.append(Detection(**part, reason=r or f"{reason}: {exc}"))
        return out
    if timings is not None:
        for k, v in prepared.timings_ms.items():
            timings[f"prepare.{k}"] = timings.get(f"prepare.{k}", 0.0) + v
    return [locate_object(prepared, d, config=config, timings=timings) for d in dets]
