"""The simulated world from a drivers.synthetic scene: obstacles, a depth scan, GT detections."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any

import numpy as np
from wheelchair_perception.clients.controller.config import ChairConfig
from wheelchair_perception.clients.controller.geometry import (
    Pose2,
    oriented_rectangle,
    polygon_edges,
)
from wheelchair_perception.schemas.frames import CameraMount

from .sim_variants import door_leaf_mask, door_state, passage_offset_m

log = logging.getLogger(__name__)

LOW_BAND_M = (0.05, 0.65)
"""Heights of the low layer (legs, panels, walls, the chair's feet and knees), metres."""
HIGH_BAND_M = (0.65, 1.05)
"""Heights of the high layer (desk tops, walls; the chair's armrests and back), metres."""
LAYER_TAG_Z = {"low": 0.35, "high": 0.85}
"""Height given to scan points of each layer (what the controller's height filter sees)."""


# --------------------------------------------------------------------------------------------
# Slicing meshes into floor segments
# --------------------------------------------------------------------------------------------


def _clip_polygon_z(poly: np.ndarray, z: float, keep_above: bool) -> np.ndarray:
    """Sutherland–Hodgman clip of a (K, 3) polygon against the plane height = z."""
    out = []
    n = len(poly)
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        ina = a[2] >= z if keep_above else a[2] <= z
        inb = b[2] >= z if keep_above else b[2] <= z
        if ina:
            out.append(a)
        if ina != inb:
            t = (z - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.asarray(out).reshape(-1, 3)


def slice_mesh(vertices: np.ndarray, triangles: np.ndarray, z_lo: float, z_hi: float) -> np.ndarray:
    """Floor segments of the vertical faces of a mesh between two heights.

    Every closed box of the synthetic scenes has vertical sides; their parts between z_lo and
    z_hi, seen from above, are segments: together, the outline of what stands in that band.

    Args:
        vertices: (V, 3) metres.
        triangles: (T, 3) vertex indices.
        z_lo: band bottom, metres.
        z_hi: band top, metres.

    Returns:
        (M, 2, 2) segments (x, y), metres.
    """
    v = np.asarray(vertices, dtype=np.float64)
    tri = v[np.asarray(triangles, dtype=np.int64)]
    if tri.shape[0] == 0:
        return np.zeros((0, 2, 2))
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(n, axis=1)
    vertical = (norm > 1e-12) & (np.abs(n[:, 2]) < 1e-6 * np.maximum(norm, 1e-12))
    zmin, zmax = tri[:, :, 2].min(1), tri[:, :, 2].max(1)
    cand = np.flatnonzero(vertical & (zmax > z_lo) & (zmin < z_hi))
    segs = []
    for i in cand:
        p = _clip_polygon_z(tri[i], z_lo, True)
        if len(p) >= 2:
            p = _clip_polygon_z(p, z_hi, False)
        if len(p) < 2:
            continue
        h = np.array([n[i, 1], -n[i, 0]])
        h /= max(np.linalg.norm(h), 1e-12)
        proj = p[:, :2] @ h
        a, b = p[int(np.argmin(proj)), :2], p[int(np.argmax(proj)), :2]
        if np.linalg.norm(b - a) > 1e-6:
            segs.append([a, b])
    if not segs:
        return np.zeros((0, 2, 2))
    s = np.asarray(segs)
    # Two triangles per face give the same segment twice: keep one.
    key = np.round(np.sort(s.reshape(-1, 4), axis=1), 4)
    _, idx = np.unique(key, axis=0, return_index=True)
    return s[np.sort(idx)]


# --------------------------------------------------------------------------------------------
# The world
# --------------------------------------------------------------------------------------------


@dataclass
class TruthObject:
    """Ground truth of one target object on the floor (world frame).

    Attributes:
        label: class name.
        instance_id: scene id (>= 1).
        center_xy: box centre, metres.
        size_lwh: (length, width, height), metres.
        yaw: heading of the length axis, radians.
        affordance: the scene's affordance ground truth.
        goal: where the behaviour should end (door: opening centre facing through; desk: the
            axle pose docked; bed: the axle pose parked).
        anchor: door: centre of the clear passage (the opening's, unless an ajar leaf takes
            part of it) on its mid-plane, heading through; desk: knee-space centre
            on the front edge, heading in; bed: parking pose of the footprint centre.
    """

    label: str
    instance_id: int
    center_xy: tuple[float, float]
    size_lwh: tuple[float, float, float]
    yaw: float
    affordance: dict[str, Any]
    anchor: Pose2
    goal: Pose2

    def polygon(self) -> np.ndarray:
        """(4, 2) floor footprint."""
        return oriented_rectangle(self.center_xy, self.size_lwh[0], self.size_lwh[1], self.yaw)


@dataclass
class SimWorld:
    """A scene reduced to what the 2D simulation needs.

    Attributes:
        name: scene name.
        scene: the drivers.synthetic Scene (for rendering, later).
        low: (M, 2, 2) obstacle segments of the low band (door jambs included).
        high: (M, 2, 2) obstacle segments of the high band.
        frame: (J, 4, 2) door-frame polygons (jambs), for the clearance figures.
        objects: target objects.
        bounds: (x0, x1, y0, y1) drawing extent, metres.
    """

    name: str
    scene: Any
    low: np.ndarray
    high: np.ndarray
    frame: np.ndarray
    objects: list[TruthObject]
    bounds: tuple[float, float, float, float]
    extra_polygons: list[tuple[str, np.ndarray]] = field(default_factory=list)

    def target(self, label: str | None = None) -> TruthObject:
        """The first target (of that label)."""
        for o in self.objects:
            if label is None or o.label == label:
                return o
        raise KeyError(f"world {self.name!r} has no {label!r}")


def _door_parts(obj: Any) -> tuple[list[np.ndarray], Pose2, dict[str, Any]]:
    """Jamb polygons, anchor (opening centre, heading from the front into the back) of a door."""
    box = obj.box
    length, depth, _ = box.size_lwh
    opening = float(obj.affordance["opening_width_m"])
    jamb = (length - opening) / 2.0
    c = np.asarray(box.center_m[:2], dtype=np.float64)
    a = np.array([math.cos(box.yaw_rad), math.sin(box.yaw_rad)])
    front = np.array([a[1], -a[0]])  # the object's local -y: its front side
    jambs = []
    for sgn in (-1.0, 1.0):
        jc = c + sgn * (length - jamb) / 2.0 * a
        jambs.append(oriented_rectangle((jc[0], jc[1]), jamb, depth, box.yaw_rad))
    heading = -front  # passing from the front (the room) to the back
    anchor = Pose2(float(c[0]), float(c[1]), math.atan2(heading[1], heading[0]))
    return jambs, anchor, {"opening_width_m": opening, "depth_m": depth}


def _desk_anchor(obj: Any) -> Pose2:
    """Knee-space centre on the front edge, heading into the desk."""
    box = obj.box
    length, width, _ = box.size_lwh
    aff = obj.affordance
    c = np.asarray(box.center_m[:2], dtype=np.float64)
    a = np.array([math.cos(box.yaw_rad), math.sin(box.yaw_rad)])
    front = np.array([a[1], -a[0]])
    # Knee space: between the left legs and the pedestal (on the right end, local +x).
    leg = 0.05
    left = -length / 2 + leg
    right = left + float(aff.get("knee_width_m", length - 2 * leg))
    mid = (left + right) / 2.0
    p = c + mid * a + (width / 2.0) * front
    return Pose2(float(p[0]), float(p[1]), math.atan2(-front[1], -front[0]))


def _bed_anchor(obj: Any, chair: ChairConfig) -> Pose2:
    """Parking pose of the footprint centre beside the free side, heading to the headboard."""
    box = obj.box
    _, width, _ = box.size_lwh
    c = np.asarray(box.center_m[:2], dtype=np.float64)
    a = np.array([math.cos(box.yaw_rad), math.sin(box.yaw_rad)])  # toward the headboard
    left = np.array([-a[1], a[0]])
    side = obj.affordance.get("free_side", "right")
    n = left if side == "left" else -left
    p = c + (width / 2.0 + chair.side_margin_m + chair.width_m / 2.0) * n
    return Pose2(float(p[0]), float(p[1]), math.atan2(a[1], a[0]))


def build_world(scene: Any, chair: ChairConfig, dock_insert_m: float = 0.30) -> SimWorld:
    """Reduce a drivers.synthetic Scene to floor obstacles and target ground truth.

    A door's leaf is an obstacle when the scene has one (closed or ajar; `world_for` removes
    it from an open door's scene); the door's truth gets its `state` and `clear_width_m`, and
    its anchor is the centre of the passage an ajar leaf leaves.

    Args:
        scene: a drivers.synthetic.mesh.Scene.
        chair: the chair (for the bed's parking pose and the desk's docking pose).
        dock_insert_m: how far the chair's front goes under the desk when docked, metres.

    Returns:
        The world.
    """
    low = [slice_mesh(scene.room.vertices, scene.room.triangles, *LOW_BAND_M)]
    high = [slice_mesh(scene.room.vertices, scene.room.triangles, *HIGH_BAND_M)]
    frame: list[np.ndarray] = []
    objects: list[TruthObject] = []
    for obj in scene.objects:
        box = obj.box
        aff = dict(obj.affordance)
        if obj.label == "door":
            jambs, anchor, extra = _door_parts(obj)
            frame += jambs
            aff.update(extra)
            for j in jambs:
                low.append(polygon_edges(j))
                high.append(polygon_edges(j))
            if aff.get("leaf", True):  # closed or ajar: the leaf stands in the world
                tri = obj.mesh.triangles[door_leaf_mask(obj)]
                low.append(slice_mesh(obj.mesh.vertices, tri, *LOW_BAND_M))
                high.append(slice_mesh(obj.mesh.vertices, tri, *HIGH_BAND_M))
            state, clear = door_state(aff)
            aff.update(state=state, clear_width_m=clear)
            # The passage an ajar leaf leaves is beside it: that is where the user aims.
            off = passage_offset_m(aff)
            anchor = Pose2(
                anchor.x + off * math.cos(box.yaw_rad),
                anchor.y + off * math.sin(box.yaw_rad),
                anchor.yaw,
            )
            goal = anchor
        else:
            low.append(slice_mesh(obj.mesh.vertices, obj.mesh.triangles, *LOW_BAND_M))
            high.append(slice_mesh(obj.mesh.vertices, obj.mesh.triangles, *HIGH_BAND_M))
            if obj.label == "desk":
                anchor = _desk_anchor(obj)
                goal = anchor.forward(dock_insert_m - chair.front_m)
            elif obj.label == "bed":
                anchor = _bed_anchor(obj, chair)
                goal = anchor.forward(-chair.centre_offset_m)
            else:
                continue
        objects.append(
            TruthObject(
                obj.label,
                obj.instance_id,
                (float(box.center_m[0]), float(box.center_m[1])),
                tuple(float(x) for x in box.size_lwh),  # type: ignore[arg-type]
                float(box.yaw_rad),
                aff,
                anchor,
                goal,
            )
        )
    lo = np.concatenate([s for s in low if s.size]) if low else np.zeros((0, 2, 2))
    hi = np.concatenate([s for s in high if s.size]) if high else np.zeros((0, 2, 2))
    allp = np.concatenate([lo.reshape(-1, 2), hi.reshape(-1, 2)])
    bounds = (
        float(allp[:, 0].min()),
        float(allp[:, 0].max()),
        float(allp[:, 1].min()),
        float(allp[:, 1].max()),
    )
    log.info(
        "event=world_built scene=%s low_segments=%d high_segments=%d",
        scene.name,
        lo.shape[0],
        hi.shape[0],
    )
    return SimWorld(scene.name, scene, lo, hi, np.asarray(frame).reshape(-1, 4, 2), objects, bounds)


@lru_cache(maxsize=64)
def _scene_cached(name: str, params: tuple[tuple[str, Any], ...]) -> Any:
    from wheelchair_perception.drivers.synthetic.scene import build_scene

    from .sim_variants import VARIANTS, scene_params, with_variant

    if name not in VARIANTS:
        return build_scene(name, seed=0, **dict(params))
    build, variant = scene_params(name, dict(params))
    return with_variant(build_scene(name, seed=0, **build), name, variant)


def world_for(
    name: str, chair: ChairConfig, dock_insert_m: float = 0.30, **params: Any
) -> SimWorld:
    """Build (and cache) the scene `name` with `params`, reduced to a SimWorld.

    `params` may name a `variant` (and an ajar door's `leaf_open_deg`): see sim_variants. A
    door scene without one, or the 'open' variant, is the doorway without its leaf.
    """
    scene = _scene_cached(name, tuple(sorted(params.items())))
    return build_world(scene, chair, dock_insert_m)


# --------------------------------------------------------------------------------------------
# Sensors
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SimCamera:
    """The RGB-D camera's geometry for visibility and the obstacle scan.

    Attributes:
        mount: camera on the chair (base frame: optical centre x ahead of the axle, height,
            downward tilt).
        hfov_deg: horizontal field of view, degrees.
        vfov_deg: vertical field of view, degrees.
        min_range_m: nearest depth reading, metres.
        max_range_m: farthest useful reading, metres.
    """

    mount: CameraMount = field(
        default_factory=lambda: CameraMount(height_m=1.0, tilt_deg=10.0, x_m=0.45)
    )
    hfov_deg: float = 57.0
    vfov_deg: float = 43.0
    min_range_m: float = 0.5
    max_range_m: float = 4.5

    def origin(self, pose: Pose2) -> tuple[float, float]:
        """Camera position on the floor plan, world frame."""
        p = pose.to_world(np.array([[self.mount.x_m, self.mount.y_m]]))[0]
        return float(p[0]), float(p[1])


def ray_cast(
    origin: tuple[float, float], angles: np.ndarray, segments: np.ndarray, max_range: float
) -> np.ndarray:
    """Distance along each ray to the first segment (inf: none within max_range).

    Args:
        origin: (x, y), metres.
        angles: (R,) world directions, radians.
        segments: (M, 2, 2).
        max_range: metres.

    Returns:
        (R,) distances, metres.
    """
    if segments.shape[0] == 0:
        return np.full(angles.shape, np.inf)
    d = np.stack([np.cos(angles), np.sin(angles)], 1)[:, None, :]  # (R, 1, 2)
    a = segments[None, :, 0]
    e = segments[None, :, 1] - segments[None, :, 0]  # (1, M, 2)
    o = np.asarray(origin)[None, None, :]
    denom = d[..., 0] * e[..., 1] - d[..., 1] * e[..., 0]
    ao = a - o
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (ao[..., 0] * e[..., 1] - ao[..., 1] * e[..., 0]) / denom
        u = (ao[..., 0] * d[..., 1] - ao[..., 1] * d[..., 0]) / denom
    ok = (np.abs(denom) > 1e-12) & (t > 1e-9) & (u >= 0) & (u <= 1) & (t <= max_range)
    t = np.where(ok, t, np.inf)
    return np.asarray(t.min(axis=1))


def depth_scan(
    world: SimWorld,
    camera: SimCamera,
    pose: Pose2,
    rng: np.random.Generator,
    step_deg: float = 1.0,
    sigma_m: float = 0.01,
) -> np.ndarray:
    """Obstacle points a depth camera gives, reduced to two height layers (base frame).

    Rays every step_deg over the horizontal field of view hit the low-band and the high-band
    outlines; hits between min and max range become points (x, y, tag height), with range
    noise.

    Args:
        world: the world.
        camera: geometry.
        pose: the chair's pose.
        rng: noise source.
        step_deg: angular step, degrees.
        sigma_m: 1-sigma range noise, metres.

    Returns:
        (N, 3) base-frame points.
    """
    half = math.radians(camera.hfov_deg / 2)
    rel = np.arange(-half, half + 1e-9, math.radians(step_deg))
    ang = pose.yaw + rel
    o = camera.origin(pose)
    out = []
    for name, segs in (("low", world.low), ("high", world.high)):
        r = ray_cast(o, ang, segs, camera.max_range_m)
        ok = np.isfinite(r) & (r >= camera.min_range_m)
        if not np.any(ok):
            continue
        rr = r[ok] + rng.normal(0.0, sigma_m, int(ok.sum()))
        xy = np.stack([o[0] + rr * np.cos(ang[ok]), o[1] + rr * np.sin(ang[ok])], 1)
        loc = pose.to_local(xy)
        out.append(np.concatenate([loc, np.full((loc.shape[0], 1), LAYER_TAG_Z[name])], 1))
    return np.concatenate(out) if out else np.zeros((0, 3))


def _near(segments: np.ndarray, p: np.ndarray, r: float) -> np.ndarray:
    """The segments that pass within r of point p."""
    if segments.shape[0] == 0:
        return segments
    a, b = segments[:, 0], segments[:, 1]
    ab = b - a
    t = np.clip(np.sum((p - a) * ab, 1) / np.maximum(np.sum(ab * ab, 1), 1e-18), 0.0, 1.0)
    d = np.linalg.norm(a + t[:, None] * ab - p, axis=1)
    return segments[d < r]


def footprint_clearances(world: SimWorld, chair: ChairConfig, pose: Pose2) -> tuple[float, float]:
    """(clearance to anything, clearance to the door frame) of the chair at pose, metres.

    The low band is tested against the whole footprint, the high band against the footprint
    without its front knee_depth_m (what reaches under a desk). 0 = collision.
    """
    from wheelchair_perception.clients.controller.geometry import (
        footprint_polygon,
        polygon_clearance,
    )

    full = footprint_polygon(chair, pose)
    top = footprint_polygon(chair, pose, high=True)
    centre = full.mean(axis=0)
    reach = float(np.max(np.linalg.norm(full - centre, axis=1))) + 1.0
    c = min(
        polygon_clearance(full, _near(world.low, centre, reach)),
        polygon_clearance(top, _near(world.high, centre, reach)),
    )
    c = min(c, reach - 0.5)
    frame = math.inf
    if world.frame.shape[0]:
        frame = polygon_clearance(full, np.concatenate([polygon_edges(j) for j in world.frame]))
    return c, frame
