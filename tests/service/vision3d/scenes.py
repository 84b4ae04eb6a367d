"""Small ray-cast fixtures for the 3D tests: boxes on a floor seen by a tilted Kinect."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from wheelchair_perception.schemas.frames import CameraIntrinsics, CameraMount
from wheelchair_perception.service.vision3d.transforms import LevelFrame, kinect_sigma_z_m


@dataclass
class Box:
    """An oriented box standing on (or above) the floor, in the level frame.

    `ground_xz` is the footprint centre (x right, z forward) in metres; `yaw_deg` the heading
    of the length axis from +x toward +z (counter-clockwise seen from above).
    """

    ground_xz: tuple[float, float]
    size_lwh: tuple[float, float, float]
    yaw_deg: float = 0.0
    elevation_m: float = 0.0

    def axes(self) -> np.ndarray:
        t = math.radians(self.yaw_deg)
        return np.array(
            [[math.cos(t), 0.0, math.sin(t)], [0.0, 1.0, 0.0], [-math.sin(t), 0.0, math.cos(t)]]
        ).T  # columns: length, down, width

    def centre(self, floor_y: float) -> np.ndarray:
        h = self.size_lwh[2]
        return np.array([self.ground_xz[0], floor_y - self.elevation_m - h / 2, self.ground_xz[1]])

    def half(self) -> np.ndarray:
        length, width, height = self.size_lwh
        return np.array([length / 2, height / 2, width / 2])

    def corners(self, floor_y: float) -> np.ndarray:
        """(8, 3) level-frame corners: bottom 4 counter-clockwise from above, then top 4."""
        c, a, (hl, hh, hw) = self.centre(floor_y), self.axes(), self.half()
        out = []
        for dy in (hh, -hh):
            for sl, sw in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
                out.append(c + a @ np.array([sl * hl, dy, sw * hw]))
        return np.array(out)


@dataclass
class Scene:
    """Boxes on a floor; `parts` of the object of interest are indices into `boxes`."""

    boxes: list[Box]
    object_parts: list[int] = field(default_factory=lambda: [0])
    floor: bool = True


def render_depth(
    scene: Scene,
    intrinsics: CameraIntrinsics,
    mount: CameraMount,
    *,
    noise: bool = False,
    seed: int = 0,
) -> np.ndarray:
    """Ray-cast the scene: (H, W) float32 depth in metres, NaN where nothing is hit."""
    level = LevelFrame.from_mount(mount)
    floor_y = level.floor_y_m
    assert floor_y is not None
    h, w = intrinsics.height, intrinsics.width
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    d_cam = np.stack(
        [(u - intrinsics.cx) / intrinsics.fx, (v - intrinsics.cy) / intrinsics.fy, np.ones_like(u)],
        axis=-1,
    ).reshape(-1, 3)
    d_lev = d_cam @ level.rotation.T
    t_best = np.full(d_lev.shape[0], np.inf)
    if scene.floor:
        with np.errstate(divide="ignore", invalid="ignore"):
            t_floor = np.where(d_lev[:, 1] > 1e-9, floor_y / d_lev[:, 1], np.inf)
        t_best = np.minimum(t_best, t_floor)
    for box in scene.boxes:
        a = box.axes()
        o = -(a.T @ box.centre(floor_y))
        d = d_lev @ a
        hlf = box.half()
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (-hlf - o) / d
            t2 = (hlf - o) / d
        tmin = np.nanmax(np.minimum(t1, t2), axis=1)
        tmax = np.nanmin(np.maximum(t1, t2), axis=1)
        hit = (tmax >= tmin) & (tmin > 0)
        t_best = np.where(hit & (tmin < t_best), tmin, t_best)
    z = t_best.reshape(h, w)
    z[~np.isfinite(z)] = np.nan
    if noise:
        rng = np.random.default_rng(seed)
        z = z + rng.standard_normal(z.shape) * kinect_sigma_z_m(z)
        z = np.round(z * 1000.0) / 1000.0
    return z.astype(np.float32)


def quad_of(
    corners_level: np.ndarray, intrinsics: CameraIntrinsics, mount: CameraMount
) -> np.ndarray:
    """(4, 2) axis-aligned quad (TL, TR, BR, BL) around the projected corners, pixels."""
    level = LevelFrame.from_mount(mount)
    p = level.to_camera(corners_level)
    uv = np.stack(
        [
            intrinsics.fx * p[:, 0] / p[:, 2] + intrinsics.cx,
            intrinsics.fy * p[:, 1] / p[:, 2] + intrinsics.cy,
        ],
        axis=1,
    )
    u0, v0 = uv.min(axis=0)
    u1, v1 = uv.max(axis=0)
    return np.array([[u0, v0], [u1, v0], [u1, v1], [u0, v1]])


def box_scene(
    distance_m: float = 2.0,
    yaw_deg: float = 30.0,
    size_lwh: tuple[float, float, float] = (0.8, 0.5, 0.6),
    x_m: float = 0.0,
) -> Scene:
    """One box whose footprint centre is `distance_m` ahead of the camera."""
    return Scene([Box((x_m, distance_m), size_lwh, yaw_deg)])


def desk_scene(
    distance_m: float = 2.0,
    yaw_deg: float = 0.0,
    top_lwh: tuple[float, float, float] = (1.2, 0.6, 0.04),
    height_m: float = 0.75,
    leg_m: float = 0.05,
) -> Scene:
    """A desk: a top on four legs; the object is the top plus the legs."""
    length, width, top_t = top_lwh
    t = math.radians(yaw_deg)
    e_len = np.array([math.cos(t), math.sin(t)])
    e_wid = np.array([-math.sin(t), math.cos(t)])
    c = np.array([0.0, distance_m])
    boxes = [Box(tuple(c), (length, width, top_t), yaw_deg, elevation_m=height_m - top_t)]
    for sl in (-1, 1):
        for sw in (-1, 1):
            g = c + sl * (length / 2 - leg_m / 2) * e_len + sw * (width / 2 - leg_m / 2) * e_wid
            boxes.append(Box((float(g[0]), float(g[1])), (leg_m, leg_m, height_m - top_t), yaw_deg))
    return Scene(boxes, object_parts=list(range(5)))


def door_scene(
    distance_m: float = 2.5,
    opening_m: float = 0.9,
    height_m: float = 2.0,
    wall_m: float = 0.1,
    jamb_m: float = 0.6,
) -> Scene:
    """A doorway in a wall seen head-on: two wall pieces (jambs) and a lintel."""
    half = opening_m / 2 + jamb_m / 2
    boxes = [
        Box((-half, distance_m), (jamb_m, wall_m, 2.3)),
        Box((half, distance_m), (jamb_m, wall_m, 2.3)),
        Box((0.0, distance_m), (opening_m, wall_m, 2.3 - height_m), elevation_m=height_m),
    ]
    return Scene(boxes, object_parts=[0, 1, 2])


def kinect() -> CameraIntrinsics:
    return CameraIntrinsics.kinect_v1()


def wall(distance_m: float, *, width_m: float = 8.0, height_m: float = 2.6) -> Box:
    """A wall facing the camera whose front face is `distance_m` ahead (level z)."""
    return Box((0.0, distance_m + 0.05), (width_m, 0.1, height_m))


def box_before_wall(gap_m: float = 0.04, distance_m: float = 2.0, yaw_deg: float = 30.0) -> Scene:
    """A 0.8 x 0.5 x 0.6 box whose farthest corner is `gap_m` in front of a wall."""
    box = Box((0.0, distance_m), (0.8, 0.5, 0.6), yaw_deg)
    far_z = float(box.corners(0.0)[:, 2].max())
    return Scene([box, wall(far_z + gap_m)])


def desk_and_cabinet(
    distance_m: float = 2.2, gap_m: float = 0.15, wall_gap_m: float = 0.05
) -> Scene:
    """A desk (top on four legs) with a cabinet standing `gap_m` to its right, both against a
    wall `wall_gap_m` behind the desk's back; the object is the desk."""
    desk = desk_scene(distance_m, 0.0, top_lwh=(1.2, 0.6, 0.04), height_m=0.75)
    cab = Box((0.6 + gap_m + 0.4, distance_m + 0.1), (0.8, 0.4, 1.2), 0.0)
    desk.boxes += [cab, wall(distance_m + 0.3 + wall_gap_m)]
    return desk


def closed_door_scene(
    distance_m: float = 2.5, opening_m: float = 0.9, jamb_m: float = 0.06, proud_m: float = 0.01
) -> Scene:
    """A closed door in a wall seen head-on: the leaf flush with the wall's front face, the
    frame (two jambs and a head, `jamb_m` wide) standing `proud_m` out of it; the object is
    the frame with the leaf."""
    wall_t = 0.1
    outer = opening_m + 2 * jamb_m
    side = 2.0
    z_wall = distance_m + wall_t / 2  # the wall's centre; its front face at distance_m
    boxes = [
        Box((-(outer / 2 + side / 2), z_wall), (side, wall_t, 2.6)),
        Box(((outer / 2 + side / 2), z_wall), (side, wall_t, 2.6)),
        Box((0.0, z_wall), (outer, wall_t, 2.6 - 2.05), elevation_m=2.05),
        # Leaf: flush with the wall's front face.
        Box((0.0, distance_m + 0.02), (opening_m, 0.04, 2.0)),
    ]
    depth = wall_t + 2 * proud_m
    frame_z = distance_m - proud_m + depth / 2
    for sx in (-1, 1):
        boxes.append(Box((sx * (outer - jamb_m) / 2, frame_z), (jamb_m, depth, 2.05)))
    boxes.append(Box((0.0, frame_z), (opening_m, depth, 0.05), elevation_m=2.0))
    return Scene(boxes, object_parts=[4, 5, 6])
