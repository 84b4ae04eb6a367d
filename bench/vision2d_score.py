"""``perception bench 2d``: scoring detections against the ground truth."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from wheelchair_perception.service.vision2d.datasets import (
    Scene,
)
from wheelchair_perception.service.vision2d.detector import Detection2D
from wheelchair_perception.service.vision2d.geometry import corner_error_fraction

#: A detection is correct when its label is right and its mean corner error is at most this
#: fraction of the ground-truth diagonal.
CORNER_TOLERANCE = 0.05


def score_frame(dets: Sequence[Detection2D], scene: Scene) -> tuple[int, int, float | None]:
    """(correct detections (0 or 1), detections, corner error of the correct one).

    A detection is correct when its label is the scene's and its mean corner error is at most
    ``CORNER_TOLERANCE`` of the ground-truth diagonal; a second detection of the same object is a
    false one.
    """
    if scene.label is None or scene.corners_px is None:
        return 0, len(dets), None
    best: float | None = None
    for d in dets:
        if d.label == scene.label:
            err = corner_error_fraction(d.corners_px, scene.corners_px)
            if err <= CORNER_TOLERANCE and (best is None or err < best):
                best = err
    return (1 if best is not None else 0), len(dets), best


@dataclass
class Tally:
    """P/R accumulator: recall = correct / objects, precision = correct / detections."""

    objects: int = 0
    correct: int = 0
    detections: int = 0
    corner_errors: list[float] = field(default_factory=list)

    def add(self, dets: Sequence[Detection2D], scene: Scene) -> None:
        c, n, err = score_frame(dets, scene)
        self.objects += scene.label is not None
        self.correct += c
        self.detections += n
        if err is not None:
            self.corner_errors.append(err)

    @property
    def recall(self) -> float | None:
        return self.correct / self.objects if self.objects else None

    @property
    def precision(self) -> float | None:
        return self.correct / self.detections if self.detections else None

    def as_dict(self) -> dict[str, Any]:
        return {
            "objects": self.objects,
            "correct": self.correct,
            "detections": self.detections,
            "precision": self.precision,
            "recall": self.recall,
        }


def _pct(values: Sequence[float]) -> dict[str, Any]:
    if not values:
        return {"n": 0, "mean_pct": None, "median_pct": None, "p95_pct": None, "max_pct": None}
    a = 100.0 * np.asarray(values)
    return {
        "n": int(a.size),
        "mean_pct": float(a.mean()),
        "median_pct": float(np.median(a)),
        "p95_pct": float(np.percentile(a, 95)),
        "max_pct": float(a.max()),
    }
