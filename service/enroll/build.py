"""Enrolment: frames in, a model with one more class out (the orchestration of both modules)."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from wheelchair_perception.schemas.frames import RgbdFrame

from ..structures.fusion import DEFAULT_KINDS
from ..vision2d.bof import BagOfFeatures
from ..vision2d.errors import DatasetError
from ..vision2d.features import FeatureConfig
from ..vision2d.model import Recognizer, TrainingImage, add_class, train_recognizer
from ..vision3d.extraction_config import ExtractionConfig
from ..vision3d.geometry import GeometryConfig
from ..vision3d.locate import prepare_frame
from .errors import EnrollError
from .follow import FollowConfig, FollowResult, KeptView, follow, object_size
from .target import check_depth, find_target

logger = logging.getLogger(__name__)

#: Below this yaw spread the object is recognized only near the views seen, degrees.
MIN_SPREAD_DEG = 30.0
#: Below this many keypoints per view on average the object has too little texture.
MIN_FEATURES_PER_VIEW = 150

Progress = Callable[[str, str], object]


class EnrollConfig(BaseModel):
    """Everything enrolment is tuned by."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    follow: FollowConfig = Field(default_factory=FollowConfig)
    extraction: ExtractionConfig = Field(default_factory=ExtractionConfig)
    augment: bool = Field(default=False, description="Add the 15° synthetic views of each crop.")
    refit: Literal["new", "all"] = Field(
        default="new",
        description="Adding to a base: fit only the new class's one-vs-all SVM, the other "
        "classes' SVMs and calibration kept exactly ('new'), or refit every SVM ('all', which "
        "moves the other classes' gates; `perception bench enroll` compares both).",
    )
    vocab_size: int = Field(default=1000, ge=2, description="Words of a model made from scratch.")
    features: FeatureConfig = Field(
        default_factory=FeatureConfig, description="Features of a model made from scratch."
    )


@dataclass
class EnrollSummary:
    """What enrolment did, for the command's summary and the model's metadata."""

    label: str
    found_by: str
    frames: int
    tracked_frames: int
    views: int
    yaw_deg: tuple[float, float]
    pitch_deg: tuple[float, float]
    features_per_view: float
    classes: list[str]
    seconds: float
    lost_at: int | None = None
    skipped: dict[str, int] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    geometric: bool = False
    size_lwh_m: tuple[float, float, float] | None = None
    """The object's measured size (`follow.object_size`), metres, or None."""
    kept: list[dict[str, Any]] = field(default_factory=list)
    """Per kept view: its frame's index in the input, viewpoint (degrees), the crop's box
    ``box_px`` (u0, v0, u1, v1) and its corners ``corners_px`` in that frame's pixels (the
    dashboard draws its thumbnails from them)."""

    @property
    def yaw_spread_deg(self) -> float:
        """Largest minus smallest yaw of the kept views, degrees."""
        return self.yaw_deg[1] - self.yaw_deg[0]

    @property
    def pitch_spread_deg(self) -> float:
        """Largest minus smallest pitch of the kept views, degrees."""
        return self.pitch_deg[1] - self.pitch_deg[0]

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary."""
        return {
            "label": self.label,
            "found_by": self.found_by,
            "frames": self.frames,
            "tracked_frames": self.tracked_frames,
            "views": self.views,
            "yaw_deg": [round(v, 1) for v in self.yaw_deg],
            "pitch_deg": [round(v, 1) for v in self.pitch_deg],
            "features_per_view": round(self.features_per_view, 1),
            "classes": self.classes,
            "seconds": round(self.seconds, 2),
            "lost_at": self.lost_at,
            "skipped": dict(self.skipped),
            "warnings": list(self.warnings),
            "geometric": self.geometric,
            "size_lwh_m": None
            if self.size_lwh_m is None
            else [round(v, 4) for v in self.size_lwh_m],
            "kept": [dict(k) for k in self.kept],
        }


def _geometry_note(label: str, weak: bool) -> list[str]:
    """Whether the geometric detectors will find the object whatever its appearance."""
    if label in DEFAULT_KINDS:
        return [
            f"'{label}' is also found by the geometric detectors (service/structures): a 2D "
            f"detection and a geometric one at the same place are published as one"
        ]
    kind = next((k for k in sorted(set(DEFAULT_KINDS.values())) if k in label.lower()), None)
    if kind is not None:
        return [
            f"if '{label}' is a {kind}, map it in the pipeline's structure_kinds "
            f'({{"{label}": "{kind}"}}) so the {kind} detector\'s geometry is fused with it'
        ]
    if weak:
        return [
            f"'{label}' is not a structure the geometric detectors find (door/desk/bed): it is "
            f"recognized by appearance only"
        ]
    return []


def _warnings(label: str, res: FollowResult, per_view: float) -> list[str]:
    out = []
    yaws = [v.yaw_deg for v in res.views]
    spread = max(yaws) - min(yaws)
    if spread < MIN_SPREAD_DEG:
        out.append(
            f"the views span {spread:.0f}° of yaw ({len(res.views)} kept): '{label}' will be "
            f"recognized only from near where it was seen; move around it (±45°) and enrol again"
        )
    if per_view < MIN_FEATURES_PER_VIEW:
        out.append(
            f"little texture: {per_view:.0f} keypoints per view on average (fewer than "
            f"{MIN_FEATURES_PER_VIEW}); recognition from other angles will be weak"
        )
    out += _geometry_note(label, bool(out))
    return out


def _train(
    label: str, res: FollowResult, base: Recognizer | None, cfg: EnrollConfig, source: str
) -> tuple[Recognizer, int]:
    """The model with the new class (added to ``base``, or from scratch), and its features."""
    items = [
        TrainingImage(v.image, label, v.corners_px, mask=v.mask, name=f"frame{v.frame:05d}")
        for v in res.views
    ]
    yaws = [v.yaw_deg for v in res.views]
    pitches = [v.pitch_deg for v in res.views]
    record: dict[str, Any] = {
        "views": len(res.views),
        "yaw_deg": [round(min(yaws), 1), round(max(yaws), 1)],
        "pitch_deg": [round(min(pitches), 1), round(max(pitches), 1)],
        "source": source,
    }
    size = object_size(res.views, GeometryConfig().thin_width_m)
    if size is not None:
        # What the 3D stage completes a partly seen box to (Recognizer.known_sizes).
        record["size_lwh_m"] = [round(v, 4) for v in size]
    enrolled: dict[str, Any] = {}
    if base is not None and isinstance(base.metadata.get("enrolled"), dict):
        enrolled.update(base.metadata["enrolled"])
    enrolled[label] = record
    try:
        if base is None:
            model, summary = train_recognizer(
                items,
                feature_config=cfg.features,
                bof=BagOfFeatures(cfg.vocab_size),
                augment=cfg.augment,
                metadata={"enrolled": enrolled},
            )
        else:
            model, summary = add_class(
                base, items, augment=cfg.augment, metadata={"enrolled": enrolled}, refit=cfg.refit
            )
    except DatasetError as exc:
        raise EnrollError(f"'{label}' cannot be learnt from its {len(items)} views: {exc}") from exc
    return model, summary.features_total


def _summary(
    label: str, how: str, res: FollowResult, model: Recognizer, n_features: int, seconds: float
) -> EnrollSummary:
    per_view = n_features / max(len(res.views), 1)
    yaws = [v.yaw_deg for v in res.views]
    pitches = [v.pitch_deg for v in res.views]
    return EnrollSummary(
        label=label,
        found_by=how,
        frames=res.frames,
        tracked_frames=res.tracked_frames,
        views=len(res.views),
        yaw_deg=(float(np.min(yaws)), float(np.max(yaws))),
        pitch_deg=(float(np.min(pitches)), float(np.max(pitches))),
        features_per_view=per_view,
        classes=model.classes,
        seconds=seconds,
        lost_at=res.lost_at,
        skipped=res.skipped,
        warnings=_warnings(label, res, per_view),
        geometric=label in DEFAULT_KINDS,
        size_lwh_m=model.known_sizes.get(label),
        kept=[_kept(v) for v in res.views],
    )


def _kept(v: KeptView) -> dict[str, Any]:
    """Where a kept view lies in its frame (JSON-ready)."""
    u0, v0 = v.offset_px
    h, w = v.image.shape[:2]
    corners = np.asarray(v.corners_px, np.float64) + np.array([u0, v0], np.float64)
    return {
        "frame": int(v.frame),
        "yaw_deg": round(float(v.yaw_deg), 1),
        "pitch_deg": round(float(v.pitch_deg), 1),
        "box_px": [int(u0), int(v0), int(u0 + w), int(v0 + h)],
        "corners_px": [[round(float(a), 1), round(float(b), 1)] for a, b in corners],
    }


def enroll(
    frames: Iterable[RgbdFrame],
    label: str,
    *,
    box: tuple[float, float, float, float] | None = None,
    base: Recognizer | None = None,
    config: EnrollConfig | None = None,
    progress: Progress | None = None,
    source: str = "",
) -> tuple[Recognizer, EnrollSummary]:
    """Teach a model one object from a pass of RGB-D frames around it.

    Stages (each reported to ``progress`` as (stage, detail)): ``find`` — the object in the
    first frame (``box``, else the depth cluster on the floor nearest the image centre);
    ``follow`` — tracked through the frames, crops kept at distinct viewpoints, masked by
    depth; ``train`` — the class added to ``base`` (vocabulary kept) or a model from scratch.

    Args:
        frames: the pass, in order (RgbdFrames with registered depth).
        label: the new class's name.
        box: (u1, v1, u2, v2) of the object in the first frame, pixels.
        base: the model to add the class to (left unchanged), or None.
        config: tuning.
        progress: stage reports.
        source: where the frames came from (kept in the model's metadata).

    Returns:
        (the new model, the summary).

    Raises:
        EnrollError: nothing could be enrolled (the message says why).
    """
    t0 = time.perf_counter()
    cfg = config or EnrollConfig()
    say: Progress = progress or (lambda stage, detail: None)
    label = label.strip()
    if not label or "/" in label or len(label) > 255:
        raise EnrollError(f"label {label!r}: use a non-empty name without '/'")
    it: Iterator[RgbdFrame] = iter(frames)
    first = next(it, None)
    if first is None:
        raise EnrollError("the recording holds no frames")
    depth0 = first.depth_m()
    check_depth(depth0, "the first frame")
    say("find", "box" if box is not None else "depth cluster nearest the image centre")
    target = find_target(depth0, first.intrinsics, first.mount, box, cfg.extraction)
    level = prepare_frame((depth0, first.intrinsics, first.mount)).level
    u1, v1 = target.corners_px[0]
    u2, v2 = target.corners_px[2]
    say("follow", f"object at {u1:.0f},{v1:.0f},{u2:.0f},{v2:.0f} (found by {target.how})")
    res = follow(first, target, it, level=level, config=cfg.follow, extraction=cfg.extraction)
    if not res.views:
        raise EnrollError(
            "nothing trackable: the object in the first frame has too little texture for the "
            "tracker; choose a textured object or a tighter --box"
        )
    say("train", f"{len(res.views)} views, base {'none' if base is None else len(base.classes)}")
    model, n_features = _train(label, res, base, cfg, source)
    summary = _summary(label, target.how, res, model, n_features, time.perf_counter() - t0)
    logger.info(
        "event=enrolled label=%s views=%d yaw=%.0f..%.0f pitch=%.0f..%.0f s=%.1f",
        label,
        summary.views,
        *summary.yaw_deg,
        *summary.pitch_deg,
        summary.seconds,
    )
    return model, summary
