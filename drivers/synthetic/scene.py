"""Indoor scenes of textured meshes: the room shell, the named room layouts and build_scene."""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from .furniture import HEAD_THICKNESS_M, JAMB_WIDTH_M, make_object
from .materials import MaterialLibrary
from .mesh import (
    FaceSpec,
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
    lib: MaterialLibrary,
    seed: int,
    against: str = "left",
    distance_m: float = 3.0,
    **bed_params: Any,
) -> Scene:
    """Bed, headboard against the far wall, foot `distance_m` ahead of the start.

    against: which side wall the bed's long side touches, as seen from its foot: 'left',
    'right' or 'none' (centred, both sides free).
    **bed_params: passed to the bed builder (furniture._bed): cover ('printed' / 'plain'),
    mattress_top_m, ...
    """
    if against not in ("left", "right", "none"):
        raise ValueError(f"against={against!r}: expected 'left', 'right' or 'none'")
    L, W = 1.0 + distance_m + 2.0, 5.0
    room = _room_shell(lib, L, W)
    y = {"left": W / 2 - 0.45 - 0.02, "right": -(W / 2 - 0.45 - 0.02), "none": 0.0}[against]
    bed = make_object(lib, "bed", 1, L - 1.0, y, 0.0, **bed_params)
    return Scene("bed", room, [bed], lib, Light((L / 2, 0.0, 2.5)), start_pose=(1.0, 0.0, 0.0))


def _scene_flat_wall(lib: MaterialLibrary, seed: int, distance_m: float = 2.0) -> Scene:
    """A single 20 m x 6 m wall perpendicular to the chair's +x axis at x = distance_m."""
    wall = cuboid(
        lib, (0.1, 20.0, 6.0), (distance_m + 0.05, 0.0, 1.0), default=FaceSpec("wall", 1.0)
    )
    scene = Scene("flat_wall", wall, [], lib, Light((0.0, 0.0, 2.0)), start_pose=(0.0, 0.0, 0.0))
    scene.metadata["distance_m"] = float(distance_m)
    return scene


def _scene_clutter(
    lib: MaterialLibrary,
    seed: int,
    label: str = "cabinet",
    distance_m: float = 2.0,
    yaw_deg: float = 20.0,
    **params: Any,
) -> Scene:
    """One object in front of clutter (clutter.clutter_scene; it builds its own materials)."""
    from .clutter import clutter_scene

    return clutter_scene(label, distance_m, yaw_deg, seed, **params)


_SCENES: dict[str, Callable[..., Scene]] = {
    "room": _scene_room,
    "door": _scene_door,
    "desk": _scene_desk,
    "bed": _scene_bed,
    "flat_wall": _scene_flat_wall,
    "clutter": _scene_clutter,
}
SCENE_NAMES: tuple[str, ...] = tuple(_SCENES)


def build_scene(name: str = "room", seed: int = 0, **params: Any) -> Scene:
    """Build a named scene.

    Args:
        name: "room" (6 x 5 m room: door in the far wall, desk, bed, cabinet, box), "door",
            "desk", "bed" (one target object in an empty room), "flat_wall" or "clutter"
            (one object before shelves, furniture, plants, people and a wall 0.3-1 m behind).
        seed: varies the procedural (floor / wall) noise; photos and layout are fixed.
        **params: scene parameters. room: door_width_m, door_open_deg, pedestal. door:
            opening_width_m (0.7..1.4), open_angle_deg (0..90), height_m, distance_m. desk:
            distance_m, pedestal, top_height_m. bed: against ('left'/'right'/'none'),
            distance_m, cover ('printed'/'plain'), mattress_top_m. flat_wall: distance_m.
            clutter: label, distance_m, yaw_deg, wall_gap_m, people, mount, intrinsics
            (clutter.clutter_scene).

    Returns:
        The scene; its `metadata` records the parameters.
    """
    if name not in _SCENES:
        raise ValueError(f"scene {name!r}: expected one of {list(_SCENES)}")
    lib = MaterialLibrary(seed=seed)
    scene = _SCENES[name](lib, seed, **params)
    scene.metadata.update(name=name, seed=seed, params=dict(params))
    return _finish(scene)
