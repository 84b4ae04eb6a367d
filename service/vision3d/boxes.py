"""Boxes measured directly, not estimated from a cloud: a rectangle on the ground and a height."""

from __future__ import annotations

import numpy as np

from .footprint import make_footprint
from .geometry import BoxEstimate, _add_frames
from .transforms import DOWN_AXIS, GROUND_AXES, LevelFrame, kinect_sigma_z_m


def box_from_rectangle(
    centre_xz: np.ndarray,
    yaw_deg: float,
    length_m: float,
    width_m: float,
    y_top_m: float,
    y_bottom_m: float,
    *,
    level: LevelFrame | None = None,
    method: str = "structure",
) -> BoxEstimate:
    """A box from a measured ground rectangle and its vertical extent (the structure
    detectors measure a doorway, a desk or a bed directly, not from an object cloud).

    Args:
        centre_xz: (2,) rectangle centre, level-frame ground coordinates, metres.
        yaw_deg: heading of the `length_m` side (level x toward z), degrees.
        length_m: one side, metres.
        width_m: the other side, metres (the larger becomes the box's length).
        y_top_m: level-frame y of the top (y points down), metres.
        y_bottom_m: level-frame y of the bottom, metres.
        level: the level frame, to also report camera- and base-frame corners.
        method: recorded as the footprint's method.
    """
    fp = make_footprint(np.asarray(centre_xz, float), yaw_deg, length_m, width_m, method)
    corners = np.empty((8, 3))
    gx, gz = GROUND_AXES
    for rows, y in ((slice(0, 4), y_bottom_m), (slice(4, 8), y_top_m)):
        corners[rows, gx], corners[rows, gz], corners[rows, DOWN_AXIS] = (
            fp.corners_xz[:, 0],
            fp.corners_xz[:, 1],
            y,
        )
    dist = np.linalg.norm(corners, axis=1)
    ref = int(np.argmin(dist))
    est = BoxEstimate(
        size_lwh_m=np.array([fp.length_m, fp.width_m, y_bottom_m - y_top_m]),
        yaw_deg=fp.yaw_deg,
        center_level=corners.mean(axis=0),
        corners_level=corners,
        reference_corner=ref,
        distance_m=float(dist[ref]),
        uncertainty_m=float(kinect_sigma_z_m(float(dist[ref]))),
        footprint=fp,
        rect=fp,
        thesis=None,
        y_top_m=float(y_top_m),
        y_bottom_m=float(y_bottom_m),
    )
    if level is not None:
        _add_frames(est, level)
    return est
