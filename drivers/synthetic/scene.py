"""Textured triangle-mesh indoor scenes (door, desk, bed, cabinet, box) with ground-truth boxes."""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from wheelchair_perception.schemas.frames import CameraIntrinsics, CameraMount

from .furniture import HEAD_THICKNESS_M, JAMB_WIDTH_M, LABELS, make_object
from .materials import MaterialLibrary
from .mesh import (
    FaceSpec,
    GroundTruthBox,
    Light,
    Mesh,
    Scene,
    SceneObject,
    cuboid,
    o3d_tensor,
    pose_matrix,
    raycasting_scene,
)

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------------------------
# Room shell
# --------------------------------------------------------------------------------------------

WALL_HEIGHT_M = 2.6
WALL_THICKNESS_M = 0.12


def _wall(
    lib: MaterialLibrary,
    p0: tuple[float, float],
    p1: tuple[float, float],
    height_m: float = WALL_HEIGHT_M,
    thickness_m: float = WALL_THICKNESS_M,
    openings: Sequence[tuple[float, float, float]] = (),
    key: str = "wall",
) -> Mesh:
    """A straight wall whose centre line runs p0 -> p1, with rectangular openings.

    Args:
        openings: (centre offset from p0 along the wall, width, height), metres.
    """
    d = np.subtract(p1, p0, dtype=np.float64)
    length = float(np.linalg.norm(d))
    yaw = math.atan2(d[1], d[0])
    spec = FaceSpec(key, 1.0)
    parts: list[Mesh] = []
    cursor = 0.0

    def piece(s0: float, s1: float, z0: float, z1: float) -> None:
        if s1 - s0 <= 1e-6 or z1 - z0 <= 1e-6:
            return
        c = np.asarray(p0) + d / length * (s0 + s1) / 2
        parts.append(
            cuboid(
                lib,
                (s1 - s0, thickness_m, z1 - z0),
                (c[0], c[1], (z0 + z1) / 2),
                default=spec,
                yaw_rad=yaw,
                uv_offset=(s0, z0),
            )
        )

    for s, w, h in sorted(openings):
        piece(cursor, s - w / 2, 0.0, height_m)
        piece(s - w / 2, s + w / 2, h, height_m)
        cursor = s + w / 2
    piece(cursor, length, 0.0, height_m)
    return Mesh.concat(parts)


def _slab(
    lib: MaterialLibrary,
    x0: float,
    x1: float,
    y0: float,
    y1: float,
    z_top: float,
    key: str,
    thickness_m: float = 0.05,
    tile_m: float = 1.0,
) -> Mesh:
    """Horizontal slab (floor or ceiling) covering [x0, x1] x [y0, y1], top face at z_top."""
    return cuboid(
        lib,
        (x1 - x0, y1 - y0, thickness_m),
        ((x0 + x1) / 2, (y0 + y1) / 2, z_top - thickness_m / 2),
        default=FaceSpec(key, tile_m),
    )


def _room_shell(
    lib: MaterialLibrary,
    length_m: float,
    width_m: float,
    door_y_m: float | None = None,
    door_outer_w_m: float = 0.0,
    door_outer_h_m: float = 0.0,
    corridor_m: float = 1.6,
    height_m: float = WALL_HEIGHT_M,
) -> Mesh:
    """Floor, ceiling and four walls of a room x in [0, L], y in [-W/2, W/2] (inner faces).

    With a door, the far wall (x = L) gets an opening centred at y = door_y_m and a short
    corridor behind it (floor, ceiling, walls) so that an open door shows something real.
    """
    t = WALL_THICKNESS_M
    L, hw = length_m, width_m / 2
    parts = [
        _slab(lib, -t, L + t, -hw - t, hw + t, 0.0, "floor"),
        _slab(lib, -t, L + t, -hw - t, hw + t, height_m + 0.05, "ceiling"),
        _wall(lib, (-t / 2, -hw - t), (-t / 2, hw + t), height_m),
        _wall(lib, (-t, -hw - t / 2), (L + t, -hw - t / 2), height_m),
        _wall(lib, (L + t, hw + t / 2), (-t, hw + t / 2), height_m),
    ]
    far = ((L + t / 2, -hw - t), (L + t / 2, hw + t))
    if door_y_m is None:
        parts.append(_wall(lib, far[0], far[1], height_m))
    else:
        s = door_y_m - (-hw - t)
        parts.append(
            _wall(lib, far[0], far[1], height_m, openings=[(s, door_outer_w_m, door_outer_h_m)])
        )
        # Corridor behind the door: 2 m wide, corridor_m deep.
        x0, x1 = L + t, L + t + corridor_m
        y0, y1 = door_y_m - 1.0, door_y_m + 1.0
        parts += [
            _slab(lib, x0, x1 + t, y0 - t, y1 + t, 0.0, "floor"),
            _slab(lib, x0, x1 + t, y0 - t, y1 + t, height_m + 0.05, "ceiling"),
            _wall(lib, (x1 + t / 2, y0 - t), (x1 + t / 2, y1 + t), height_m),
            _wall(lib, (x0, y0 - t / 2), (x1 + t, y0 - t / 2), height_m),
            _wall(lib, (x0, y1 + t / 2), (x1 + t, y1 + t / 2), height_m),
        ]
    return Mesh.concat(parts)


# --------------------------------------------------------------------------------------------
# Named scenes
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RoomLayout:
    """Where things stand in scene `room` (world frame, metres / radians); used by paths.py."""

    length_m: float = 6.0
    width_m: float = 5.0
    door_y_m: float = 1.0
    desk_xy: tuple[float, float] = (5.65, -1.4)
    bed_xy: tuple[float, float] = (2.6, 2.02)
    cabinet_xy: tuple[float, float] = (2.0, -2.27)
    box_xy: tuple[float, float] = (2.9, -1.25)
    box_yaw_rad: float = math.radians(25.0)


ROOM = RoomLayout()


def _side_clearance(
    scene_meshes: Sequence[Mesh],
    obj: SceneObject,
    side_sign: int,
    max_m: float = 10.0,
) -> float:
    """Free horizontal distance from one long side of an object's box to the nearest geometry.

    Casts horizontal rays outward from the side face (local ±y) at several points along the
    length and several heights (0.05 .. 1.0 m); returns the smallest hit distance (max_m if
    nothing is hit).
    """
    rc = raycasting_scene(scene_meshes)
    length, w, _ = obj.box.size_lwh
    rot = pose_matrix(0, 0, obj.box.yaw_rad)[:3, :3]
    c = np.asarray(obj.box.center_m)
    rays = []
    for s in np.linspace(-0.45, 0.45, 7) * length:
        for z in (0.05, 0.2, 0.4, 0.7, 1.0):
            o = c[:2] + (rot[:2, :2] @ [s, side_sign * (w / 2 + 1e-3)])
            dvec = rot[:2, :2] @ [0.0, float(side_sign)]
            rays.append([o[0], o[1], z, dvec[0], dvec[1], 0.0])
    hits = rc.cast_rays(o3d_tensor(np.asarray(rays, np.float32)))["t_hit"].numpy()
    return float(min(max_m, np.min(hits)))


def _fill_bed_free_side(scene: Scene, min_free_m: float = 0.10) -> None:
    """Compute the bed's free-side ground truth from its surroundings (in place).

    free_side is the long side with more clear floor, named as seen from the foot of the bed
    looking toward the headboard ('left' = the bed's local +y side); 'none' when neither side
    has min_free_m of clear floor. free_space_m is that side's clear width.
    """
    for bed in (o for o in scene.objects if o.label == "bed"):
        others = [scene.room] + [o.mesh for o in scene.objects if o is not bed]
        left = _side_clearance(others, bed, +1)
        right = _side_clearance(others, bed, -1)
        side = "left" if left >= right else "right"
        best = max(left, right)
        if best < min_free_m:
            side = "none"
        bed.affordance.update(
            free_side=side,
            free_space_m=float(best if side != "none" else 0.0),
            free_left_m=float(left),
            free_right_m=float(right),
        )


def _finish(scene: Scene) -> Scene:
    _fill_bed_free_side(scene)
    n_tri = scene.room.n_triangles + sum(o.mesh.n_triangles for o in scene.objects)
    log.info(
        "event=scene_built name=%s objects=%s triangles=%d materials=%d",
        scene.name,
        ",".join(o.label for o in scene.objects),
        n_tri,
        len(scene.materials),
    )
    return scene


def _scene_room(
    lib: MaterialLibrary,
    seed: int,
    door_width_m: float = 0.90,
    door_open_deg: float = 0.0,
    pedestal: bool = True,
) -> Scene:
    r = ROOM
    outer_w = door_width_m + 2 * JAMB_WIDTH_M
    room = _room_shell(lib, r.length_m, r.width_m, r.door_y_m, outer_w, 2.0 + HEAD_THICKNESS_M)
    door = make_object(
        lib,
        "door",
        1,
        r.length_m + WALL_THICKNESS_M / 2,
        r.door_y_m,
        -math.pi / 2,
        opening_width_m=door_width_m,
        open_angle_deg=door_open_deg,
    )
    objects = [
        door,
        make_object(lib, "desk", 2, *r.desk_xy, -math.pi / 2, pedestal=pedestal),
        make_object(lib, "bed", 3, *r.bed_xy, 0.0),
        make_object(lib, "cabinet", 4, *r.cabinet_xy, math.pi),
        make_object(lib, "box", 5, *r.box_xy, r.box_yaw_rad),
    ]
    light = Light((3.0, 0.0, 2.5))
    return Scene("room", room, objects, lib, light, start_pose=(1.0, 0.0, 0.0))


def _scene_door(
    lib: MaterialLibrary,
    seed: int,
    opening_width_m: float = 0.90,
    open_angle_deg: float = 0.0,
    height_m: float = 2.0,
    distance_m: float = 4.0,
) -> Scene:
    """Door centred in the far wall of an empty 5 m wide room, `distance_m` ahead of the start."""
    L = distance_m + 1.0
    outer_w = opening_width_m + 2 * JAMB_WIDTH_M
    room = _room_shell(lib, L, 5.0, 0.0, outer_w, height_m + HEAD_THICKNESS_M)
    door = make_object(
        lib,
        "door",
        1,
        L + WALL_THICKNESS_M / 2,
        0.0,
        -math.pi / 2,
        opening_width_m=opening_width_m,
        open_angle_deg=open_angle_deg,
        height_m=height_m,
    )
    return Scene("door", room, [door], lib, Light((L / 2, 0.0, 2.5)), start_pose=(1.0, 0.0, 0.0))


def _scene_desk(
    lib: MaterialLibrary,
    seed: int,
    distance_m: float = 3.0,
    pedestal: bool = True,
    top_height_m: float = 0.74,
) -> Scene:
    """Desk against the far wall of an empty room, its front `distance_m` ahead of the start."""
    L = 1.0 + distance_m + 0.6 + 0.05
    room = _room_shell(lib, L, 5.0)
    desk = make_object(
        lib, "desk", 1, L - 0.35, 0.0, -math.pi / 2, pedestal=pedestal, top_height_m=top_height_m
    )
    return Scene("desk", room, [desk], lib, Light((L / 2, 0.0, 2.5)), start_pose=(1.0, 0.0, 0.0))


def _scene_bed(
    lib: MaterialLibrary, seed: int, against: str = "left", distance_m: float = 3.0
) -> Scene:
    """Bed, headboard against the far wall, foot `distance_m` ahead of the start.

    against: which side wall the bed's long side touches, as seen from its foot: 'left',
    'right' or 'none' (centred, both sides free).
    """
    if against not in ("left", "right", "none"):
        raise ValueError(f"against={against!r}: expected 'left', 'right' or 'none'")
    L, W = 1.0 + distance_m + 2.0, 5.0
    room = _room_shell(lib, L, W)
    y = {"left": W / 2 - 0.45 - 0.02, "right": -(W / 2 - 0.45 - 0.02), "none": 0.0}[against]
    bed = make_object(lib, "bed", 1, L - 1.0, y, 0.0)
    return Scene("bed", room, [bed], lib, Light((L / 2, 0.0, 2.5)), start_pose=(1.0, 0.0, 0.0))


def _scene_flat_wall(lib: MaterialLibrary, seed: int, distance_m: float = 2.0) -> Scene:
    """A single 20 m x 6 m wall perpendicular to the chair's +x axis at x = distance_m."""
    wall = cuboid(
        lib, (0.1, 20.0, 6.0), (distance_m + 0.05, 0.0, 1.0), default=FaceSpec("wall", 1.0)
    )
    scene = Scene("flat_wall", wall, [], lib, Light((0.0, 0.0, 2.0)), start_pose=(0.0, 0.0, 0.0))
    scene.metadata["distance_m"] = float(distance_m)
    return scene


_SCENES: dict[str, Callable[..., Scene]] = {
    "room": _scene_room,
    "door": _scene_door,
    "desk": _scene_desk,
    "bed": _scene_bed,
    "flat_wall": _scene_flat_wall,
}
SCENE_NAMES: tuple[str, ...] = tuple(_SCENES)


def build_scene(name: str = "room", seed: int = 0, **params: Any) -> Scene:
    """Build a named scene.

    Args:
        name: "room" (6 x 5 m room: door in the far wall, desk, bed, cabinet, box), "door",
            "desk", "bed" (one target object in an empty room) or "flat_wall".
        seed: varies the procedural (floor / wall) noise; photos and layout are fixed.
        **params: scene parameters. room: door_width_m, door_open_deg, pedestal. door:
            opening_width_m (0.7..1.4), open_angle_deg (0..90), height_m, distance_m. desk:
            distance_m, pedestal, top_height_m. bed: against ('left'/'right'/'none'),
            distance_m. flat_wall: distance_m.

    Returns:
        The scene; its `metadata` records the parameters.
    """
    if name not in _SCENES:
        raise ValueError(f"scene {name!r}: expected one of {list(_SCENES)}")
    lib = MaterialLibrary(seed=seed)
    scene = _SCENES[name](lib, seed, **params)
    scene.metadata.update(name=name, seed=seed, params=dict(params))
    return _finish(scene)


# --------------------------------------------------------------------------------------------
# Single-object scenes for the 3D benchmark
# --------------------------------------------------------------------------------------------


def yaw_world_from_camera(yaw_deg: float, chair_yaw_rad: float = 0.0) -> float:
    """World heading (rad) of a length axis that has camera yaw `yaw_deg` for a chair at yaw.

    The camera's horizontal right axis is the chair's -y, i.e. world heading chair_yaw - 90°.
    """
    return chair_yaw_rad - math.pi / 2 + math.radians(yaw_deg)


def _nearest_corner_distance(box: GroundTruthBox, camera_xyz: np.ndarray) -> float:
    return float(np.min(np.linalg.norm(box.corners() - camera_xyz, axis=1)))


def single_object_scene(
    label: str,
    distance_m: float,
    yaw_deg: float,
    occlusion: float = 0.0,
    seed: int = 0,
    *,
    mount: CameraMount | None = None,
    intrinsics: CameraIntrinsics | None = None,
    back_wall_gap_m: float | None = 1.0,
    **params: Any,
) -> Scene:
    """One object straight ahead of a chair at the world origin (camera looking along +x).

    The object's centre lies on the world x axis, placed so that the ground-truth distance_m
    (camera optical centre to the nearest box corner) equals `distance_m`, with ground-truth
    yaw_deg = `yaw_deg`. A floor, and a wall `back_wall_gap_m` behind the object, complete the
    view; a door also gets its own wall. With occlusion > 0 a neutral grey box standing on the
    floor between camera and object hides about that fraction of the object's pixels (from the
    left or right, chosen by seed); the achieved fraction is measured and stored in
    `scene.metadata["occlusion_achieved"]`.

    Args:
        label: one of LABELS.
        distance_m: camera-to-nearest-corner distance, metres (> 0.3).
        yaw_deg: heading of the object's length axis relative to the camera's right axis, CCW
            seen from above, degrees.
        occlusion: fraction of the object's pixels to hide, 0..0.9.
        seed: chooses the occluder side and the procedural noise.
        mount: camera mount the scene is meant for (default CameraMount()).
        intrinsics: camera intrinsics used to size the occluder (default Kinect v1 640x480).
        back_wall_gap_m: gap between the object's far extent and a background wall (None: no
            wall).
        **params: object builder parameters (e.g. opening_width_m for a door).

    Returns:
        The scene; chair start_pose = (0, 0, 0).
    """
    if label not in LABELS:
        raise ValueError(f"label={label!r}: expected one of {sorted(LABELS)}")
    if not 0.0 <= occlusion <= 0.9:
        raise ValueError(f"occlusion={occlusion}: expected 0..0.9")
    mount = mount or CameraMount()
    intrinsics = intrinsics or CameraIntrinsics.kinect_v1()
    cam = mount.camera_to_base()[:3, 3]
    lib = MaterialLibrary(seed=seed)
    yaw_w = yaw_world_from_camera(yaw_deg)
    probe = make_object(lib, label, 1, 0.0, 0.0, yaw_w, **params)
    length, w, h = probe.box.size_lwh

    def box_at(x: float) -> GroundTruthBox:
        return GroundTruthBox((x, 0.0, h / 2), (length, w, h), yaw_w)

    # Start where the whole box is ahead of the camera: from there on the nearest-corner
    # distance grows monotonically with x.
    lo = float(cam[0] + 0.05 - (box_at(0.0).corners()[:, 0].min()))
    hi = lo + 60.0
    nearest = _nearest_corner_distance(box_at(lo), cam)
    if nearest > distance_m:
        raise ValueError(
            f"distance_m={distance_m}: a {label} at yaw {yaw_deg} deg cannot be that close to a "
            f"camera {cam[2]:.2f} m high (nearest possible {nearest:.2f} m)"
        )
    for _ in range(60):
        mid = (lo + hi) / 2
        if _nearest_corner_distance(box_at(mid), cam) < distance_m:
            lo = mid
        else:
            hi = mid
    x_c = (lo + hi) / 2
    target = make_object(lib, label, 1, x_c, 0.0, yaw_w, **params)
    corners = target.box.corners()
    far_x = float(corners[:, 0].max())
    parts = [_slab(lib, -5.0, far_x + 8.0, -12.0, 12.0, 0.0, "floor")]
    if label == "door":
        wt = target.affordance["wall_thickness_m"]
        lw = length
        # The door's wall runs along its length axis; centre line through the box centre.
        ax = np.array([math.cos(yaw_w), math.sin(yaw_w)])
        p0 = np.array([x_c, 0.0]) - ax * 3.0
        p1 = np.array([x_c, 0.0]) + ax * 3.0
        parts.append(
            _wall(lib, (p0[0], p0[1]), (p1[0], p1[1]), thickness_m=wt, openings=[(3.0, lw, h)])
        )
    if back_wall_gap_m is not None:
        xb = far_x + back_wall_gap_m + (1.5 if label == "door" else 0.0)
        parts.append(
            cuboid(
                lib,
                (0.1, 24.0, WALL_HEIGHT_M),
                (xb + 0.05, 0.0, WALL_HEIGHT_M / 2),
                default=FaceSpec("wall", 1.0),
            )
        )
    room = Mesh.concat(parts)
    objects = [target]
    light = Light((-0.5, 1.5, 2.6), ambient=0.5, diffuse=0.6)
    scene = Scene(f"single_{label}", room, objects, lib, light, start_pose=(0.0, 0.0, 0.0))
    scene.metadata.update(
        name=scene.name,
        seed=seed,
        label=label,
        distance_m=float(distance_m),
        yaw_deg=float(yaw_deg),
        occlusion_requested=float(occlusion),
        occlusion_achieved=0.0,
        params=dict(params),
    )
    if occlusion > 0.0:
        occ = _fit_occluder(lib, target, occlusion, seed, mount, intrinsics)
        scene.objects.append(occ[0])
        scene.metadata["occlusion_achieved"] = occ[1]
    return _finish(scene)


def _fit_occluder(
    lib: MaterialLibrary,
    target: SceneObject,
    fraction: float,
    seed: int,
    mount: CameraMount,
    intrinsics: CameraIntrinsics,
) -> tuple[SceneObject, float]:
    """A grey box between camera and target hiding about `fraction` of the target's pixels.

    The box stands on the floor, tall enough to cover the target's full image height, and
    covers it from one side; its inner edge is found by bisection on the rasterized silhouettes.
    """
    T_wc = mount.camera_to_base()  # chair at the origin: world = base
    T_cw = np.linalg.inv(T_wc)
    cam = T_wc[:3, 3]
    K = intrinsics.matrix()
    # The target's silhouette when rendered alone (the renderer that later measures it).
    from .render import Renderer

    alone = Scene("alone", Mesh.empty(), [target], lib, Light())
    res = Renderer(alone, intrinsics=intrinsics, mount=mount, noise=None).render((0.0, 0.0, 0.0))
    hit = res.instance_ids == target.instance_id
    n_alone = int(hit.sum())
    if n_alone == 0:
        raise ValueError("occlusion requested but the object is not in view")
    rows, cols = np.nonzero(hit)
    r0, c0 = int(rows.min()), int(cols.min())
    hit_crop = hit[r0 : int(rows.max()) + 1, c0 : int(cols.max()) + 1]
    corners = target.box.corners()
    near_x = float(min(corners[:, 0].min(), target.mesh.vertices[:, 0].min()))
    thick = 0.10
    x_front = max(0.65, 0.5 * (near_x - cam[0]) + cam[0] - thick / 2)
    x_front = min(x_front, near_x - thick - 0.05)
    if x_front - cam[0] < 0.3:
        raise ValueError(f"object too close for an occluder (nearest corner at x={near_x:.2f} m)")
    # Heights: cover up to the target's topmost corner as seen from the camera.
    top = corners[corners[:, 2] >= corners[:, 2].max() - 1e-9]
    scale = (x_front - cam[0]) / (top[:, 0] - cam[0])
    height = float(np.max(cam[2] + (top[:, 2] - cam[2]) * scale)) + 0.05
    height = max(height, 0.1)
    # Lateral extent of the target as seen at the occluder's distance.
    lat = (corners[:, 1] - cam[1]) * (x_front - cam[0]) / (corners[:, 0] - cam[0]) + cam[1]
    y_min, y_max = float(lat.min()) - 0.3, float(lat.max()) + 0.3
    from_left = bool(np.random.default_rng([seed, 11]).integers(2))

    def slab(edge: float) -> tuple[float, float]:
        # Occluder spans [edge, y_max] when it covers from the left (+y), else [y_min, edge].
        return (edge, y_max + 0.2) if from_left else (y_min - 0.2, edge)

    def covered(edge: float) -> float:
        y0, y1 = slab(edge)
        if y1 - y0 <= 1e-4:
            return 0.0
        xs = [x_front, x_front + thick]
        pts = np.array([[x, y, z] for x in xs for y in (y0, y1) for z in (0.0, height)])
        pc = pts @ T_cw[:3, :3].T + T_cw[:3, 3]
        px = pc @ K.T
        px = px[:, :2] / px[:, 2:3] - [c0, r0]  # in the crop around the object's pixels
        hull = cv2.convexHull(np.round(px * 16).astype(np.int32))
        mask = np.zeros(hit_crop.shape, np.uint8)
        cv2.fillConvexPoly(mask, hull, 1, lineType=cv2.LINE_8, shift=4)
        return float(np.count_nonzero(mask.view(bool) & hit_crop)) / n_alone

    lo, hi = (y_max, y_min) if from_left else (y_min, y_max)  # covered(lo) = 0, covered(hi) = 1
    for _ in range(40):
        mid = (lo + hi) / 2
        if covered(mid) < fraction:
            lo = mid
        else:
            hi = mid
    edge = hi
    y0, y1 = slab(edge)
    ext = y1 - y0
    mesh = cuboid(
        lib,
        (thick, ext, height),
        (x_front + thick / 2, (y0 + y1) / 2, height / 2),
        default=FaceSpec("neutral", 1.0),
        skip=("bottom",),
    )
    center = (x_front + thick / 2, (y0 + y1) / 2, height / 2)
    box = (
        GroundTruthBox(center, (ext, thick, height), math.pi / 2)
        if ext >= thick
        else GroundTruthBox(center, (thick, ext, height), 0.0)
    )
    occ = SceneObject("occluder", 2, mesh, box, {})
    achieved = covered(edge)
    log.info(
        "event=occluder_fitted requested=%.3f achieved=%.3f side=%s",
        fraction,
        achieved,
        "left" if from_left else "right",
    )
    return occ, achieved
