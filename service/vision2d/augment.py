"""Synthetic training views: plane-to-plane homographies of pitch and yaw, light and blur."""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from .geometry import rect_corners

logger = logging.getLogger(__name__)


def rotation_matrix(pitch_deg: float, yaw_deg: float, roll_deg: float = 0.0) -> np.ndarray:
    """Rotation ``R = R_y(yaw) · R_x(pitch) · R_z(roll)`` in the camera optical frame.

    Pitch turns the card about its horizontal axis (camera x, right), yaw about its vertical
    axis (camera y, down), roll about the optical axis (z, forward).

    Returns:
        (3, 3) float64.
    """
    p, y, r = np.radians([pitch_deg, yaw_deg, roll_deg])
    rx = np.array([[1, 0, 0], [0, np.cos(p), -np.sin(p)], [0, np.sin(p), np.cos(p)]])
    ry = np.array([[np.cos(y), 0, np.sin(y)], [0, 1, 0], [-np.sin(y), 0, np.cos(y)]])
    rz = np.array([[np.cos(r), -np.sin(r), 0], [np.sin(r), np.cos(r), 0], [0, 0, 1]])
    return np.asarray(ry @ rx @ rz)


def plane_rotation_homography(
    pitch_deg: float,
    yaw_deg: float,
    center_px: tuple[float, float],
    focal_px: float,
    roll_deg: float = 0.0,
) -> np.ndarray:
    """Exact homography of a planar card turned about its own centre, seen by a pinhole camera.

    The card's frontal photo is the image of the plane ``Z = f`` through the pinhole camera
    ``K = [[f, 0, cx], [0, f, cy], [0, 0, 1]]`` with the card centre on the optical axis, so a
    photo pixel ``(u, v)`` is the plane point ``X = u − cx, Y = v − cy`` (one unit per pixel) in
    card coordinates. Turning the card by ``R`` about its centre maps it to ``R·[X, Y, 0] + t``
    with ``t = (0, 0, f)``, and projecting gives::

        H = K · [r1  r2  t] · A,   A = [[1, 0, −cx], [0, 1, −cy], [0, 0, 1]]

    (r1, r2 the first two columns of R). ``H`` maps photo pixels to pixels of the rotated view
    (same camera); at zero angles it is the identity.

    Args:
        pitch_deg: rotation about the card's horizontal axis, degrees (positive: top away).
        yaw_deg: rotation about the card's vertical axis, degrees.
        center_px: (cx, cy) the card centre in the photo, pixels.
        focal_px: focal length f, pixels (smaller: stronger perspective).
        roll_deg: in-plane rotation, degrees.

    Returns:
        (3, 3) float64 homography, normalised to ``H[2, 2] = 1``.
    """
    cx, cy = center_px
    f = float(focal_px)
    K = np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])
    A = np.array([[1.0, 0.0, -cx], [0.0, 1.0, -cy], [0.0, 0.0, 1.0]])
    R = rotation_matrix(pitch_deg, yaw_deg, roll_deg)
    M = np.column_stack([R[:, 0], R[:, 1], np.array([0.0, 0.0, f])])
    H = K @ M @ A
    return np.asarray(H / H[2, 2])


def default_focal_px(width: int, height: int) -> float:
    """Focal length used for synthetic rotations: 1.5 × the card's longer side, pixels.

    A Kinect (f ≈ 525 px at 640 × 480) seeing a card 350 px wide has f ≈ 1.5 × width.
    """
    return 1.5 * float(max(width, height))


def apply_illumination(image: np.ndarray, beta: float) -> np.ndarray:
    """Brighten (β > 0) or darken (β < 0) by a gamma curve on the colour map (thesis §6.3).

    Like MATLAB's ``brighten(beta)``: ``out = in^γ`` on intensities in [0, 1] with
    ``γ = 1 − β`` for β > 0 and ``γ = 1 / (1 + β)`` for β ≤ 0. Both directions reduce contrast;
    β is clipped to ±0.98 (±1 maps everything to white / black).

    Args:
        image: uint8 image, any channel count.
        beta: in [−1, 1].

    Returns:
        uint8 image of the same shape.
    """
    b = float(np.clip(beta, -0.98, 0.98))
    gamma = 1.0 - b if b > 0 else 1.0 / (1.0 + b)
    lut = np.clip(255.0 * (np.arange(256) / 255.0) ** gamma + 0.5, 0, 255).astype(np.uint8)
    return np.asarray(cv2.LUT(image, lut))


def apply_blur(image: np.ndarray, sigma_px: float) -> np.ndarray:
    """Gaussian blur of standard deviation ``sigma_px`` (0: unchanged copy)."""
    if sigma_px <= 0:
        return image.copy()
    return np.asarray(cv2.GaussianBlur(image, (0, 0), sigmaX=float(sigma_px)))


def warp_with_corners(
    image: np.ndarray,
    H: np.ndarray,
    corners_px: np.ndarray,
    *,
    margin_px: int = 8,
    border_value: int = 0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Warp an image by a homography onto a canvas just large enough for the object.

    Args:
        image: source image (H, W[, C]).
        H: (3, 3) homography in source pixels.
        corners_px: (4, 2) object corners in the source.
        margin_px: free border around the warped object.
        border_value: fill value outside the source.

    Returns:
        (warped image, (4, 2) float32 corners in it, (3, 3) full homography source → canvas).
    """
    warped = cv2.perspectiveTransform(corners_px.reshape(-1, 1, 2).astype(np.float64), H)
    warped = warped.reshape(4, 2)
    lo = np.floor(warped.min(axis=0)) - margin_px
    hi = np.ceil(warped.max(axis=0)) + margin_px
    T = np.array([[1.0, 0.0, -lo[0]], [0.0, 1.0, -lo[1]], [0.0, 0.0, 1.0]])
    Ht = T @ H
    size = (int(hi[0] - lo[0]) + 1, int(hi[1] - lo[1]) + 1)
    out = cv2.warpPerspective(
        image,
        Ht,
        size,
        flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=(border_value,) * 4,
    )
    return out, (warped - lo).astype(np.float32), Ht


@dataclass(frozen=True)
class SyntheticView:
    """One synthesised training view and where the object's corners went.

    Attributes:
        image: the view image.
        corners_px: (4, 2) float32 object corners TL, TR, BR, BL in ``image``.
        pitch_deg: card pitch of this view.
        yaw_deg: card yaw of this view.
        beta: illumination parameter (0: unchanged).
        sigma_px: blur standard deviation (0: sharp).
        to_source: (3, 3) homography from this view's pixels back to the photo's pixels.
    """

    image: np.ndarray
    corners_px: np.ndarray
    pitch_deg: float = 0.0
    yaw_deg: float = 0.0
    beta: float = 0.0
    sigma_px: float = 0.0
    to_source: np.ndarray = field(default_factory=lambda: np.eye(3))

    @property
    def name(self) -> str:
        """Short tag, e.g. ``p+15_y+0_b+0.0_s0.0``."""
        return f"p{self.pitch_deg:+.0f}_y{self.yaw_deg:+.0f}_b{self.beta:+.1f}_s{self.sigma_px:.1f}"


def view_angles(
    step_deg: float = 15.0, max_deg: float = 45.0, *, grid: bool = False
) -> list[tuple[float, float]]:
    """(pitch, yaw) pairs of a multi-view model.

    Args:
        step_deg: angular step (thesis: 15°).
        max_deg: largest |angle| sampled.
        grid: all pitch × yaw combinations; otherwise the two axes only (pitch with yaw 0 and
            yaw with pitch 0), i.e. ``4·max/step + 1`` views.

    Returns:
        Pairs, frontal first.
    """
    n = int(np.floor(max_deg / step_deg + 1e-9))
    steps = [step_deg * i for i in range(-n, n + 1)]
    pairs: list[tuple[float, float]] = [(0.0, 0.0)]
    for a in steps:
        for b in steps if grid else [0.0]:
            for pair in ((a, b),) if grid else ((a, 0.0), (0.0, a)):
                if pair != (0.0, 0.0) and pair not in pairs:
                    pairs.append(pair)
    return pairs


def count_views(
    *,
    step_deg: float = 15.0,
    max_deg: float = 45.0,
    grid: bool = False,
    betas: Sequence[float] = (-0.5, 0.5),
    sigmas_px: Sequence[float] = (2.0, 4.0),
) -> int:
    """How many views :func:`synthesize_views` makes with these options (frontal included)."""
    return len(view_angles(step_deg, max_deg, grid=grid)) + len(betas) + len(sigmas_px)


def synthesize_views(
    image: np.ndarray,
    corners_px: np.ndarray | None = None,
    *,
    step_deg: float = 15.0,
    max_deg: float = 45.0,
    grid: bool = False,
    betas: Sequence[float] = (-0.5, 0.5),
    sigmas_px: Sequence[float] = (2.0, 4.0),
    focal_px: float | None = None,
) -> list[SyntheticView]:
    """Multi-view database of one photo of a planar object (thesis §6.3, 15° model).

    Views: the frontal photo, then every (pitch, yaw) of :func:`view_angles` rendered with the
    exact plane homography :func:`plane_rotation_homography` about the object's centre, then
    illumination (``betas``) and blur (``sigmas_px``) variants of the frontal view.

    Args:
        image: the photo (H, W[, C]).
        corners_px: (4, 2) object corners in the photo (default: the whole image). A non-
            rectangular quadrilateral is rotated about its centroid as if it were frontal.
        step_deg: angular step of the views.
        max_deg: largest |pitch| / |yaw|.
        grid: also the pitch × yaw combinations.
        betas: illumination variants of the frontal view.
        sigmas_px: blur variants of the frontal view.
        focal_px: camera focal length (default :func:`default_focal_px`).

    Returns:
        The views, frontal first, each with its transformed corners.
    """
    h, w = image.shape[:2]
    corners = rect_corners(w, h) if corners_px is None else np.asarray(corners_px, np.float32)
    center = (float(corners[:, 0].mean()), float(corners[:, 1].mean()))
    side = float(np.max(corners.max(axis=0) - corners.min(axis=0)))
    f = focal_px if focal_px is not None else default_focal_px(int(side), int(side))
    views = [SyntheticView(image=image.copy(), corners_px=corners.copy())]
    for pitch, yaw in view_angles(step_deg, max_deg, grid=grid)[1:]:
        H = plane_rotation_homography(pitch, yaw, center, f)
        warped, c, Ht = warp_with_corners(image, H, corners)
        back = np.linalg.inv(Ht)
        views.append(
            SyntheticView(warped, c, pitch_deg=pitch, yaw_deg=yaw, to_source=back / back[2, 2])
        )
    for beta in betas:
        views.append(
            SyntheticView(apply_illumination(image, beta), corners.copy(), beta=float(beta))
        )
    for sigma in sigmas_px:
        views.append(SyntheticView(apply_blur(image, sigma), corners.copy(), sigma_px=float(sigma)))
    logger.debug(
        "event=views_synthesized n=%d step_deg=%s max_deg=%s", len(views), step_deg, max_deg
    )
    return views
