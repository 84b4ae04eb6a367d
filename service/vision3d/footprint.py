"""A box's footprint on the ground: the rectangle, and its completion where the camera could
not see (the far side of a face seen at a grazing angle, the depth of a box seen from one face)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .transforms import wrap_yaw_deg


@dataclass
class Footprint:
    """A rectangle on the ground (level x, z), its size and heading.

    Attributes:
        corners_xz: (4, 2) corners counter-clockwise seen from above, metres.
        centre_xz: (2,) centre, metres.
        length_m: the longer side, metres.
        width_m: the shorter side, metres.
        yaw_deg: heading of the length axis from level +x toward +z, (-90, 90].
        method: "rect" or "thesis".
        visible_xz: (3, 2) the thesis's visible corners A (min x), B (min z), C (max x), or None.
        hidden_xz: (2,) the hidden corner by Cramer's rule, or None (degenerate L).
    """

    corners_xz: np.ndarray
    centre_xz: np.ndarray
    length_m: float
    width_m: float
    yaw_deg: float
    method: str
    visible_xz: np.ndarray | None = None
    hidden_xz: np.ndarray | None = None


def rect_from_axes(centre: np.ndarray, yaw_deg: float, length: float, width: float) -> np.ndarray:
    """(4, 2) corners counter-clockwise from above: −L−W, +L−W, +L+W, −L+W."""
    t = math.radians(yaw_deg)
    e_len = np.array([math.cos(t), math.sin(t)])
    e_wid = np.array([-math.sin(t), math.cos(t)])  # +90° counter-clockwise
    hl, hw = length / 2, width / 2
    return np.array(
        [
            centre - hl * e_len - hw * e_wid,
            centre + hl * e_len - hw * e_wid,
            centre + hl * e_len + hw * e_wid,
            centre - hl * e_len + hw * e_wid,
        ]
    )


def make_footprint(
    centre: np.ndarray,
    dir_a_deg: float,
    size_a: float,
    size_b: float,
    method: str,
    **extra: np.ndarray | None,
) -> Footprint:
    """Footprint from a centre, the heading of side a and the two side lengths."""
    if size_a >= size_b:
        yaw, length, width = wrap_yaw_deg(dir_a_deg), size_a, size_b
    else:
        yaw, length, width = wrap_yaw_deg(dir_a_deg + 90.0), size_b, size_a
    corners = rect_from_axes(centre, yaw, length, width)
    return Footprint(
        corners, np.asarray(centre, float), float(length), float(width), yaw, method, **extra
    )


def extend_unseen(fp: Footprint, width_m: float, why: str = "prior") -> Footprint:
    """Grow a footprint to `width_m`, away from the camera (at the level origin); its method
    gains ``+why``."""
    t = math.radians(fp.yaw_deg)
    e_wid = np.array([-math.sin(t), math.cos(t)])
    away = e_wid if float(fp.centre_xz @ e_wid) >= 0 else -e_wid
    centre = fp.centre_xz + 0.5 * (width_m - fp.width_m) * away
    return make_footprint(centre, fp.yaw_deg, fp.length_m, width_m, f"{fp.method}+{why}")


def complete_from_known(
    fp: Footprint, known_size_m: tuple[float, float, float], thin_width_m: float
) -> Footprint:
    """A footprint completed to the instance's known width, away from the camera.

    What the camera sees of a box is a lower bound on its width: the far side of a face seen
    at a grazing angle is lost at the silhouette's edge (a pixel there spans centimetres of the
    face), and a box seen from one face shows no width at all. The visible length says which
    of the known sides is in view: a one-face footprint whose length is nearer the known width
    than the known length is the object seen from its side, so its depth is the known length.
    A footprint as wide as the known width or wider is kept as measured.
    """
    k_len, k_wid = max(known_size_m[0], known_size_m[1]), min(known_size_m[0], known_size_m[1])
    target = k_wid
    if fp.width_m < thin_width_m and abs(fp.length_m - k_wid) < abs(fp.length_m - k_len):
        target = k_len
    if fp.width_m >= target:
        return fp
    return extend_unseen(fp, target, "known")
