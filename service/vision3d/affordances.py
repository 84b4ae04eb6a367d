"""What the chair needs to know: door opening, desk knee clearance, bed free side, approaches."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from wheelchair_perception.schemas.chair import ChairConfig
from wheelchair_perception.schemas.detections import BedInfo, DeskInfo, DoorInfo, Pose2D
from wheelchair_perception.schemas.frames import CameraIntrinsics

from .transforms import DOWN_AXIS, GROUND_AXES, LevelFrame, backproject

if TYPE_CHECKING:
    from .extraction import ExtractedObject
    from .geometry import BoxEstimate
    from .locate import PreparedFrame

log = logging.getLogger(__name__)


class AffordanceConfig(BaseModel):
    """How the affordances are measured from the cloud."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    door_approach_m: float = Field(
        default=1.0, ge=0, description="Door approach pose: this far before the door, metres."
    )
    door_band_m: float = Field(
        default=0.10,
        ge=0,
        description="Door: points within the frame depth plus this count.",
    )
    jamb_min_height_m: float = Field(default=0.2, description="Door: jamb zone bottom, m.")
    jamb_max_height_m: float = Field(default=1.8, description="Door: jamb zone top, m.")
    min_gap_m: float = Field(
        default=0.2,
        ge=0,
        description="Smallest gap in the door plane that is an opening, metres; without one "
        "the door is closed.",
    )
    jamb_width_m: float = Field(
        default=0.06,
        ge=0,
        description="Door: width of one jamb of the frame, metres (a closed door's clear "
        "width is the frame's length less two jambs).",
    )
    leg_zone_m: tuple[float, float] = Field(
        default=(0.05, 0.25), description="Desk: heights where only legs / pedestals stand, m."
    )
    knee_probe_depth_m: float = Field(
        default=0.25,
        gt=0,
        description="Desk: depth behind the front edge searched for the "
        "lowest structure over the knee space, metres.",
    )
    grid_cell_m: float = Field(default=0.05, gt=0, description="Ground grid cell, metres.")
    grid_stride_px: int = Field(default=4, ge=1, description="Ground grid pixel stride.")
    floor_band_m: float = Field(default=0.03, gt=0, description="Floor: |height| below this.")
    obstacle_min_height_m: float = Field(default=0.05, description="Obstacle: above this, m.")
    obstacle_max_height_m: float = Field(default=1.8, description="Obstacle: below this, m.")
    probe_m: float = Field(default=2.0, gt=0, description="Bed: farthest free space probed, m.")


@dataclass
class GroundGrid:
    """Floor seen / obstacle seen counts on a level-frame ground grid of one frame.

    Attributes:
        floor: (NX, NZ) points on the floor per cell.
        obstacle: (NX, NZ) points of obstacles (between the two obstacle heights) per cell.
        x0_m: level x of cell column 0's lower edge, metres.
        z0_m: level z of cell row 0's lower edge, metres.
        cell_m: cell side, metres.
    """

    floor: np.ndarray
    obstacle: np.ndarray
    x0_m: float
    z0_m: float
    cell_m: float
    _seen: np.ndarray | None = None

    @classmethod
    def from_depth(
        cls,
        depth_m: np.ndarray,
        intrinsics: CameraIntrinsics,
        level: LevelFrame,
        config: AffordanceConfig,
    ) -> GroundGrid:
        """Build the grid from a whole depth frame (every `grid_stride_px` pixel)."""
        s = config.grid_stride_px
        pts = backproject(depth_m[::s, ::s], intrinsics, 0, 0, s).reshape(-1, 3)
        pts = pts[np.isfinite(pts[:, 2])] @ level.rotation.T
        cell = config.grid_cell_m
        x0, z0, nx, nz = -6.0, 0.0, int(12.0 / cell), int(8.0 / cell)
        floor = np.zeros((nx, nz), np.int32)
        obstacle = np.zeros((nx, nz), np.int32)
        if level.floor_y_m is None or pts.shape[0] == 0:
            return cls(floor, obstacle, x0, z0, cell)
        h = level.floor_y_m - pts[:, DOWN_AXIS]
        ix = ((pts[:, GROUND_AXES[0]] - x0) / cell).astype(np.int64)
        iz = ((pts[:, GROUND_AXES[1]] - z0) / cell).astype(np.int64)
        ok = (ix >= 0) & (ix < nx) & (iz >= 0) & (iz < nz)
        flat = ix * nz + iz
        is_floor = ok & (np.abs(h) < config.floor_band_m)
        is_obst = ok & (h > config.obstacle_min_height_m) & (h < config.obstacle_max_height_m)
        floor += np.bincount(flat[is_floor], minlength=nx * nz).reshape(nx, nz).astype(np.int32)
        obstacle += np.bincount(flat[is_obst], minlength=nx * nz).reshape(nx, nz).astype(np.int32)
        return cls(floor, obstacle, x0, z0, cell)

    def lookup(self, xz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 2) ground points → (floor count, obstacle count) of their cells (0 outside)."""
        ix = np.floor((xz[:, 0] - self.x0_m) / self.cell_m).astype(np.int64)
        iz = np.floor((xz[:, 1] - self.z0_m) / self.cell_m).astype(np.int64)
        nx, nz = self.floor.shape
        ok = (ix >= 0) & (ix < nx) & (iz >= 0) & (iz < nz)
        f = np.zeros(xz.shape[0], np.int32)
        o = np.zeros(xz.shape[0], np.int32)
        f[ok] = self.floor[ix[ok], iz[ok]]
        o[ok] = self.obstacle[ix[ok], iz[ok]]
        return f, o

    def floor_seen_near(self, xz: np.ndarray) -> np.ndarray:
        """(N, 2) ground points → True where floor was seen in their cell or a neighbouring
        one (far away, a strided sample leaves some 5 cm cells of seen floor empty)."""
        if self._seen is None:
            self._seen = cv2.dilate((self.floor > 0).astype(np.uint8), np.ones((3, 3), np.uint8))
        ix = np.floor((xz[:, 0] - self.x0_m) / self.cell_m).astype(np.int64)
        iz = np.floor((xz[:, 1] - self.z0_m) / self.cell_m).astype(np.int64)
        nx, nz = self.floor.shape
        ok = (ix >= 0) & (ix < nx) & (iz >= 0) & (iz < nz)
        out = np.zeros(xz.shape[0], bool)
        out[ok] = self._seen[ix[ok], iz[ok]] > 0
        return out


@dataclass
class BoxAxes:
    """The box's ground frame: centre and unit axes (level x, z), sizes, heights."""

    centre: np.ndarray
    e_len: np.ndarray
    e_wid: np.ndarray
    length: float
    width: float
    height: float
    floor_y: float

    @classmethod
    def of(cls, box: BoxEstimate, floor_y: float | None) -> BoxAxes:
        t = math.radians(box.yaw_deg)
        fy = box.y_bottom_m if floor_y is None else floor_y
        return cls(
            np.asarray(box.footprint.centre_xz, float),
            np.array([math.cos(t), math.sin(t)]),
            np.array([-math.sin(t), math.cos(t)]),
            float(box.size_lwh_m[0]),
            float(box.size_lwh_m[1]),
            float(box.size_lwh_m[2]),
            fy,
        )

    def local(self, points_level: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(N, 3) level points → u (along length), v (along width), h (above the floor)."""
        g = points_level[:, GROUND_AXES] - self.centre
        return g @ self.e_len, g @ self.e_wid, self.floor_y - points_level[:, DOWN_AXIS]

    def toward_camera(self) -> np.ndarray:
        """The width axis signed to point from the box toward the camera (level origin)."""
        return self.e_wid if float(-self.centre @ self.e_wid) >= 0 else -self.e_wid


def pose_on_floor(
    level: LevelFrame, floor_y: float, xz: np.ndarray, heading_xz: np.ndarray
) -> Pose2D | None:
    """A level-frame floor point and heading → a base-frame Pose2D (None without a mount)."""
    p = np.zeros((1, 3))
    p[0, GROUND_AXES[0]], p[0, GROUND_AXES[1]], p[0, DOWN_AXIS] = xz[0], xz[1], floor_y
    base = level.to_base(p)
    if base is None or level.camera_to_base is None:
        return None
    d = np.zeros(3)
    d[GROUND_AXES[0]], d[GROUND_AXES[1]] = heading_xz[0], heading_xz[1]
    d_base = level.camera_to_base[:3, :3] @ (level.rotation.T @ d)
    yaw = math.degrees(math.atan2(d_base[1], d_base[0]))
    return Pose2D(x_m=float(base[0, 0]), y_m=float(base[0, 1]), yaw_deg=float(yaw))


def largest_gap(
    values: np.ndarray, lo: float | None = None, hi: float | None = None
) -> tuple[float, float]:
    """The widest empty interval between sorted values (and optional end sentinels).

    Args:
        values: (N,) positions, metres.
        lo: a sentinel below every value (an interval may start there), or None.
        hi: a sentinel above every value, or None.

    Returns:
        (start, end) of the widest gap; (nan, nan) when fewer than two positions.
    """
    v = np.sort(np.asarray(values, dtype=np.float64))
    if lo is not None:
        v = np.concatenate([[lo], v[v > lo]])
    if hi is not None:
        v = np.concatenate([v[v < hi], [hi]])
    if v.size < 2:
        return math.nan, math.nan
    d = np.diff(v)
    i = int(np.argmax(d))
    return float(v[i]), float(v[i + 1])


def door_info(
    ex: ExtractedObject, box: BoxEstimate, *, chair: ChairConfig, config: AffordanceConfig
) -> DoorInfo:
    """Open or closed, and the clear width, measured in the cloud near the door plane.

    Open: the widest gap between the points of the door plane at jamb heights (what is seen
    through the opening lies behind it, a leaf swung toward the chair in front of it) is the
    clear passage. Closed: no such gap; the leaf fills the frame and the clear width it would
    leave is the frame's inner width (the box length less two `jamb_width_m`); a closed door is
    never passable.
    """
    ax = BoxAxes.of(box, ex.support_level_y_m)
    u, v, h = ax.local(ex.points_level)
    top = min(config.jamb_max_height_m, ax.height - 0.15)
    zone = (
        (np.abs(v) <= ax.width / 2 + config.door_band_m)
        & (h >= config.jamb_min_height_m)
        & (h <= top)
    )
    a, b = largest_gap(u[zone])
    closed = not (math.isfinite(a) and b - a >= config.min_gap_m)
    required = chair.required_width_m
    n = ax.toward_camera()
    if closed:
        width = max(0.0, ax.length - 2.0 * config.jamb_width_m)
        centre = ax.centre
    else:
        width = b - a
        centre = ax.centre + 0.5 * (a + b) * ax.e_len
    approach = pose_on_floor(ex.level, ax.floor_y, centre + config.door_approach_m * n, -n)
    log.debug("event=door closed=%s width_m=%.3f required_m=%.3f", closed, width, required)
    passable = not closed and width >= required
    return DoorInfo(
        opening_width_m=float(width),
        required_width_m=float(required),
        closed=bool(closed),
        passable=bool(passable),
        approach=approach,
        state="closed" if closed else "open",
        reason=None if passable else ("closed" if closed else "too_narrow"),
    )


def desk_info(
    ex: ExtractedObject, box: BoxEstimate, *, chair: ChairConfig, config: AffordanceConfig
) -> DeskInfo:
    """Knee clearance: the free space under the top, between the legs, measured in the cloud."""
    ax = BoxAxes.of(box, ex.support_level_y_m)
    u, v, h = ax.local(ex.points_level)
    n = ax.toward_camera()
    sign = 1.0 if np.allclose(n, ax.e_wid) else -1.0
    front_v = sign * ax.width / 2  # v of the front edge (the side facing the chair)
    h0, h1 = config.leg_zone_m
    legs = (h >= h0) & (h <= h1)
    a, b = largest_gap(u[legs], -ax.length / 2, ax.length / 2)
    if not math.isfinite(a):
        a, b = -ax.length / 2, ax.length / 2
    knee_w = max(0.0, b - a)
    # The lowest structure above the knee space, just behind the front edge.
    inner = (u > a + 0.02) & (u < b - 0.02)
    depth_in = sign * (front_v - v)  # distance behind the front edge
    over = inner & (depth_in >= -0.05) & (depth_in <= config.knee_probe_depth_m) & (h > h1)
    knee_h = float(np.min(h[over])) if np.any(over) else float(ax.height)
    knee_h = min(knee_h, float(ax.height))
    required_w = chair.required_width_m
    dockable = knee_h >= chair.knee_height_m and knee_w >= required_w
    centre = ax.centre + 0.5 * (a + b) * ax.e_len + front_v * ax.e_wid
    approach = pose_on_floor(
        ex.level, ax.floor_y, centre + (chair.length_m / 2 + chair.front_margin_m) * n, -n
    )
    return DeskInfo(
        knee_height_m=float(knee_h),
        knee_width_m=float(knee_w),
        required_height_m=float(chair.knee_height_m),
        required_width_m=float(required_w),
        dockable=bool(dockable),
        approach=approach,
        top_height_m=float(ax.height),
    )


def bed_info(
    ex: ExtractedObject,
    box: BoxEstimate,
    grid: GroundGrid,
    *,
    chair: ChairConfig,
    config: AffordanceConfig,
) -> BedInfo:
    """The long side with the most observed free floor, and a parking pose alongside it.

    Sides are named as seen from the foot of the bed looking toward the headboard (the taller
    end): 'left' is the bed's left. Floor that was not observed counts as not free.
    """
    ax = BoxAxes.of(box, ex.support_level_y_m)
    u, _, h = ax.local(ex.points_level)
    tall = h > 0.75 * ax.height
    head_sign = 1.0 if (np.mean(u[tall]) if np.any(tall) else 1.0) >= 0 else -1.0
    return bed_sides(ax, head_sign, grid, ex.level, chair=chair, config=config)  # top unseen


def bed_sides(
    ax: BoxAxes,
    head_sign: float,
    grid: GroundGrid,
    level: LevelFrame,
    *,
    chair: ChairConfig,
    config: AffordanceConfig,
    top_height_m: float | None = None,
) -> BedInfo:
    """Free floor beside each long side of a bed, walked outward on the ground grid.

    Convention (the simulator's ground truth uses the same): the free width of a side is the
    floor seen free beside it, from the bed outward, up to the first obstacle; floor not seen
    is not free. A side whose first strip of floor is not seen is unknown; when the best known
    side is too narrow for the chair and another is unknown, the answer is 'unknown' (look from
    closer), never a guess.

    Args:
        ax: the bed's box axes on the ground.
        head_sign: +1 when the head end is along +ax.e_len, -1 along -ax.e_len.
        grid: the frame's floor / obstacle grid.
        level: the level frame (for the parking pose in the base frame).
        chair: the chair to park.
        config: affordance options.
        top_height_m: the mattress top's height, when measured.
    """
    e_head = head_sign * ax.e_len
    e_left = np.array([-e_head[1], e_head[0]])  # +90° counter-clockwise seen from above
    cell = grid.cell_m
    along = np.linspace(-0.4, 0.4, 9) * ax.length
    free: dict[str, float] = {}
    unknown: set[str] = set()
    for name, n in (("left", e_left), ("right", -e_left)):
        d, dist = cell, 0.0
        while d <= config.probe_m:
            pts = ax.centre + along[:, None] * ax.e_len + (ax.width / 2 + d) * n
            _, o = grid.lookup(pts)
            if np.any(o > 0):
                break
            if np.count_nonzero(grid.floor_seen_near(pts)) < 0.5 * along.size:
                if d == cell:
                    unknown.add(name)
                break
            dist = d + cell / 2
            d += cell
        free[name] = min(dist, config.probe_m)
    side = max(free, key=lambda k: free[k])
    space = free[side]
    if space < chair.required_width_m and unknown - {side}:
        side, space = "unknown", 0.0
    elif space < 0.10:
        side = "unknown" if unknown else "none"
    accostable = side in ("left", "right") and space >= chair.required_width_m
    approach = None
    if side in ("left", "right"):
        n = e_left if side == "left" else -e_left
        heading = ax.e_len if ax.e_len[1] >= 0 else -ax.e_len  # whichever needs less turning
        off = ax.width / 2 + chair.side_margin_m + chair.width_m / 2
        approach = pose_on_floor(level, ax.floor_y, ax.centre + off * n, heading)
    return BedInfo(
        free_side=side,
        free_space_m=float(space),
        accostable=bool(accostable),
        approach=approach,
        top_height_m=top_height_m,
    )


def for_label(
    label: str,
    ex: ExtractedObject,
    box: BoxEstimate,
    prepared: PreparedFrame,
    *,
    chair: ChairConfig,
    config: AffordanceConfig,
) -> dict[str, Any]:
    """The Detection fields ("door", "desk" or "bed") for a label; {} for other classes."""
    if label == "door":
        return {"door": door_info(ex, box, chair=chair, config=config)}
    if label == "desk":
        return {"desk": desk_info(ex, box, chair=chair, config=config)}
    if label == "bed":
        grid = prepared.ground_grid(config)
        return {"bed": bed_info(ex, box, grid, chair=chair, config=config)}
    return {}
