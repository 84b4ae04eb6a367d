"""The quadrilateral region of an organized depth image, its depth filters, stage timing."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import NamedTuple

import cv2
import numpy as np
from wheelchair_perception.schemas.frames import CameraIntrinsics

from .errors import BadInputError
from .extraction_config import ExtractionConfig
from .transforms import LevelFrame


class _Timer:
    """Accumulates stage durations in milliseconds."""

    def __init__(self, out: dict[str, float]) -> None:
        self.out = out
        self.t = time.perf_counter()

    def lap(self, stage: str) -> None:
        now = time.perf_counter()
        self.out[stage] = self.out.get(stage, 0.0) + (now - self.t) * 1e3
        self.t = now


class Job(NamedTuple):
    """One extraction's inputs, as a backend takes them."""

    depth: np.ndarray
    intrinsics: CameraIntrinsics
    roi: QuadRoi
    level: LevelFrame
    cfg: ExtractionConfig
    timer: _Timer
    seeds_px: np.ndarray | None = None  # (N, 2) pixels on the object, or None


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
