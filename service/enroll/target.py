"""The object in the first frame: a box given by hand, or the depth cluster at the centre."""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np
from wheelchair_perception.schemas.frames import CameraIntrinsics, CameraMount

from ..vision3d.extraction import ExtractedObject, extract_object
from ..vision3d.extraction_config import ExtractionConfig
from .errors import EnrollError

logger = logging.getLogger(__name__)

#: Smallest box side, pixels: below it there is nothing to learn.
MIN_BOX_PX = 16
#: Fraction of valid depth pixels a frame needs.
MIN_DEPTH_FRACTION = 0.05
#: Central seed windows tried in turn, as fractions of the image size.
SEED_WINDOWS = (0.06, 0.12, 0.2, 0.3)
#: The object's lowest point must be this close to the floor to stand on it, metres.
FLOOR_TOLERANCE_M = 0.12


@dataclass
class Target:
    """The object in one frame.

    Attributes:
        corners_px: (4, 2) TL, TR, BR, BL of its box, pixels.
        mask: (H, W) bool, the object's pixels by depth.
        extracted: the depth cluster.
        how: "box" or "centre".
    """

    corners_px: np.ndarray
    mask: np.ndarray
    extracted: ExtractedObject
    how: str


def parse_box(text: str) -> tuple[float, float, float, float]:
    """``U1,V1,U2,V2`` → four floats (pixels), else EnrollError."""
    parts = text.split(",")
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        values = ()
    if len(values) != 4 or not all(np.isfinite(values)):
        raise EnrollError(f"--box {text!r}: expected four numbers U1,V1,U2,V2 (pixels)")
    u1, v1, u2, v2 = values
    return u1, v1, u2, v2


def box_corners(box: tuple[float, float, float, float], width: int, height: int) -> np.ndarray:
    """The box's corners TL, TR, BR, BL, checked against the image, else EnrollError."""
    u1, v1, u2, v2 = box
    u1, u2 = sorted((u1, u2))
    v1, v2 = sorted((v1, v2))
    if u1 < 0 or v1 < 0 or u2 > width or v2 > height:
        raise EnrollError(
            f"--box {u1:g},{v1:g},{u2:g},{v2:g} lies outside the {width}x{height} image"
        )
    if u2 - u1 < MIN_BOX_PX or v2 - v1 < MIN_BOX_PX:
        raise EnrollError(
            f"--box {u1:g},{v1:g},{u2:g},{v2:g} is smaller than {MIN_BOX_PX} px on a side"
        )
    return np.array([[u1, v1], [u2, v1], [u2, v2], [u1, v2]], np.float64)


def object_mask(ex: ExtractedObject, shape: tuple[int, int]) -> np.ndarray:
    """The pixels of an extracted cloud as a filled (H, W) bool mask."""
    mask = np.zeros(shape, np.uint8)
    uv = ex.pixels_uv
    if uv.shape[0]:
        mask[np.clip(uv[:, 1], 0, shape[0] - 1), np.clip(uv[:, 0], 0, shape[1] - 1)] = 1
    # Fill the extraction's sampling grid and small depth holes on the object.
    k = 2 * max(int(ex.step_px), 1) + 1
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))
    closed = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, kernel, iterations=2)
    return np.asarray(closed, bool)


def mask_box(mask: np.ndarray) -> np.ndarray:
    """The axis-aligned box around a mask, as corners TL, TR, BR, BL (pixels)."""
    vs, us = np.nonzero(mask)
    u1, u2, v1, v2 = float(us.min()), float(us.max()), float(vs.min()), float(vs.max())
    return np.array([[u1, v1], [u2, v1], [u2, v2], [u1, v2]], np.float64)


def check_depth(depth_m: np.ndarray, what: str) -> None:
    """EnrollError when a frame has (almost) no depth."""
    valid = np.isfinite(depth_m) & (depth_m > 0)
    if float(valid.mean()) < MIN_DEPTH_FRACTION:
        raise EnrollError(
            f"{what} has depth on {100 * float(valid.mean()):.1f} % of its pixels: enrolment "
            f"needs a depth camera (registered depth)"
        )


def _on_floor(ex: ExtractedObject) -> bool:
    if not ex.ok or ex.floor_y_m is None or ex.n_points == 0:
        return False
    lowest = float(np.max(ex.points_level[:, 1]))  # level +y points down
    return abs(lowest - ex.floor_y_m) <= FLOOR_TOLERANCE_M and ex.support_y_m is None


def _central_seeds(depth_m: np.ndarray, fraction: float) -> np.ndarray:
    h, w = depth_m.shape
    half_u, half_v = max(2.0, fraction * w / 2), max(2.0, fraction * h / 2)
    us = np.linspace(w / 2 - half_u, w / 2 + half_u, 9)
    vs = np.linspace(h / 2 - half_v, h / 2 + half_v, 9)
    grid = np.array([(u, v) for v in vs for u in us])
    d = depth_m[grid[:, 1].astype(int), grid[:, 0].astype(int)]
    return grid[np.isfinite(d) & (d > 0)]


def find_target(
    depth_m: np.ndarray,
    intrinsics: CameraIntrinsics,
    mount: CameraMount | None,
    box: tuple[float, float, float, float] | None,
    config: ExtractionConfig | None = None,
) -> Target:
    """The object to enrol in the first frame.

    With ``box``, the depth cluster inside it; without, the cluster standing on the floor
    nearest the image centre: the 3D module's extraction on a central region, seeded by pixels
    in a small central window, the window grown until a cluster on the floor is found.

    Args:
        depth_m: (H, W) depth, metres, NaN = no reading.
        intrinsics: the frame's intrinsics.
        mount: camera mount (levels the frame; None: a floor fit).
        box: (u1, v1, u2, v2) pixels, or None.
        config: extraction parameters.

    Raises:
        EnrollError: no depth, a box outside the image, or no object found.
    """
    cfg = config or ExtractionConfig()
    w, h = intrinsics.width, intrinsics.height
    check_depth(depth_m, "the first frame")
    if box is not None:
        corners = box_corners(box, w, h)
        ex = extract_object(depth_m, intrinsics, corners, mount=mount, config=cfg)
        if not ex.ok:
            raise EnrollError(
                f"no object in --box on the first frame's depth ({ex.reason}: {ex.detail})"
            )
        return Target(corners, object_mask(ex, (h, w)), ex, "box")
    u1, u2, v1, v2 = 0.1 * w, 0.9 * w, 0.05 * h, h - 1.0
    region = np.array([[u1, v1], [u2, v1], [u2, v2], [u1, v2]])
    last = "no depth at the image centre"
    for fraction in SEED_WINDOWS:
        seeds = _central_seeds(depth_m, fraction)
        if seeds.shape[0] < 3:
            continue
        ex = extract_object(depth_m, intrinsics, region, mount=mount, config=cfg, seeds_px=seeds)
        if not ex.ok:
            last = f"{ex.reason}: {ex.detail}"
            continue
        if not _on_floor(ex):
            last = "the cluster at the centre does not stand on the floor"
            continue
        mask = object_mask(ex, (h, w))
        logger.info("event=target_found how=centre window=%.2f points=%d", fraction, ex.n_points)
        return Target(mask_box(mask), mask, ex, "centre")
    raise EnrollError(
        f"no object standing on the floor at the image centre ({last}); point the camera at "
        f"it or give --box U1,V1,U2,V2"
    )
