"""One Detection per object: a 2D detection and a geometric one of the same structure fused."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import cv2
import numpy as np
from wheelchair_perception.schemas.detections import Detection

#: The structure kind each appearance label is, by default: the generic labels themselves.
DEFAULT_KINDS: dict[str, str] = {"door": "door", "desk": "desk", "bed": "bed"}

# The geometry's box, copied onto an appearance detection that has none (its own box, made
# from the cloud its quadrilateral and seeds selected, is kept when it has one: it follows the
# class's box convention, e.g. a bed's headboard, which a mattress top does not).
_BOX = (
    "center_m",
    "size_m",
    "yaw_deg",
    "distance_m",
    "corners_m",
    "base_position_m",
    "base_yaw_deg",
    "n_points",
    "uncertainty_m",
)
# What the structure detectors measure for the chair, always taken from them.
_AFFORDANCE = ("door", "desk", "bed")


def _ground_distance_m(a: Detection, b: Detection) -> float | None:
    if a.center_m is None or b.center_m is None:
        return None
    # Camera x (right) and z (forward): the vertical axis does not separate two structures.
    return math.hypot(a.center_m[0] - b.center_m[0], a.center_m[2] - b.center_m[2])


def _image_iou(a: Detection, b: Detection) -> float:
    def box(d: Detection) -> tuple[float, float, float, float]:
        us = [p[0] for p in d.corners_px]
        vs = [p[1] for p in d.corners_px]
        return min(us), min(vs), max(us), max(vs)

    a0, a1, a2, a3 = box(a)
    b0, b1, b2, b3 = box(b)
    iw, ih = max(0.0, min(a2, b2) - max(a0, b0)), max(0.0, min(a3, b3) - max(a1, b1))
    inter = iw * ih
    union = (a2 - a0) * (a3 - a1) + (b2 - b0) * (b3 - b1) - inter
    return inter / union if union > 0 else 0.0


def same_structure(
    appearance: Detection, geometric: Detection, *, reach_m: float = 0.5, min_iou: float = 0.3
) -> bool:
    """True when the two detections are one structure: their boxes' centres are within
    max(reach_m, 15 % of the distance) on the ground, or, when the 2D one has no box, their
    image rectangles overlap by `min_iou`."""
    d = _ground_distance_m(appearance, geometric)
    if d is not None:
        far = geometric.distance_m or 0.0
        return d <= max(reach_m, 0.15 * far)
    return _image_iou(appearance, geometric) >= min_iou


def fuse(
    appearance: Sequence[Detection],
    geometric: Sequence[Detection],
    *,
    kinds: Mapping[str, str] | None = None,
) -> list[Detection]:
    """The frame's detections, each structure once.

    A geometric detection that is the same structure as an appearance detection of its kind
    is merged into it (source 'both': the 2D label, score, quadrilateral and track id name the
    instance; the structure detectors' affordance measures what the chair needs — clear width,
    knee room, free side —, and their box stands in where the appearance one has none). The
    others are kept as they are (geometric ones with their generic label, source 'geometry').

    Args:
        appearance: the located 2D detections, in order.
        geometric: the structure detectors' detections.
        kinds: the structure kind ('door', 'desk', 'bed') of each appearance label that is
            one (default: the generic labels themselves).

    Returns:
        Appearance detections (fused where matched) in their order, then unmatched geometric
        ones.
    """
    kind_of = DEFAULT_KINDS if kinds is None else kinds
    left = list(geometric)
    out: list[Detection] = []
    for det in appearance:
        kind = kind_of.get(det.label)
        match = None
        if kind is not None:
            cands = [g for g in left if g.label == kind and same_structure(det, g)]
            if cands:
                match = min(cands, key=lambda g: _ground_distance_m(det, g) or 0.0)
        if match is None:
            out.append(det)
            continue
        left.remove(match)
        fields = {k: getattr(match, k) for k in _AFFORDANCE}
        if det.size_m is None:
            fields.update({k: getattr(match, k) for k in _BOX})
        out.append(det.model_copy(update={**fields, "source": "both", "reason": None}))
    return out + left


def _footprint_and_span(d: Detection) -> tuple[np.ndarray, float, float] | None:
    """The box's footprint (4, 2) on the camera's x-z plane (bottom corners) and its vertical
    span (camera y, down) as (top, bottom); None without a box."""
    if d.corners_m is None:
        return None
    c = np.asarray(d.corners_m, np.float32)
    if not np.isfinite(c).all():
        return None
    foot = cv2.convexHull(c[:4][:, [0, 2]]).reshape(-1, 2)
    return foot, float(c[:, 1].min()), float(c[:, 1].max())


def same_object(a: Detection, b: Detection, min_overlap: float = 0.3) -> bool:
    """True when two detections of one label have boxes that are one object: their footprints
    overlap by `min_overlap` of the smaller one, and so do their vertical spans (two boxes
    stacked on a shelf share a footprint, not a span). Solid objects do not interpenetrate: two
    of them share a few centimetres of box at most, from the boxes' errors (two partial boxes
    of one bed, each seen through one tile of its cover, shared 49 %)."""
    if a.label != b.label:
        return False
    fa, fb = _footprint_and_span(a), _footprint_and_span(b)
    if fa is None or fb is None:
        return False
    (pa, ta, ba), (pb, tb, bb) = fa, fb
    span = min(ba - ta, bb - tb)
    if span <= 0 or (min(ba, bb) - max(ta, tb)) < min_overlap * span:
        return False
    smaller = min(cv2.contourArea(pa), cv2.contourArea(pb))
    if smaller <= 0:
        return False
    inter, _ = cv2.intersectConvexConvex(pa, pb)
    return float(inter) >= min_overlap * smaller


def _preference(d: Detection) -> tuple[int, int, float]:
    return (d.source == "both", d.inliers, d.score)


def one_per_object(detections: Sequence[Detection]) -> list[Detection]:
    """The detections with each object once: of detections of one label whose boxes are one
    object (:func:`same_object`: a repeated texture, such as a tiled bed cover, matched twice
    on the same bed), the one fused with the geometry is kept, else the one with the most
    inliers, then the highest score. Order is kept; detections without a box are kept."""
    dets = list(detections)
    drop: set[int] = set()
    for i, a in enumerate(dets):
        for j in range(i + 1, len(dets)):
            if i in drop or j in drop or not same_object(a, dets[j]):
                continue
            drop.add(j if _preference(a) >= _preference(dets[j]) else i)
    return [d for k, d in enumerate(dets) if k not in drop]
