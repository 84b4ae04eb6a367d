"""Clutter for the single-object scenes: shelves with boxes, a bench, plants, people, furniture.

Real frames show objects in front of furniture, beside people and plants, with a wall close
behind; the 3D stage must not take any of it for the object. `clutter_scene` builds a
single-object scene (single.py: the object's ground truth is exactly the same) with a wall
0.3-1 m behind the object and clutter behind and beside it. Every clutter piece stays clear of
the object: either wholly behind it (farther than its far extent plus a margin) or beside it
(its horizontal bearing from the camera apart from the object's by a margin), so clutter never
overlaps the object and never hides it. The clutter is static geometry (instance id 0, like the
room); what was placed is listed in ``scene.metadata["clutter"]``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from wheelchair_perception.schemas.frames import CameraIntrinsics, CameraMount

from .materials import MaterialLibrary
from .mesh import FaceSpec, GroundTruthBox, Mesh, Scene, cuboid, pose_matrix
from .scene import _finish, log
from .single import single_object_scene

#: Clear floor kept around the object's footprint, metres.
MARGIN_M = 0.15
#: Bearing (seen from above) kept between a piece beside the object and the object, degrees.
BEARING_MARGIN_DEG = 2.0


@dataclass(frozen=True)
class Piece:
    """One placed clutter piece: kind, mesh (world frame) and its footprint box."""

    kind: str
    mesh: Mesh
    box: GroundTruthBox

    def footprint(self, grow_m: float = 0.0) -> np.ndarray:
        """(4, 2) float32 corners of the footprint seen from above, grown by grow_m."""
        ln, wd, _ = self.box.size_lwh
        return _rect(self.box.center_m[:2], ln + 2 * grow_m, wd + 2 * grow_m, self.box.yaw_rad)


def _rect(c: Any, length: float, width: float, yaw: float) -> np.ndarray:
    ca, sa = math.cos(yaw), math.sin(yaw)
    local = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], np.float64) * [length / 2, width / 2]
    rot = np.array([[ca, -sa], [sa, ca]])
    return (local @ rot.T + np.asarray(c, np.float64)[:2]).astype(np.float32)


# --------------------------------------------------------------------------------------------
# Meshes
# --------------------------------------------------------------------------------------------


def _icosphere() -> tuple[np.ndarray, np.ndarray]:
    """Unit icosahedron subdivided once: (42, 3) vertices, (80, 3) triangles (outward CCW)."""
    p = (1 + 5**0.5) / 2
    v = [
        [-1, p, 0],
        [1, p, 0],
        [-1, -p, 0],
        [1, -p, 0],
        [0, -1, p],
        [0, 1, p],
        [0, -1, -p],
        [0, 1, -p],
        [p, 0, -1],
        [p, 0, 1],
        [-p, 0, -1],
        [-p, 0, 1],
    ]
    f = [
        [0, 11, 5],
        [0, 5, 1],
        [0, 1, 7],
        [0, 7, 10],
        [0, 10, 11],
        [1, 5, 9],
        [5, 11, 4],
        [11, 10, 2],
        [10, 7, 6],
        [7, 1, 8],
        [3, 9, 4],
        [3, 4, 2],
        [3, 2, 6],
        [3, 6, 8],
        [3, 8, 9],
        [4, 9, 5],
        [2, 4, 11],
        [6, 2, 10],
        [8, 6, 7],
        [9, 8, 1],
    ]
    verts = [np.asarray(x, np.float64) / np.linalg.norm(x) for x in v]
    mid: dict[tuple[int, int], int] = {}

    def m(a: int, b: int) -> int:
        key = (min(a, b), max(a, b))
        if key not in mid:
            c = verts[a] + verts[b]
            verts.append(c / np.linalg.norm(c))
            mid[key] = len(verts) - 1
        return mid[key]

    tris = []
    for a, b, c in f:
        ab, bc, ca = m(a, b), m(b, c), m(c, a)
        tris += [[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]
    return np.asarray(verts), np.asarray(tris, np.int32)


def blob(
    lib: MaterialLibrary,
    key: str,
    center: tuple[float, float, float],
    radii: tuple[float, float, float],
    rng: np.random.Generator,
    jitter: float = 0.2,
    tile_m: float = 0.25,
) -> Mesh:
    """An irregular closed blob (a jittered icosphere): leaves, a head.

    Args:
        key: PROCEDURAL or TEXTURES material key.
        center: world centre, metres.
        radii: semi-axes, metres.
        jitter: relative radial jitter of each vertex.
        tile_m: texture repeat, metres (planar mapping per triangle).
    """
    v, t = _icosphere()
    v = v * (1.0 + jitter * rng.uniform(-1.0, 1.0, size=(v.shape[0], 1))) * np.asarray(radii)
    v = v + np.asarray(center)
    p = v[t]  # (T, 3, 3)
    uvs = np.stack([(p[..., 0] + p[..., 1]) / tile_m, -p[..., 2] / tile_m], axis=-1)
    n = t.shape[0]
    return Mesh(
        v,
        t,
        uvs.astype(np.float32),
        np.full(n, lib.get(key), np.int32),
        np.full(n, lib.size_px / tile_m, np.float32),
    )


def _box(
    lib: MaterialLibrary,
    size: Any,
    center: Any,
    key: str,
    tile: float | None = 0.5,
    yaw: float = 0.0,
    faces: dict[str, FaceSpec] | None = None,
) -> Mesh:
    return cuboid(lib, size, center, faces=faces, default=FaceSpec(key, tile), yaw_rad=yaw)


def _placed(mesh: Mesh, x: float, y: float, yaw: float) -> Mesh:
    return mesh.transformed(pose_matrix(x, y, yaw))


def shelf_with_boxes(
    lib: MaterialLibrary, rng: np.random.Generator, textured: bool
) -> tuple[Mesh, tuple[float, float, float]]:
    """A shelf unit (sides, boards, back panel) with boxes on its boards, local frame."""
    w, d, h = float(rng.uniform(0.8, 1.2)), 0.32, float(rng.uniform(1.5, 1.9))
    key = "wood" if textured else "shelf"
    t = 0.02
    parts = [_box(lib, (t, d, h), (sx * (w - t) / 2, 0, h / 2), key) for sx in (-1, 1)]
    back = {"front": FaceSpec("clutter_board", 0.6)} if textured else None
    parts.append(_box(lib, (w, t, h), (0, d / 2 - t / 2, h / 2), key, faces=back))
    n_boards = 4
    for k in range(n_boards):
        z = 0.05 + k * (h - 0.1) / (n_boards - 1)
        parts.append(_box(lib, (w - 2 * t, d - t, t), (0, -t / 2, z), key))
        if k == n_boards - 1:
            continue
        x = -w / 2 + t + 0.02
        room = (h - 0.1) / (n_boards - 1) - 0.05
        while True:
            bw = float(rng.uniform(0.08, 0.3))
            if x + bw > w / 2 - t - 0.02:
                break
            bh = float(rng.uniform(0.1, min(0.35, room)))
            bd = float(rng.uniform(0.12, d - 0.06))
            kind = rng.choice(
                ["clutter_books", "clutter_print", "clutter_clock", "cardboard", "dark_plastic"]
            )
            spec = FaceSpec(str(kind), None if str(kind).startswith("clutter_") else 0.3)
            parts.append(
                cuboid(
                    lib,
                    (bw, bd, bh),
                    (x + bw / 2, -d / 2 + bd / 2 + 0.01, z + t / 2 + bh / 2),
                    default=FaceSpec("cardboard", 0.3),
                    faces={"front": spec},
                )
            )
            x += bw + float(rng.uniform(0.0, 0.08))
    return Mesh.concat(parts), (w, d, h)


def bench(
    lib: MaterialLibrary, rng: np.random.Generator, textured: bool
) -> tuple[Mesh, tuple[float, float, float]]:
    """A bench: seat (a printed cushion when textured) on four legs, local frame."""
    w, d, h = float(rng.uniform(1.0, 1.5)), 0.42, 0.45
    seat = {"top": FaceSpec("clutter_print")} if textured else None
    parts = [_box(lib, (w, d, 0.06), (0, 0, h - 0.03), "wood", faces=seat)]
    for sx in (-1, 1):
        for sy in (-1, 1):
            parts.append(
                _box(
                    lib,
                    (0.05, 0.05, h - 0.06),
                    (sx * (w / 2 - 0.05), sy * (d / 2 - 0.05), (h - 0.06) / 2),
                    "metal",
                    0.3,
                )
            )
    return Mesh.concat(parts), (w, d, h)


def plant(
    lib: MaterialLibrary, rng: np.random.Generator, textured: bool
) -> tuple[Mesh, tuple[float, float, float]]:
    """A pot with a stem and leafy blobs (irregular), local frame."""
    pot = float(rng.uniform(0.22, 0.35))
    ph = pot * 1.1
    top = float(rng.uniform(0.9, 1.5))
    parts = [_box(lib, (pot, pot, ph), (0, 0, ph / 2), "pot", 0.3)]
    parts.append(_box(lib, (0.03, 0.03, top - ph), (0, 0, (top + ph) / 2), "wood", 0.3))
    r_max = 0.0
    for _ in range(int(rng.integers(4, 8))):
        r = float(rng.uniform(0.1, 0.22))
        c = (
            float(rng.uniform(-0.15, 0.15)),
            float(rng.uniform(-0.15, 0.15)),
            float(rng.uniform(ph + 0.3, top)),
        )
        parts.append(blob(lib, "leaf", c, (r, r, 0.7 * r), rng, jitter=0.35, tile_m=0.15))
        r_max = max(r_max, abs(c[0]) + r, abs(c[1]) + r)
    side = 2 * max(r_max * 1.35, pot / 2)
    return Mesh.concat(parts), (side, side, top + 0.25)


def person(
    lib: MaterialLibrary, rng: np.random.Generator, textured: bool
) -> tuple[Mesh, tuple[float, float, float]]:
    """A person standing: two legs, torso, two arms (swung at the shoulder), head, local frame.

    Faces local -y (the front); legs apart, arms hanging with a random swing.
    """
    height = float(rng.uniform(1.6, 1.9))
    s = height / 1.75
    leg_h, torso_h, head_r = 0.85 * s, 0.6 * s, 0.11 * s
    hip_w, torso_d = 0.34 * s, 0.22 * s
    trousers = str(rng.choice(["denim", "dark_fabric"]))
    shirt = str(rng.choice(["shirt", "dark_fabric", "shirt"]))
    if textured:
        shirt = "clutter_print"
    parts = []
    for sx in (-1, 1):
        stride = math.radians(float(rng.uniform(-12, 12)))
        leg = _box(lib, (0.14 * s, 0.16 * s, leg_h), (0, 0, -leg_h / 2), trousers, 0.3)
        parts.append(leg.transformed(_hinge(sx * hip_w / 4, 0, leg_h, stride)))
    torso = {"front": FaceSpec(shirt)} if shirt.startswith("clutter_") else None
    parts.append(
        _box(
            lib,
            (hip_w + 0.04 * s, torso_d, torso_h),
            (0, 0, leg_h + torso_h / 2),
            "shirt" if torso else shirt,
            0.3,
            faces=torso,
        )
    )
    shoulder = leg_h + torso_h - 0.05 * s
    for sx in (-1, 1):
        swing = math.radians(float(rng.uniform(-20, 20)))
        arm = _box(
            lib,
            (0.09 * s, 0.1 * s, 0.62 * s),
            (0, 0, -0.31 * s),
            "skin" if rng.random() < 0.3 else (shirt if not torso else "shirt"),
            0.3,
        )
        parts.append(arm.transformed(_hinge(sx * (hip_w / 2 + 0.07 * s), 0, shoulder, swing)))
    parts.append(
        blob(
            lib,
            "skin",
            (0, 0, leg_h + torso_h + head_r + 0.04 * s),
            (head_r * 0.85, head_r, head_r * 1.15),
            rng,
            jitter=0.05,
        )
    )
    parts.append(
        blob(
            lib,
            "dark_fabric",
            (0, 0.02 * s, leg_h + torso_h + head_r * 1.5 + 0.04 * s),
            (head_r * 0.9, head_r * 0.95, head_r * 0.6),
            rng,
            jitter=0.1,
        )
    )
    return Mesh.concat(parts), (hip_w + 0.45 * s, 0.6 * s, leg_h + torso_h + 2.3 * head_r)


def _hinge(x: float, y: float, z: float, pitch: float) -> np.ndarray:
    """4x4: rotate about the local x axis by pitch, then move to (x, y, z) (a hip, a shoulder)."""
    c, s = math.cos(pitch), math.sin(pitch)
    m = np.eye(4)
    m[1:3, 1:3] = [[c, -s], [s, c]]
    m[:3, 3] = [x, y, z]
    return m


def sideboard(
    lib: MaterialLibrary, rng: np.random.Generator, textured: bool
) -> tuple[Mesh, tuple[float, float, float]]:
    """Low furniture: a printed (textured) or plain (textureless) block, local frame."""
    w, d, h = (
        float(rng.uniform(0.8, 1.4)),
        float(rng.uniform(0.35, 0.5)),
        float(rng.uniform(0.6, 0.9)),
    )
    faces = {"front": FaceSpec("clutter_board", 0.6)} if textured else None
    mesh = cuboid(
        lib,
        (w, d, h),
        (0, 0, h / 2),
        faces=faces,
        default=FaceSpec("wood" if textured else "neutral", 0.5),
        skip=("bottom",),
    )
    return mesh, (w, d, h)


#: Kind -> builder; 'wall' pieces stand against the back wall, the others anywhere allowed.
BUILDERS: dict[str, tuple[Callable[..., tuple[Mesh, tuple[float, float, float]]], bool]] = {
    "shelf": (shelf_with_boxes, True),
    "sideboard": (sideboard, True),
    "bench": (bench, False),
    "plant": (plant, False),
    "person": (person, False),
}


# --------------------------------------------------------------------------------------------
# Placement
# --------------------------------------------------------------------------------------------


def _bearings(poly: np.ndarray, cam_xy: np.ndarray) -> tuple[float, float]:
    """Interval of horizontal bearings (degrees) under which the camera sees a footprint."""
    d = poly.astype(np.float64) - cam_xy
    a = np.degrees(np.arctan2(d[:, 1], d[:, 0]))
    return float(a.min()), float(a.max())


def _overlap(a: np.ndarray, b: np.ndarray) -> bool:
    area, _ = cv2.intersectConvexConvex(a.reshape(-1, 1, 2), b.reshape(-1, 1, 2))
    return bool(area > 1e-9)


@dataclass(frozen=True)
class _Site:
    """What a placement must respect: the target's footprint and bearing, the wall, the camera."""

    target: np.ndarray  # (4, 2) footprint of the target, grown by MARGIN_M
    far_x: float  # the target's farthest extent along x, metres
    bearing: tuple[float, float]  # the target's bearing interval, degrees
    wall_x: float  # the back wall's front face, metres
    cam_xy: np.ndarray  # camera position seen from above

    def allows(self, fp: np.ndarray, others: list[np.ndarray]) -> bool:
        """A footprint clear of the wall, the camera, the other pieces and the target.

        Clear of the target means wholly behind it (every corner farther than its far extent
        plus MARGIN_M: nothing behind an object can hide it) or beside it (its bearing apart
        from the target's by BEARING_MARGIN_DEG, and clear of the target's grown footprint).
        """
        if fp[:, 0].max() > self.wall_x - 0.005 or fp[:, 0].min() < self.cam_xy[0] + 0.5:
            return False
        if any(_overlap(fp, o) for o in others):
            return False
        lo, hi = _bearings(fp, self.cam_xy)
        if abs(0.5 * (lo + hi)) > 30.0:  # keep the piece in view
            return False
        behind = fp[:, 0].min() >= self.far_x + MARGIN_M
        apart = (
            hi < self.bearing[0] - BEARING_MARGIN_DEG or lo > self.bearing[1] + BEARING_MARGIN_DEG
        )
        return behind or (apart and not _overlap(fp, self.target))


def _place(
    kind: str,
    lib: MaterialLibrary,
    rng: np.random.Generator,
    site: _Site,
    others: list[np.ndarray],
    textured: bool,
    tries: int = 80,
) -> Piece | None:
    """Build one piece and find it a place (None when no try was allowed)."""
    build, on_wall = BUILDERS[kind]
    mesh, (w, d, h) = build(lib, rng, textured)
    for _ in range(tries):
        if on_wall:
            yaw = -math.pi / 2
            x = site.wall_x - d / 2 - 0.01
        else:
            yaw = -math.pi / 2 + float(rng.uniform(-0.6, 0.6))
            x = float(rng.uniform(site.far_x - 1.5, site.wall_x - d / 2 - 0.05))
        y = float(rng.uniform(-2.5, 2.5))
        fp = _rect((x, y), w, d, yaw)
        if site.allows(fp, others):
            return Piece(
                kind, _placed(mesh, x, y, yaw), GroundTruthBox((x, y, h / 2), (w, d, h), yaw)
            )
    return None


def _poster(lib: MaterialLibrary, rng: np.random.Generator, wall_x: float) -> Mesh:
    """A printed poster on the back wall (textured background)."""
    w, h = float(rng.uniform(0.6, 1.1)), float(rng.uniform(0.5, 0.8))
    y, z = float(rng.uniform(-1.5, 1.5)), float(rng.uniform(1.0, 1.8))
    return cuboid(
        lib,
        (0.005, w, h),
        (wall_x - 0.0025, y, z),
        faces={"left": FaceSpec("clutter_poster")},
        default=FaceSpec("frame", 0.5),
    )


CLUTTER_KINDS: tuple[str, ...] = ("shelf", "shelf", "sideboard", "bench", "plant", "plant")


def _furnish(
    scene: Scene,
    label: str,
    gap: float,
    mount: CameraMount,
    rng: np.random.Generator,
    people: int,
    kinds: tuple[str, ...],
) -> list[Piece]:
    """Places the clutter around the scene's object (in place): the pieces, a poster on the
    wall, the metadata. Returns the pieces placed."""
    target = scene.objects[0]
    corners = target.box.corners()
    far_x = float(corners[:, 0].max())
    wall_x = far_x + gap + (1.5 if label == "door" else 0.0)
    cam_xy = mount.camera_to_base()[:2, 3]
    tb = target.box
    tfp = _rect(
        tb.center_m[:2], tb.size_lwh[0] + 2 * MARGIN_M, tb.size_lwh[1] + 2 * MARGIN_M, tb.yaw_rad
    )
    site = _Site(
        tfp,
        far_x,
        _bearings(_rect(tb.center_m[:2], *tb.size_lwh[:2], tb.yaw_rad), cam_xy),
        wall_x,
        cam_xy,
    )
    lib = scene.materials
    pieces: list[Piece] = []
    # People before the smaller pieces: they need the most room beside the object.
    order = [k for k in kinds if k == "shelf"] + ["person"] * people
    for kind in (*order, *(k for k in kinds if k != "shelf")):
        piece = _place(
            kind,
            lib,
            rng,
            site,
            [p.footprint(0.05) for p in pieces],
            textured=bool(rng.integers(2)),
        )
        if piece is not None:
            pieces.append(piece)
    extra = [p.mesh for p in pieces] + [_poster(lib, rng, wall_x)]
    scene.room = Mesh.concat([scene.room, *extra])
    scene.name = f"clutter_{label}"
    scene.metadata.update(
        name=scene.name,
        wall_gap_m=gap,
        clutter=[
            {
                "kind": p.kind,
                "center_m": list(p.box.center_m),
                "size_lwh": list(p.box.size_lwh),
                "yaw_rad": p.box.yaw_rad,
            }
            for p in pieces
        ],
    )
    return pieces


def clutter_scene(
    label: str,
    distance_m: float,
    yaw_deg: float,
    seed: int = 0,
    *,
    mount: CameraMount | None = None,
    intrinsics: CameraIntrinsics | None = None,
    wall_gap_m: float | None = None,
    people: int = 2,
    kinds: tuple[str, ...] = CLUTTER_KINDS,
    **params: Any,
) -> Scene:
    """single_object_scene with a wall 0.3-1 m behind the object and clutter around it.

    The object (and so its ground truth) is exactly single_object_scene's; the clutter is
    static geometry. Textured or textureless furniture is chosen per piece by the seed.

    Args:
        label, distance_m, yaw_deg: as single_object_scene (objects may be 0.8 m away and fill
            the frame).
        seed: chooses the wall gap, the pieces, their places and the procedural noise.
        mount, intrinsics: as single_object_scene.
        wall_gap_m: gap between the object's far extent and the wall (default: 0.3-1.0 m,
            drawn from the seed).
        people: people standing in the room.
        kinds: the furniture pieces to try to place (BUILDERS keys).
        **params: object builder parameters.

    Returns:
        The scene; ``metadata["clutter"]`` lists each placed piece (kind, centre, size, yaw)
        and ``metadata["wall_gap_m"]`` the gap.
    """
    rng = np.random.default_rng([seed, 14])
    gap = float(rng.uniform(0.3, 1.0)) if wall_gap_m is None else float(wall_gap_m)
    if not 0.05 <= gap <= 5.0:
        raise ValueError(f"wall_gap_m={gap}: expected 0.05..5 m")
    mount = mount or CameraMount()
    scene = single_object_scene(
        label,
        distance_m,
        yaw_deg,
        0.0,
        seed,
        mount=mount,
        intrinsics=intrinsics,
        back_wall_gap_m=gap,
        **params,
    )
    pieces = _furnish(scene, label, gap, mount, rng, people, kinds)
    log.info(
        "event=clutter_built label=%s pieces=%s wall_gap_m=%.2f",
        label,
        ",".join(p.kind for p in pieces),
        gap,
    )
    return scene


def people_scene(seed: int = 0, n_people: int = 5, depth_m: float = 7.0) -> Scene:
    """People standing 1.8-5 m ahead in a 3 m wide corridor (like the real people_corridor)."""
    from .scene import _slab, _wall

    rng = np.random.default_rng([seed, 15])
    lib = MaterialLibrary(seed=seed)
    hw = 1.5
    room = [
        _slab(lib, -1.0, depth_m + 0.5, -hw - 0.2, hw + 0.2, 0.0, "floor"),
        _wall(lib, (-1.0, hw + 0.06), (depth_m, hw + 0.06)),
        _wall(lib, (depth_m, -hw - 0.06), (-1.0, -hw - 0.06)),
        _wall(lib, (depth_m + 0.06, -hw - 0.2), (depth_m + 0.06, hw + 0.2)),
    ]
    placed: list[np.ndarray] = []
    for _ in range(n_people):
        mesh, (w, d, _) = person(lib, rng, textured=bool(rng.integers(2)))
        for _ in range(40):
            x, y = float(rng.uniform(1.8, 5.0)), float(rng.uniform(-hw + 0.4, hw - 0.4))
            yaw = math.pi / 2 + float(rng.uniform(-0.5, 0.5))  # walking away
            fp = _rect((x, y), w, d, yaw)
            if not any(_overlap(fp, o) for o in placed):
                placed.append(fp)
                room.append(_placed(mesh, x, y, yaw))
                break
    scene = Scene("people", Mesh.concat(room), [], lib, start_pose=(0.0, 0.0, 0.0))
    scene.metadata.update(name="people", seed=seed, n_people=len(placed))
    return _finish(scene)
