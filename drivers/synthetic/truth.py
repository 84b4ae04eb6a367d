"""What a render returns: per-object ground truth and the result images; chair poses."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from wheelchair_perception.schemas.chair import ChairConfig
from wheelchair_perception.schemas.frames import CameraIntrinsics, CameraMount, RgbdFrame

from .mesh import pose_matrix

ChairPose = tuple[float, float, float]
"""Chair (base) pose on the floor: (x_m, y_m, yaw_rad) in the world frame."""


def wrap_axis_deg(angle_deg: float) -> float:
    """Wrap the heading of an (undirected) axis to (-90, 90] degrees."""
    return float(90.0 - ((90.0 - angle_deg) % 180.0))


def chair_to_world(chair_pose: ChairPose) -> np.ndarray:
    """4x4 transform taking base-frame points to the world for a chair pose (x, y, yaw)."""
    x, y, yaw = chair_pose
    return pose_matrix(float(x), float(y), float(yaw))


def chair_pose_of(world_from_base: np.ndarray) -> ChairPose:
    """The chair pose (x, y, yaw) of a base-to-world transform (yaw of the base's +x axis)."""
    fwd = world_from_base[:3, 0]
    return (
        float(world_from_base[0, 3]),
        float(world_from_base[1, 3]),
        math.atan2(float(fwd[1]), float(fwd[0])),
    )


def _axis_yaw_deg(reference_xy: np.ndarray, heading_rad: float) -> float:
    """Heading of an axis relative to a horizontal reference direction, CCW about up, wrapped."""
    ref = math.atan2(float(reference_xy[1]), float(reference_xy[0]))
    return wrap_axis_deg(math.degrees(heading_rad - ref))


@dataclass
class GroundTruthObject:
    """Ground truth of one object in one rendered frame.

    Attributes:
        label: class name.
        instance_id: value of this object's pixels in `RenderResult.instance_ids`.
        center_cam: (3,) box centre, camera optical frame, metres.
        size_lwh: (length, width, height), metres, length >= width.
        yaw_deg: heading of the box's length axis relative to the camera's horizontal right
            axis, CCW seen from above, wrapped to (-90, 90]; 0 = parallel to the image rows.
        corners_cam: (8, 3) box corners, camera frame, metres: bottom 4 CCW seen from above
            (starting at the object's front-left), then the top 4 in the same order.
        center_base: (3,) box centre in the chair's base frame, metres.
        yaw_from_base_right_deg: the same yaw measured in the chair's base frame from the
            chair's right (base -y), CCW seen from above, wrapped to (-90, 90]: equals yaw_deg
            without camera roll. Not the wire's ``Detection.base_yaw_deg``, which is measured
            from base +x (ahead): that one is this one minus 90°, wrapped.
        corners_px: (4, 2) TL, TR, BR, BL of the axis-aligned rectangle around
            projected_corners_px, pixels (not clipped to the image).
        projected_corners_px: (8, 2) corners_cam projected through K, pixels.
        visible_fraction: pixels where the object is the first hit / pixels it covers when
            rendered alone (both counted inside the image).
        distance_m: camera optical centre to the nearest box corner, metres.
        affordance: class ground truth (door: opening_width_m …; desk: knee_height_m,
            knee_width_m …; bed: free_side, free_space_m …).
        visible_px: pixels where the object is the first hit.
        alone_px: pixels the object covers when rendered alone.
        in_front: every box corner is in front of the camera (z > 0); when False the
            projected corners are not meaningful.
        truncated: some box corner projects outside the image (or lies behind the camera).
    """

    label: str
    instance_id: int
    center_cam: np.ndarray
    size_lwh: tuple[float, float, float]
    yaw_deg: float
    corners_cam: np.ndarray
    center_base: np.ndarray
    yaw_from_base_right_deg: float
    corners_px: np.ndarray
    projected_corners_px: np.ndarray
    visible_fraction: float
    distance_m: float
    affordance: dict[str, Any] = field(default_factory=dict)
    visible_px: int = 0
    alone_px: int = 0
    in_front: bool = True
    truncated: bool = False

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (arrays as nested lists)."""
        out: dict[str, Any] = {}
        for k, v in self.__dict__.items():
            if isinstance(v, np.ndarray):
                out[k] = v.tolist()
            elif isinstance(v, tuple):
                out[k] = [float(x) for x in v]
            elif isinstance(v, dict):
                out[k] = dict(v)
            else:
                out[k] = v
        return out

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> GroundTruthObject:
        """Inverse of to_dict."""
        arrays = ("center_cam", "corners_cam", "center_base", "corners_px", "projected_corners_px")
        kw = dict(d)
        for k in arrays:
            kw[k] = np.asarray(kw[k], dtype=np.float64)
        kw["size_lwh"] = tuple(float(x) for x in kw["size_lwh"])
        return cls(**kw)


@dataclass
class RenderResult:
    """One rendered RGB-D frame with its ground truth.

    Attributes:
        color: (H, W, 3) uint8 BGR.
        depth: (H, W) uint16 depth in 1/depth_scale m (millimetres), with sensor noise; 0 = no
            reading.
        depth_clean_m: (H, W) float32 exact depth along the optical axis, metres; NaN = no hit.
        instance_ids: (H, W) int32 id of the first-hit object per pixel; 0 = room / nothing.
        objects: ground truth of the objects (at least partly) in view.
        chair_pose: (x_m, y_m, yaw_rad) the frame was rendered from.
        intrinsics: camera intrinsics.
        mount: camera mount (camera-to-base transform).
        world_from_camera: 4x4 camera-to-world transform.
    """

    color: np.ndarray
    depth: np.ndarray
    depth_clean_m: np.ndarray
    instance_ids: np.ndarray
    objects: list[GroundTruthObject]
    chair_pose: ChairPose
    intrinsics: CameraIntrinsics
    mount: CameraMount
    world_from_camera: np.ndarray

    def frame(self, seq: int, stamp_ns: int, robot: str = "jiaolong") -> RgbdFrame:
        """This render as a wire RgbdFrame (mount included)."""
        return RgbdFrame.from_arrays(
            self.color,
            self.depth,
            self.intrinsics,
            seq=seq,
            stamp_ns=stamp_ns,
            robot=robot,
            mount=self.mount,
        )

    def object(self, label: str) -> GroundTruthObject | None:
        """The first ground-truth object with that label, or None."""
        return next((o for o in self.objects if o.label == label), None)


# --------------------------------------------------------------------------------------------
# Bed free width, by the "floor seen free" convention (issue 15)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class BedSideTruth:
    """The seen free floor beside each long side of a bed in one frame.

    Attributes:
        free_side: 'left' or 'right' (the side with more seen free floor), 'none' (less than
            min_free_m beside either) or 'unknown' (look from closer: the best side is too
            narrow for the chair and the floor right beside the other is not seen, or neither
            has min_free_m and one's floor right beside it is not seen). Sides are named as
            seen from the foot looking toward the headboard.
        free_space_m: seen free width beside `free_side`, metres (0 for 'none' / 'unknown').
        left_m, right_m: seen free width beside each side, metres (the narrowest of the lines).
        left_stop, right_stop: what ended the walk on that side: 'obstacle', 'unseen' (a cell
            with no floor seen) or 'range' (max_m reached).
        cell_m: ground grid cell, metres.
    """

    free_side: str
    free_space_m: float
    left_m: float
    right_m: float
    left_stop: str
    right_stop: str
    cell_m: float

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict."""
        return dict(self.__dict__)


def _world_points(result: RenderResult) -> tuple[np.ndarray, np.ndarray]:
    """World points (N, 3) of the noise-free hits and their flat pixel indices."""
    intr = result.intrinsics
    z = result.depth_clean_m.astype(np.float64)
    w = z.shape[1]
    flat = np.flatnonzero(np.isfinite(z))
    v, u = np.divmod(flat, w)
    zz = z.reshape(-1)[flat]
    cam = np.stack([(u - intr.cx) / intr.fx * zz, (v - intr.cy) / intr.fy * zz, zz], axis=1)
    T = np.asarray(result.world_from_camera, np.float64)
    return cam @ T[:3, :3].T + T[:3, 3], flat


def _floor_visible(result: RenderResult, floor_px: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """(N,) bool: the floor at world points (N, 2) is what the pixel they project to sees.

    A floor cell narrower than the footprint of a pixel row far away may hold no pixel centre
    although nothing hides it; its centre's own pixel tells whether it is seen (the pixel sees
    the floor, at the cell centre's depth within 2 cm or 2 %).
    """
    intr = result.intrinsics
    h, w = floor_px.shape
    T = np.linalg.inv(np.asarray(result.world_from_camera, np.float64))
    p = np.concatenate([xy, np.zeros((xy.shape[0], 1))], axis=1) @ T[:3, :3].T + T[:3, 3]
    z = p[:, 2]
    ok = z > 0.05
    zs = np.where(ok, z, 1.0)
    u = np.rint(intr.fx * p[:, 0] / zs + intr.cx).astype(np.int64)
    v = np.rint(intr.fy * p[:, 1] / zs + intr.cy).astype(np.int64)
    ok &= (u >= 0) & (u < w) & (v >= 0) & (v < h)
    u, v = np.where(ok, u, 0), np.where(ok, v, 0)
    d = result.depth_clean_m[v, u]
    with np.errstate(invalid="ignore"):
        near = np.abs(d - z) <= np.maximum(0.02, 0.02 * z)
    return ok & floor_px[v, u] & near


def _walk_out(
    off: np.ndarray,
    j: np.ndarray,
    is_floor: np.ndarray,
    is_obst: np.ndarray,
    centre_seen: np.ndarray,
    cell_m: float,
    seen_share: float,
) -> tuple[float, str]:
    """(free width m, stop) of one side: rows of cells outward, the first not free stops.

    off: each point's distance outward from the side, metres (< 0: not on this side); j: its
    column along the side; centre_seen: (rows outward, columns along) the floor at each
    cell's centre is seen.
    """
    shape = centre_seen.shape
    n_rows, n_cols = shape
    k = np.floor(off / cell_m).astype(np.int64)
    ok = (k >= 0) & (k < n_rows) & (j >= 0) & (j < n_cols) & (off >= 0)
    cells = k * n_cols + j
    seen = np.bincount(cells[ok & is_floor], minlength=n_rows * n_cols).reshape(shape) > 0
    seen |= centre_seen
    occ = np.bincount(cells[ok & is_obst], minlength=n_rows * n_cols).reshape(shape) > 0
    bad = occ.any(axis=1) | (seen.mean(axis=1) < seen_share - 1e-9)
    if not bad.any():
        return round(n_rows * cell_m, 9), "range"
    first = int(np.argmax(bad))
    return round(first * cell_m, 9), "obstacle" if occ[first].any() else "unseen"


def _bed_axes(
    result: RenderResult, bed: GroundTruthObject
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, float]:
    """World (centre xy, unit length axis toward the head, unit left axis, length, width)."""
    T = np.asarray(result.world_from_camera, np.float64)
    # Corners 0, 1, 3: the foot's right end, the head's right end, the foot's left end.
    cw = np.asarray(bed.corners_cam, np.float64)[:4] @ T[:3, :3].T + T[:3, 3]
    e_len, e_left = cw[1, :2] - cw[0, :2], cw[3, :2] - cw[0, :2]
    length, width = float(np.linalg.norm(e_len)), float(np.linalg.norm(e_left))
    if length <= 0 or width <= 0:
        raise ValueError(f"bed box {length} x {width} m: expected a positive footprint")
    return cw[:, :2].mean(axis=0), e_len / length, e_left / width, length, width


def _free_side(
    walk: dict[str, tuple[float, str]], required_m: float, min_free_m: float
) -> tuple[str, float]:
    """The estimator's decision from each side's (width, stop): (free side, its width)."""
    unknown = {n for n, (w, stop) in walk.items() if w == 0.0 and stop == "unseen"}
    side = "left" if walk["left"][0] >= walk["right"][0] else "right"
    space = walk[side][0]
    if space < required_m and unknown - {side}:
        return "unknown", 0.0
    if space < min_free_m:
        return ("unknown" if unknown else "none"), 0.0
    return side, space


def bed_free_width(
    result: RenderResult,
    bed: GroundTruthObject,
    *,
    cell_m: float = 0.05,
    span: float = 0.8,
    max_m: float = 2.0,
    floor_band_m: float = 0.01,
    obstacle_heights_m: tuple[float, float] = (0.05, 1.8),
    min_free_m: float = 0.10,
    seen_share: float = 0.5,
    required_m: float | None = None,
) -> BedSideTruth:
    """Free width beside a bed's long sides: floor SEEN free, from the side out (issue 15).

    The convention the structure detectors' estimator follows: the noise-free render's floor
    pixels (the room's surface at height 0) and obstacle pixels (anything but the floor and
    the bed itself between the obstacle heights) are laid on a ground grid aligned with the
    bed, cells of `cell_m` outward from each long side and along the middle `span` of its
    length; a cell's floor is also seen when the pixel its centre projects to sees it there
    (far away a pixel row's footprint outgrows a cell). Walking outward, a row of cells (one
    cell on each line) is free when no obstacle occupies any of its cells and floor was seen
    in at least `seen_share` of them (the estimator's rule: half its lines); the walk stops at
    the first row that is not. Floor not seen is not free: a side whose floor right beside
    the bed is hidden, or out of the image, is unknown and has no free width.

    Args:
        result: a render (its `depth_clean_m`, `instance_ids`, intrinsics and pose are used;
            the noisy depth is not).
        bed: the bed's ground truth in that render.
        cell_m: grid cell side, metres.
        span: share of the bed's length the lines span, centred.
        max_m: farthest free width measured, metres (a walk that reaches it stops there).
        floor_band_m: |height| of a floor point, metres.
        obstacle_heights_m: heights between which a point is an obstacle, metres.
        min_free_m: least free width for a side to be free, metres.
        seen_share: share of a row's cells that must have floor seen, in (0, 1].
        required_m: the chair's width with margins, metres (default ChairConfig's): a best
            side narrower than that with the other side unknown is 'unknown'.

    Returns:
        The free side and widths.

    Raises:
        ValueError: a non-positive cell, a span outside (0, 1] or a bad bed box.
    """
    if cell_m <= 0 or not 0 < span <= 1 or max_m <= 0 or not 0 < seen_share <= 1:
        raise ValueError(
            f"cell_m={cell_m}, span={span}, max_m={max_m}, seen_share={seen_share}: expected "
            "> 0, (0, 1], > 0, (0, 1]"
        )
    required = ChairConfig().required_width_m if required_m is None else float(required_m)
    centre, e_len, e_left, length, width = _bed_axes(result, bed)
    pts, flat = _world_points(result)
    inst, height = result.instance_ids.reshape(-1)[flat], pts[:, 2]
    is_floor = (inst == 0) & (np.abs(height) < floor_band_m)
    floor_flat = np.zeros(result.depth_clean_m.size, bool)
    floor_flat[flat[is_floor]] = True
    floor_px = floor_flat.reshape(result.depth_clean_m.shape)
    lo, hi = obstacle_heights_m
    is_obst = (inst != bed.instance_id) & (height > lo) & (height < hi)
    u, v = (pts[:, :2] - centre) @ e_len, (pts[:, :2] - centre) @ e_left
    n_rows = math.ceil(max_m / cell_m - 1e-9)
    n_cols = max(1, math.ceil(span * length / cell_m - 1e-9))
    j = np.floor((u + span * length / 2) / cell_m).astype(np.int64)
    cu = (np.arange(n_cols) + 0.5) * cell_m - span * length / 2
    co = (np.arange(n_rows) + 0.5) * cell_m + width / 2
    walk = {}
    for name, sign in (("left", 1.0), ("right", -1.0)):
        xy = centre + cu[None, :, None] * e_len + sign * co[:, None, None] * e_left
        seen = _floor_visible(result, floor_px, xy.reshape(-1, 2)).reshape(n_rows, n_cols)
        off = sign * v - width / 2
        walk[name] = _walk_out(off, j, is_floor, is_obst, seen, cell_m, seen_share)
    (left_m, left_stop), (right_m, right_stop) = walk["left"], walk["right"]
    side, space = _free_side(walk, required, min_free_m)
    return BedSideTruth(side, float(space), left_m, right_m, left_stop, right_stop, cell_m)
