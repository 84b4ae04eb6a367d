"""Accuracy of a stream of DetectionSets against a synthetic recording's ground truth.

Used by ``perception bench pipeline`` to check that the fast (tracked) service loses nothing
against the slow mode (full recognition of every frame): both are scored frame by frame on the
same recording with the same rules.

Rules. A ground-truth object is *in view* when every box corner is in front of the camera, at
least half of its pixels are visible and it is within ``MAX_RANGE_M``. A detection *matches* an
in-view object of its label when its quadrilateral's centre falls inside the object's image
box (clipped to the image); each object and each detection match at most once. Precision =
matched / detections (every detection: one of a class that is not in the scene is false),
recall = matched / in-view objects. On
matched detections with a 3D box: centre error (3D distance, metres), size error (mean of the
|length|, |width|, |height| errors), yaw error (modulo the box's symmetry) and distance error.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
from wheelchair_perception.schemas.detections import DetectionSet

from .vision3d import yaw_error_deg

MAX_RANGE_M = 4.5
MIN_VISIBLE = 0.5


def load_truth(recording: Path) -> tuple[list[list[dict[str, Any]]], tuple[int, int]]:
    """Per frame (in recording order) the ground-truth objects, and the image (width, height)."""
    path = Path(recording) / "groundtruth.json"
    try:
        doc = json.loads(path.read_text())
        intr = json.loads((Path(recording) / "intrinsics.json").read_text())
    except (OSError, ValueError) as exc:
        raise ValueError(
            f"{recording}: no usable ground truth ({exc}); record it with "
            "`perception capture synthetic --record`"
        ) from exc
    return [f["objects"] for f in doc["frames"]], (int(intr["width"]), int(intr["height"]))


def in_view(obj: Mapping[str, Any]) -> bool:
    """The object is in front of the camera, mostly visible, and in depth range."""
    return (
        bool(obj.get("in_front", True))
        and float(obj.get("visible_fraction", 0.0)) >= MIN_VISIBLE
        and float(obj.get("distance_m", np.inf)) <= MAX_RANGE_M
    )


def _clipped_box(corners: Any, size: tuple[int, int]) -> tuple[float, float, float, float]:
    c = np.asarray(corners, np.float64).reshape(-1, 2)
    w, h = size
    return (
        max(0.0, c[:, 0].min()),
        max(0.0, c[:, 1].min()),
        min(w - 1.0, c[:, 0].max()),
        min(h - 1.0, c[:, 1].max()),
    )


def score_frame(
    ds: DetectionSet, truth: list[dict[str, Any]], size: tuple[int, int]
) -> tuple[int, int, int, list[tuple[int, dict[str, float]]]]:
    """(detections, in-view objects, matches, per match (object id, its 3D errors))."""
    gts = [o for o in truth if in_view(o)]
    dets = list(ds.detections)
    used: set[int] = set()
    errors: list[tuple[int, dict[str, float]]] = []
    matched = 0
    for d in sorted(dets, key=lambda d: -d.score):
        u, v = np.asarray(d.corners_px, np.float64).mean(axis=0)
        for i, g in enumerate(gts):
            if i in used or g["label"] != d.label:
                continue
            x0, y0, x1, y1 = _clipped_box(g["corners_px"], size)
            if x0 <= u <= x1 and y0 <= v <= y1:
                used.add(i)
                matched += 1
                if d.center_m is not None and d.size_m is not None:
                    gt_size = np.asarray(g["size_lwh"], np.float64)
                    est = np.asarray(d.size_m, np.float64)
                    err = {
                        "center_m": float(
                            np.linalg.norm(np.asarray(d.center_m) - np.asarray(g["center_cam"]))
                        ),
                        "size_m": float(np.mean(np.abs(est - gt_size))),
                    }
                    if d.yaw_deg is not None:
                        err["yaw_deg"] = yaw_error_deg(
                            d.yaw_deg, float(g["yaw_deg"]), (gt_size[0], gt_size[1])
                        )
                    if d.distance_m is not None:
                        err["distance_m"] = abs(d.distance_m - float(g["distance_m"]))
                    errors.append((int(g.get("instance_id", i)), err))
                break
    return len(dets), len(gts), matched, errors


def score_stream(
    sets: Iterable[DetectionSet], truth: list[list[dict[str, Any]]], size: tuple[int, int]
) -> dict[str, Any]:
    """Precision, recall and 3D errors over a stream (frame ``seq`` ↦ truth[seq % len])."""
    n_det = n_gt = n_match = frames = 0
    errs: dict[str, list[float]] = {}
    per_match: dict[str, dict[str, float]] = {}
    for ds in sets:
        d, g, m, e = score_frame(ds, truth[ds.seq % len(truth)], size)
        n_det, n_gt, n_match, frames = n_det + d, n_gt + g, n_match + m, frames + 1
        for obj, row in e:
            per_match[f"{ds.seq % len(truth)}/{obj}"] = row
            for k, v in row.items():
                errs.setdefault(k, []).append(v)
    out: dict[str, Any] = {
        "frames": frames,
        "detections": n_det,
        "in_view": n_gt,
        "matched": n_match,
        "precision": n_match / n_det if n_det else None,
        "recall": n_match / n_gt if n_gt else None,
        "with_box": len(errs.get("center_m", [])),
    }
    for k, values in errs.items():
        out[k] = {"mean": float(np.mean(values)), "median": float(np.median(values))}
    out["_per_match"] = per_match  # frame/object → errors, for the paired comparison
    return out


def compare(slow: Mapping[str, Any], fast: Mapping[str, Any]) -> dict[str, Any]:
    """Fast minus slow: points of precision/recall, millimetres of the mean 3D errors.

    The 3D errors are compared twice: over each mode's own matches (``center_mm`` …), and over
    the objects both modes matched in the same frames (``paired_center_mm`` …, with the count
    ``paired``): a mode that finds more objects also finds harder ones, which moves its mean.
    """
    out: dict[str, Any] = {}
    a, b = slow.get("_per_match", {}), fast.get("_per_match", {})
    common = sorted(set(a) & set(b))
    out["paired"] = len(common)
    for k in ("center_m", "size_m", "distance_m"):
        pairs = [(a[c][k], b[c][k]) for c in common if k in a[c] and k in b[c]]
        if pairs:
            d = np.mean([y - x for x, y in pairs])
            out[f"paired_{k.removesuffix('_m')}_mm"] = 1000.0 * float(d)
    for k in ("precision", "recall"):
        if slow.get(k) is not None and fast.get(k) is not None:
            out[f"{k}_points"] = 100.0 * (fast[k] - slow[k])
    for k in ("center_m", "size_m", "distance_m"):
        if k in slow and k in fast:
            out[f"{k.removesuffix('_m')}_mm"] = 1000.0 * (fast[k]["mean"] - slow[k]["mean"])
    if "yaw_deg" in slow and "yaw_deg" in fast:
        out["yaw_deg"] = fast["yaw_deg"]["mean"] - slow["yaw_deg"]["mean"]
    return out


def inside_fraction(obj: Mapping[str, Any], size: tuple[int, int]) -> float:
    """The fraction of the object's image rectangle (``corners_px``, unclipped) that lies
    inside the image (1.0 when the truth has no corners)."""
    c = obj.get("corners_px")
    if c is None:
        return 1.0
    c = np.asarray(c, np.float64).reshape(-1, 2)
    full = float(np.ptp(c[:, 0]) * np.ptp(c[:, 1]))
    u0, v0, u1, v1 = _clipped_box(c, size)
    return max(0.0, u1 - u0) * max(0.0, v1 - v0) / full if full > 0 else 0.0


def first_detection_delays(
    sets: Iterable[DetectionSet],
    truth: list[list[dict[str, Any]]],
    rate_hz: float,
    *,
    size: tuple[int, int] | None = None,
    max_wait_s: float = 5.0,
) -> dict[str, Any]:
    """Time to first detection: for every object entering the view (in view in frame s, not in
    frame s - 1), the delay from frame s's capture to the publication of the first DetectionSet
    (of frame s or later) that holds a detection of its label.

    Args:
        sets: the DetectionSets received, any order (``published_ns`` set by the service).
        truth: the recording's ground truth per frame (frame ``seq`` ↦ truth[seq % len]).
        rate_hz: the input rate (to date frames whose set was not received).
        size: the image (width, height): with it an object is in view only once at least
            MIN_VISIBLE of its image rectangle is inside the image (an object turning into view
            is not recognizable from its first column of pixels); without it, `in_view`.
        max_wait_s: an entry not detected within this is counted as missed.

    Returns:
        {"entries", "detected", "missed", "p50_ms", "p95_ms", "max_ms", "delays_ms",
        "by_label": {label: {"entries", "detected"}}}.
    """
    by_seq = {ds.seq: ds for ds in sets}
    if not by_seq or rate_hz <= 0:
        return {"entries": 0, "detected": 0, "missed": 0, "p50_ms": None, "p95_ms": None}
    seqs = sorted(by_seq)
    known = np.asarray(seqs)
    stamps = np.asarray([by_seq[s].stamp_ns for s in seqs], np.float64)
    period_ns = 1e9 / rate_hz

    def stamp_of(seq: int) -> float:  # the nearest received frame's stamp, moved by the period
        i = int(np.argmin(np.abs(known - seq)))
        return float(stamps[i] + (seq - known[i]) * period_ns)

    def seen(seq: int) -> dict[str, set[int]]:
        out: dict[str, set[int]] = {}
        for i, o in enumerate(truth[seq % len(truth)]):
            if in_view(o) and (size is None or inside_fraction(o, size) >= MIN_VISIBLE):
                out.setdefault(str(o["label"]), set()).add(int(o.get("instance_id", i)))
        return out

    delays: list[float] = []
    missed = 0
    by_label: dict[str, dict[str, int]] = {}
    for s in range(seqs[0] + 1, seqs[-1] + 1):
        before, now = seen(s - 1), seen(s)
        for label, ids in now.items():
            for _ in ids - before.get(label, set()):
                tally = by_label.setdefault(label, {"entries": 0, "detected": 0})
                tally["entries"] += 1
                t0 = stamp_of(s)
                first = next(
                    (
                        by_seq[k]
                        for k in seqs
                        if k >= s
                        and by_seq[k].published_ns
                        and any(d.label == label for d in by_seq[k].detections)
                    ),
                    None,
                )
                if first is None or (first.published_ns - t0) / 1e9 > max_wait_s:
                    missed += 1
                else:
                    delays.append((first.published_ns - t0) / 1e6)
                    tally["detected"] += 1
    arr = np.asarray(delays or [np.nan])
    return {
        "entries": len(delays) + missed,
        "detected": len(delays),
        "missed": missed,
        "p50_ms": float(np.nanpercentile(arr, 50)) if delays else None,
        "p95_ms": float(np.nanpercentile(arr, 95)) if delays else None,
        "max_ms": float(np.nanmax(arr)) if delays else None,
        "delays_ms": [round(x, 1) for x in delays],
        "by_label": by_label,
    }
