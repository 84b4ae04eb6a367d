"""Small ray-cast fixtures for the 3D tests: boxes on a floor seen by a tilted Kinect."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from schemas.frames import CameraIntrinsics, CameraMount
from service.vision3d.transforms import LevelFrame, kinect_sigma_z_m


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
