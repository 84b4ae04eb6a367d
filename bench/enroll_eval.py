"""Scoring of ``perception bench enroll``: the new class from unseen viewpoints, the others."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from wheelchair_perception.schemas.frames import RgbdFrame
from wheelchair_perception.service.enroll.target import find_target
from wheelchair_perception.service.enroll.viewpoint import reference_of
from wheelchair_perception.service.vision2d.geometry import corner_error_fraction
from wheelchair_perception.service.vision2d.model import Recognizer
from wheelchair_perception.service.vision3d.geometry import GeometryConfig
from wheelchair_perception.service.vision3d.locate import (
    LocateConfig,
    LocatedObject,
    locate_object_full,
    prepare_frame,
)

from .enroll_pass import PassRenderer, Pose

#: A detection is the object when its box overlaps the truth's by this IoU.
MATCH_IOU = 0.5
#: The thesis's corner criterion: mean corner error under 5 % of the diagonal.
CORNER_TOLERANCE = 0.05
#: The issue's 3D target: every side within 2 cm.
SIZE_TOLERANCE_M = 0.02
#: The 3D stage as it treats a label a user enrolled: no built-in class prior (the default
#: config's `cabinet` prior is the test object's own depth), only the size the model measured.
ENROLLED_LOCATE = LocateConfig(geometry=GeometryConfig(class_priors={}))


def box_iou(a: np.ndarray, b: np.ndarray) -> float:
    """IoU of the axis-aligned boxes around two quadrilaterals."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    ax0, ay0 = a.min(axis=0)
    ax1, ay1 = a.max(axis=0)
    bx0, by0 = b.min(axis=0)
    bx1, by1 = b.max(axis=0)
    iw = max(0.0, min(ax1, bx1) - max(ax0, bx0))
    ih = max(0.0, min(ay1, by1) - max(ay0, by0))
    union = (ax1 - ax0) * (ay1 - ay0) + (bx1 - bx0) * (by1 - by0) - iw * ih
    return float(iw * ih / union) if union > 0 else 0.0


@dataclass
class Tally:
    """Detections of one class: true positives, false positives, misses."""

    tp: int = 0
    fp: int = 0
    fn: int = 0

    @property
    def precision(self) -> float:
        return self.tp / (self.tp + self.fp) if self.tp + self.fp else float("nan")

    @property
    def recall(self) -> float:
        return self.tp / (self.tp + self.fn) if self.tp + self.fn else float("nan")

    def as_dict(self) -> dict[str, Any]:
        return {
            "tp": self.tp,
            "fp": self.fp,
            "fn": self.fn,
            "precision": round(self.precision, 4),
            "recall": round(self.recall, 4),
        }


@dataclass
class TestImage:
    """One test image: the truth (label and box; None for no object) and, for the new class's
    renders, the frame and what its 3D and corner scoring need."""

    image: np.ndarray
    label: str | None
    corners_px: np.ndarray | None
    frame: RgbdFrame | None = None
    size_lwh: tuple[float, float, float] | None = None
    plane_corners_px: np.ndarray | None = None
    pose: Pose | None = None


def score_classes(model: Recognizer, images: Iterable[TestImage]) -> dict[str, Tally]:
    """Per class TP/FP/FN over the images (a detection is right with label and IoU ≥ 0.5)."""
    tallies = {c: Tally() for c in model.classes}
    for im in images:
        dets = model.detect(im.image)
        hit = False
        for d in dets:
            t = tallies.setdefault(d.label, Tally())
            ok = (
                d.label == im.label
                and im.corners_px is not None
                and not hit
                and box_iou(d.corners_px, im.corners_px) >= MATCH_IOU
            )
            if ok:
                t.tp += 1
                hit = True
            else:
                t.fp += 1
        if im.label is not None and not hit:
            tallies.setdefault(im.label, Tally()).fn += 1
    return tallies


@dataclass
class EnrolledPlane:
    """The enrolled quadrilateral's corners on the object's plane, world metres."""

    corners_w: np.ndarray


def enrolled_plane(first: RgbdFrame, world_from_camera: np.ndarray) -> EnrolledPlane | None:
    """Where the first frame's quad lies on the object: its corners cast onto the plane fitted
    to the first frame's depth (as enrolment does), in world coordinates."""
    depth = first.depth_m()
    target = find_target(depth, first.intrinsics, first.mount, None)
    ref = reference_of(target.extracted.points_cam, prepare_frame(first).level.rotation)
    if ref is None:
        return None
    K_inv = np.linalg.inv(first.intrinsics.matrix())
    rays = np.c_[target.corners_px, np.ones(4)] @ K_inv.T
    pts_cam = rays * (ref.distance_m / (rays @ ref.normal))[:, None]
    corners_w = pts_cam @ world_from_camera[:3, :3].T + world_from_camera[:3, 3]
    return EnrolledPlane(corners_w)


def project(corners_w: np.ndarray, world_from_camera: np.ndarray, K: np.ndarray) -> np.ndarray:
    """World points → pixels of a camera."""
    T_cw = np.linalg.inv(world_from_camera)
    pc = corners_w @ T_cw[:3, :3].T + T_cw[:3, 3]
    px = pc @ K.T
    return np.asarray(px[:, :2] / px[:, 2:3])


def new_class_tests(
    renderer: PassRenderer, label: str, poses: Sequence[Pose], plane: EnrolledPlane | None
) -> list[TestImage]:
    """Renders of the enrolled object from viewpoints the pass did not keep."""
    out = []
    for i, pose in enumerate(poses):
        frame, res = renderer.render(pose, 10_000 + i)
        gt = res.object(label)
        if gt is None:
            continue
        plane_px = None
        if plane is not None:
            plane_px = project(plane.corners_w, res.world_from_camera, res.intrinsics.matrix())
        size = tuple(float(v) for v in gt.size_lwh)
        out.append(
            TestImage(res.color, label, gt.corners_px, frame, size, plane_px, pose)  # type: ignore[arg-type]
        )
    return out


def _corner_figures(name: str, errors: np.ndarray) -> dict[str, float | None]:
    if not errors.size:
        return {f"corner_{name}_median": None, f"corner_{name}_within_5pct": None}
    return {
        f"corner_{name}_median": round(float(np.median(errors)), 4),
        f"corner_{name}_within_5pct": round(float(np.mean(errors <= CORNER_TOLERANCE)), 4),
    }


def size_figures(errors_m: Any) -> dict[str, Any]:
    """Signed (l, w, h) size errors, metres: the share within SIZE_TOLERANCE_M on every side
    (``within_2cm``), and the per-side median of the signed and of the absolute errors; None
    where there are none."""
    e = np.asarray(errors_m, np.float64).reshape(-1, 3)
    if not e.size:
        return {"within_2cm": None, "signed_median_m": None, "median_m": None}
    return {
        "within_2cm": round(float(np.mean(np.abs(e).max(axis=1) <= SIZE_TOLERANCE_M)), 4),
        "signed_median_m": [round(float(v), 4) for v in np.median(e, axis=0)],
        "median_m": [round(float(v), 4) for v in np.median(np.abs(e), axis=0)],
    }


@dataclass
class NewClassFigures:
    """Recognition, corner and 3D figures of the enrolled class."""

    tally: Tally = field(default_factory=Tally)
    #: Against the true box's image rectangle (what the 3D stage is handed).
    box_corner_errors: list[float] = field(default_factory=list)
    #: Against the enrolled quad cast on the first frame's plane (the planar criterion).
    plane_corner_errors: list[float] = field(default_factory=list)
    size_errors_m: list[list[float]] = field(default_factory=list)
    #: The same detections' boxes without the enrolled size (what the camera measured).
    measured_size_errors_m: list[list[float]] = field(default_factory=list)
    located: int = 0
    #: The 3D stage alone, on the ground-truth box of the same views (a reference).
    truth_box_size_errors_m: list[list[float]] = field(default_factory=list)
    #: Per test view: its pose and both size errors (l, w, h; None where none was measured).
    per_view: list[dict[str, Any]] = field(default_factory=list)

    def truth_box_misses(self) -> dict[str, Any]:
        """The reference's views beyond 2 cm: how many per side (l, w, h), and the worst
        signed error of each side among them (metres)."""
        ref = np.asarray(self.truth_box_size_errors_m).reshape(-1, 3)
        bad = ref[np.max(np.abs(ref), axis=1) > SIZE_TOLERANCE_M] if ref.size else ref
        lo = bad.min(axis=0) if bad.size else []
        hi = bad.max(axis=0) if bad.size else []
        ranges = [[round(float(a), 4), round(float(b), 4)] for a, b in zip(lo, hi, strict=True)]
        return {
            "views": int(bad.shape[0]),
            "by_side": [int(v) for v in np.sum(np.abs(bad) > SIZE_TOLERANCE_M, axis=0)],
            "range_m": ranges,
        }

    def as_dict(self) -> dict[str, Any]:
        box, plane = np.asarray(self.box_corner_errors), np.asarray(self.plane_corner_errors)
        se = size_figures(self.size_errors_m)
        ms = size_figures(self.measured_size_errors_m)
        ref = size_figures(self.truth_box_size_errors_m)
        return {
            **self.tally.as_dict(),
            **_corner_figures("box", box),
            **_corner_figures("plane", plane),
            "located": self.located,
            "size_error_median_m": se["median_m"],
            "size_error_signed_median_m": se["signed_median_m"],
            "size_within_2cm": se["within_2cm"],
            "measured_size_within_2cm": ms["within_2cm"],
            "measured_size_error_signed_median_m": ms["signed_median_m"],
            "truth_box_size_error_median_m": ref["median_m"],
            "truth_box_size_within_2cm": ref["within_2cm"],
            **self._prior_counts(),
        }

    def _prior_counts(self) -> dict[str, int]:
        """Detections whose box the enrolled size completed (``prior_used``), and those of
        them within 2 cm."""
        used = [v for v in self.per_view if v["prior"] and v["error_m"] is not None]
        ok = [v for v in used if max(abs(e) for e in v["error_m"]) <= SIZE_TOLERANCE_M]
        return {"prior_used": len(used), "prior_within_2cm": len(ok)}


def _completed_by_size(located: LocatedObject) -> bool | None:
    """Whether the enrolled size completed the box's width (`footprint.complete_from_known`),
    None without a box."""
    box = located.box
    return None if box is None else box.footprint.method.endswith("+known")


def _size_error(located: LocatedObject, truth: Sequence[float]) -> list[float] | None:
    size = located.detection.size_m
    return None if size is None else [a - b for a, b in zip(size, truth, strict=True)]


def _rounded(values: Sequence[float] | None) -> list[float] | None:
    return None if values is None else [round(float(v), 4) for v in values]


def score_new_class(
    model: Recognizer, label: str, tests: Sequence[TestImage], negatives: Sequence[TestImage]
) -> NewClassFigures:
    """The new class on its own test views (recall, corners, 3D) and on the others' (false
    positives)."""
    fig = NewClassFigures()
    for im in tests:
        assert im.frame is not None and im.size_lwh is not None and im.corners_px is not None
        prepared = prepare_frame(im.frame)
        truth = {"label": label, "score": 1.0, "corners_px": im.corners_px}
        ref_err = _size_error(
            locate_object_full(prepared, truth, config=ENROLLED_LOCATE), im.size_lwh
        )
        if ref_err is not None:
            fig.truth_box_size_errors_m.append(ref_err)
        pose = im.pose
        view: dict[str, Any] = {
            "yaw_deg": pose.yaw_deg if pose else None,
            "pitch_deg": pose.pitch_deg if pose else None,
            "distance_m": pose.distance_m if pose else None,
            "truth_box_error_m": _rounded(ref_err),
            "error_m": None,
            "measured_error_m": None,
            "prior": None,
        }
        fig.per_view.append(view)
        dets = [d for d in model.detect(im.image) if d.label == label]
        good = [d for d in dets if box_iou(d.corners_px, im.corners_px) >= MATCH_IOU]
        fig.tally.fp += len(dets) - min(len(good), 1)
        if not good:
            fig.tally.fn += 1
            continue
        fig.tally.tp += 1
        d = good[0]
        fig.box_corner_errors.append(corner_error_fraction(d.corners_px, im.corners_px))
        if im.plane_corners_px is not None:
            fig.plane_corner_errors.append(corner_error_fraction(d.corners_px, im.plane_corners_px))
        det_full = locate_object_full(prepared, d, config=ENROLLED_LOCATE)
        err = _size_error(det_full, im.size_lwh)
        if err is not None:
            fig.located += 1
            fig.size_errors_m.append(err)
            view["error_m"] = _rounded(err)
            view["prior"] = _completed_by_size(det_full)
        alone = replace(d, known_size_m=None)
        m_err = _size_error(
            locate_object_full(prepared, alone, config=ENROLLED_LOCATE), im.size_lwh
        )
        if m_err is not None:
            fig.measured_size_errors_m.append(m_err)
            view["measured_error_m"] = _rounded(m_err)
    for im in negatives:
        fig.tally.fp += sum(d.label == label for d in model.detect(im.image))
    return fig


def changed_classes(
    before: dict[str, Tally], after: dict[str, Tally], skip: str
) -> dict[str, dict[str, Any]]:
    """The base classes whose TP/FP/FN differ after enrolment."""
    out = {}
    for c, t in before.items():
        a = after.get(c, Tally())
        if c != skip and (a.tp, a.fp, a.fn) != (t.tp, t.fp, t.fn):
            out[c] = {"before": t.as_dict(), "after": a.as_dict()}
    return out
