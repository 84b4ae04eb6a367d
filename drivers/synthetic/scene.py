"""Textured triangle-mesh indoor scenes (door, desk, bed, cabinet, box) with ground-truth boxes."""

from __future__ import annotations

import logging
import math
import zlib
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any, Literal

import cv2
import numpy as np
from wheelchair_perception.schemas.frames import CameraIntrinsics, CameraMount

log = logging.getLogger(__name__)

TEXTURE_SIZE_PX = 512
"""Side of every material's level-0 texture (square; photos are cropped to the face aspect)."""

MIP_LEVELS = 4
"""Levels in every material's pyramid (512, 256, 128, 64 texels)."""

LABELS: tuple[str, ...] = ("door", "desk", "bed", "cabinet", "box")
"""Object classes a scene can hold (the benchmark classes)."""

# Which bundled skimage.data photograph covers which face. Every class has its own images so a
# recognizer trained on one class never matches another; floor, walls and frames are procedural.
TEXTURES: dict[str, tuple[str, str]] = {
    "door_front": ("astronaut", "door leaf, front (room) side: full-height poster"),
    "door_back": ("rocket", "door leaf, far side: full-height poster"),
    "desk_top": ("coffee", "desk top: printed desk mat"),
    "desk_drawers": ("coins", "desk pedestal front: three drawer fronts (seams painted)"),
    "desk_modesty": ("stereo_motorcycle", "desk modesty panel, side facing the user"),
    "bed_cover": ("immunohistochemistry", "bed cover (tiled 0.9 m): mattress, valance, foot"),
    "bed_headboard": ("hubble_deep_field", "bed headboard, both faces"),
    "cabinet_doors": ("chelsea", "cabinet front: two doors (seam and handles painted)"),
    "cabinet_sides": ("grass", "cabinet side panels"),
    "box_front": ("camera", "box front and back"),
    "box_sides": ("gravel", "box left and right sides"),
    "box_top": ("text", "box top"),
}

# Procedural low-texture materials: BGR base colour, noise amplitude (8-bit DN), noise blob
# size (texels). Mild, blurred noise gives the shading a real-world look without corners that
# SIFT would lock on to.
PROCEDURAL: dict[str, tuple[tuple[int, int, int], float, float]] = {
    "wall": ((205, 212, 218), 3.0, 24.0),
    "floor": ((118, 146, 172), 4.0, 16.0),
    "ceiling": ((232, 234, 235), 2.0, 32.0),
    "frame": ((226, 228, 230), 2.0, 16.0),
    "wood": ((62, 96, 138), 5.0, 10.0),
    "metal": ((150, 150, 146), 3.0, 12.0),
    "fabric": ((222, 224, 226), 3.0, 6.0),
    "neutral": ((128, 128, 128), 3.0, 20.0),
}

FaceName = Literal["front", "back", "left", "right", "top", "bottom"]
FACES: tuple[FaceName, ...] = ("front", "back", "left", "right", "top", "bottom")


# --------------------------------------------------------------------------------------------
# Materials
# --------------------------------------------------------------------------------------------


@lru_cache(maxsize=32)
def load_photo(image_name: str) -> np.ndarray:
    """Load a bundled skimage.data photograph as (H, W, 3) uint8 BGR (read-only, cached).

    Args:
        image_name: function name in `skimage.data` (e.g. "astronaut").

    Returns:
        (H, W, 3) uint8 BGR array.
    """
    import skimage.data

    raw = getattr(skimage.data, image_name)()
    img = np.asarray(raw[0] if isinstance(raw, tuple) else raw)  # stereo pairs: left image
    if img.dtype == np.bool_:
        img = img.astype(np.uint8) * 255
    elif img.dtype != np.uint8:
        img = np.clip(img * (255.0 if img.max() <= 1.0 else 1.0), 0, 255).astype(np.uint8)
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    img = np.ascontiguousarray(img[:, :, 2::-1])  # RGB(A) -> BGR
    img.setflags(write=False)
    return img


def _crop_to_aspect(img: np.ndarray, aspect: float) -> np.ndarray:
    """Centre-crop an image to width/height = aspect."""
    h, w = img.shape[:2]
    if w / h > aspect:
        nw = max(1, round(h * aspect))
        x0 = (w - nw) // 2
        return img[:, x0 : x0 + nw]
    nh = max(1, round(w / aspect))
    y0 = (h - nh) // 2
    return img[y0 : y0 + nh, :]


def _tileable_noise(size: int, blob_px: float, rng: np.random.Generator) -> np.ndarray:
    """Periodic (tileable) smooth noise, zero mean, unit std, shape (size, size)."""
    white = rng.standard_normal((size, size))
    f = np.fft.fftfreq(size)
    fx, fy = np.meshgrid(f, f)
    kernel = np.exp(-2.0 * (math.pi * blob_px) ** 2 * (fx**2 + fy**2))
    smooth = np.real(np.fft.ifft2(np.fft.fft2(white) * kernel))
    return (smooth - smooth.mean()) / (smooth.std() + 1e-12)


def _paint_drawers(img: np.ndarray) -> np.ndarray:
    """Paint three drawer fronts (dark seams and a metal pull each) onto a pedestal texture."""
    out = img.copy()
    s = out.shape[0]
    for k in (1, 2):
        y = s * k // 3
        out[y - 3 : y + 3] = (40, 40, 40)
    for k in range(3):
        yc = int(s * (k + 0.5) / 3)
        cv2.rectangle(out, (s // 2 - 50, yc - 8), (s // 2 + 50, yc + 8), (180, 180, 175), -1)
        cv2.rectangle(out, (s // 2 - 50, yc - 8), (s // 2 + 50, yc + 8), (60, 60, 60), 2)
    return out


def _paint_cabinet_doors(img: np.ndarray) -> np.ndarray:
    """Paint the seam between two cabinet doors and their two vertical handles."""
    out = img.copy()
    s = out.shape[0]
    out[:, s // 2 - 3 : s // 2 + 3] = (35, 35, 35)
    for x in (s // 2 - 30, s // 2 + 22):
        cv2.rectangle(out, (x, s // 2 - 60), (x + 8, s // 2 + 60), (190, 190, 185), -1)
        cv2.rectangle(out, (x, s // 2 - 60), (x + 8, s // 2 + 60), (50, 50, 50), 2)
    return out


_PAINT: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "desk_drawers": _paint_drawers,
    "cabinet_doors": _paint_cabinet_doors,
}


@dataclass
class Material:
    """One texture with its mip pyramid.

    Attributes:
        name: unique key, e.g. "door_front@0.44" (photo, face aspect) or "wall" (procedural).
        levels: mip pyramid; level k is (S/2^k, S/2^k, 3) uint8 BGR, S = TEXTURE_SIZE_PX.
        photo: the skimage.data image it comes from, or None for a procedural material.
        packed: the same levels as flat BGRA uint32 arrays (what the renderer samples), when
            known.
    """

    name: str
    levels: list[np.ndarray]
    photo: str | None = None
    packed: list[np.ndarray] | None = None


class MaterialLibrary:
    """The materials of one scene, addressed by integer index (what triangles store)."""

    def __init__(self, seed: int = 0, size_px: int = TEXTURE_SIZE_PX) -> None:
        self.size_px = size_px
        self.materials: list[Material] = []
        self._index: dict[str, int] = {}
        self._seed = seed

    def __len__(self) -> int:
        return len(self.materials)

    def get(self, key: str, aspect: float = 1.0) -> int:
        """Index of a material, creating it on first use.

        Args:
            key: a TEXTURES key (photo, cropped to `aspect`) or a PROCEDURAL key (tiled).
            aspect: width/height of the face the photo covers (ignored for procedural ones).

        Returns:
            Index into `materials`.
        """
        name = f"{key}@{aspect:.2f}" if key in TEXTURES else key
        idx = self._index.get(name)
        if idx is not None:
            return idx
        if key not in TEXTURES and key not in PROCEDURAL:
            raise KeyError(f"material {key!r}: not in TEXTURES or PROCEDURAL")
        seed = 0 if key in TEXTURES else self._seed  # photos do not depend on the seed
        levels, packed = _material_levels(key, round(aspect, 2), self.size_px, seed)
        photo = TEXTURES[key][0] if key in TEXTURES else None
        self.materials.append(Material(name, list(levels), photo, list(packed)))
        self._index[name] = len(self.materials) - 1
        return self._index[name]


@lru_cache(maxsize=32)
def _procedural_base(key: str, size_px: int) -> np.ndarray:
    """(S, S, 3) uint8 tileable low-texture image of a PROCEDURAL material."""
    bgr, amp, blob = PROCEDURAL[key]
    rng = np.random.default_rng([zlib.crc32(key.encode()), 7])
    n = (_tileable_noise(size_px, blob, rng) + 0.5 * _tileable_noise(size_px, blob * 6, rng)) * amp
    base = np.clip(np.asarray(bgr, np.float64)[None, None, :] + n[:, :, None], 0, 255)
    return base.astype(np.uint8)


@lru_cache(maxsize=256)
def _material_levels(
    key: str, aspect: float, size_px: int, seed: int
) -> tuple[tuple[np.ndarray, ...], tuple[np.ndarray, ...]]:
    """Mip pyramid of one material, as BGR images and as packed BGRA (cached, read-only)."""
    s = size_px
    if key in TEXTURES:
        img = _crop_to_aspect(load_photo(TEXTURES[key][0]), aspect)
        interp = cv2.INTER_AREA if min(img.shape[:2]) >= s else cv2.INTER_CUBIC
        base = cv2.resize(img, (s, s), interpolation=interp)
        if key in _PAINT:
            base = _PAINT[key](base)
    else:
        # Each seed gets its own circular shift and flip of one tileable noise field: a
        # different realisation at no extra FFT cost.
        base = _procedural_base(key, s)
        rng = np.random.default_rng([seed, zlib.crc32(key.encode())])
        dy, dx = (int(v) for v in rng.integers(0, s, size=2))
        base = np.roll(base, (dy, dx), axis=(0, 1))
        if rng.integers(2):
            base = base[:, ::-1]
        if rng.integers(2):
            base = base.transpose(1, 0, 2)
    levels = [np.ascontiguousarray(base)]
    for _ in range(1, MIP_LEVELS):
        prev = levels[-1]
        levels.append(
            cv2.resize(prev, (prev.shape[1] // 2, prev.shape[0] // 2), interpolation=cv2.INTER_AREA)
        )
    packed = []
    for lv in levels:
        lv.setflags(write=False)
        bgra = np.zeros((lv.shape[0] * lv.shape[1], 4), np.uint8)
        bgra[:, :3] = lv.reshape(-1, 3)
        flat = bgra.view(np.uint32).reshape(-1)
        flat.setflags(write=False)
        packed.append(flat)
    return tuple(levels), tuple(packed)


# --------------------------------------------------------------------------------------------
# Meshes
# --------------------------------------------------------------------------------------------


def o3d_tensor(array: np.ndarray) -> Any:
    """An Open3D core Tensor copying a NumPy array (Open3D loaded on first use)."""
    import open3d as o3d

    return o3d.core.Tensor(np.ascontiguousarray(array))  # type: ignore[call-overload]


def raycasting_scene(meshes: Iterable[Mesh]) -> Any:
    """An Open3D RaycastingScene holding the meshes (geometry ids in order, empty ones skipped)."""
    import open3d as o3d

    rc = o3d.t.geometry.RaycastingScene()
    for m in meshes:
        if m.n_triangles:
            rc.add_triangles(
                o3d_tensor(m.vertices.astype(np.float32)), o3d_tensor(m.triangles.astype(np.uint32))
            )
    return rc


@dataclass
class Mesh:
    """A textured triangle soup.

    Attributes:
        vertices: (V, 3) float64 positions, metres.
        triangles: (T, 3) int32 vertex indices.
        uvs: (T, 3, 2) float32 texture coordinates of each triangle corner, (x, y) with (0, 0) the
            texture's top-left and 1 its full size; values outside [0, 1) repeat (tiling).
        material: (T,) int32 index into the scene's MaterialLibrary.
        texel_density: (T,) float32 level-0 texels per metre on that triangle (mip selection).
        face: (T,) int32 planar convex face each triangle belongs to (a cuboid side); texture
            coordinates are affine over a face. None: every triangle is its own face.
    """

    vertices: np.ndarray
    triangles: np.ndarray
    uvs: np.ndarray
    material: np.ndarray
    texel_density: np.ndarray
    face: np.ndarray | None = None

    def face_ids(self) -> np.ndarray:
        """(T,) int32 face index of every triangle (0 .. n_faces - 1)."""
        if self.face is None:
            return np.arange(self.n_triangles, dtype=np.int32)
        return self.face.astype(np.int32)

    @staticmethod
    def empty() -> Mesh:
        """A mesh with no triangles."""
        return Mesh(
            np.zeros((0, 3)),
            np.zeros((0, 3), np.int32),
            np.zeros((0, 3, 2), np.float32),
            np.zeros(0, np.int32),
            np.zeros(0, np.float32),
        )

    @property
    def n_triangles(self) -> int:
        """Number of triangles."""
        return int(self.triangles.shape[0])

    @staticmethod
    def concat(meshes: Iterable[Mesh]) -> Mesh:
        """Join meshes into one (vertex indices re-based)."""
        ms = [m for m in meshes if m.n_triangles]
        if not ms:
            return Mesh.empty()
        offsets = np.cumsum([0] + [m.vertices.shape[0] for m in ms[:-1]])
        faces, base = [], 0
        for m in ms:
            f = m.face_ids()
            faces.append(f + base)
            base += int(f.max()) + 1
        return Mesh(
            np.concatenate([m.vertices for m in ms]),
            np.concatenate([m.triangles + o for m, o in zip(ms, offsets, strict=True)]).astype(
                np.int32
            ),
            np.concatenate([m.uvs for m in ms]).astype(np.float32),
            np.concatenate([m.material for m in ms]).astype(np.int32),
            np.concatenate([m.texel_density for m in ms]).astype(np.float32),
            np.concatenate(faces).astype(np.int32),
        )

    def transformed(self, transform: np.ndarray) -> Mesh:
        """This mesh with vertices mapped through a 4x4 rigid transform."""
        v = self.vertices @ transform[:3, :3].T + transform[:3, 3]
        return Mesh(v, self.triangles, self.uvs, self.material, self.texel_density, self.face)


def pose_matrix(x_m: float, y_m: float, yaw_rad: float, z_m: float = 0.0) -> np.ndarray:
    """4x4 transform of a frame at (x, y, z) rotated by yaw about +z (world up)."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    m = np.eye(4)
    m[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    m[:3, 3] = [x_m, y_m, z_m]
    return m


@dataclass(frozen=True)
class FaceSpec:
    """How one face of a cuboid is textured.

    Attributes:
        key: a TEXTURES or PROCEDURAL key.
        tile_m: size of one texture repeat in metres; None stretches a photo over the face.
    """

    key: str
    tile_m: float | None = None


# Corners of each face as seen from outside, TL, TR, BR, BL, as signs on the half-sizes.
_FACE_CORNERS: dict[str, tuple[tuple[int, int, int], ...]] = {
    "front": ((-1, -1, 1), (1, -1, 1), (1, -1, -1), (-1, -1, -1)),
    "back": ((1, 1, 1), (-1, 1, 1), (-1, 1, -1), (1, 1, -1)),
    "left": ((-1, 1, 1), (-1, -1, 1), (-1, -1, -1), (-1, 1, -1)),
    "right": ((1, -1, 1), (1, 1, 1), (1, 1, -1), (1, -1, -1)),
    "top": ((-1, 1, 1), (1, 1, 1), (1, -1, 1), (-1, -1, 1)),
    "bottom": ((-1, -1, -1), (1, -1, -1), (1, 1, -1), (-1, 1, -1)),
}


def cuboid(
    lib: MaterialLibrary,
    size_xyz: Sequence[float],
    center_xyz: Sequence[float],
    faces: dict[str, FaceSpec] | None = None,
    default: FaceSpec = FaceSpec("wood", 0.5),
    yaw_rad: float = 0.0,
    skip: Iterable[str] = (),
    uv_offset: tuple[float, float] = (0.0, 0.0),
    max_cell_m: float = math.inf,
) -> Mesh:
    """An axis-aligned (then yawed) textured box: 6 faces (each optionally a grid of cells).

    Triangles wind counter-clockwise seen from outside (normals point outward); each side is
    one planar face over which the texture coordinates are affine.

    Args:
        lib: where the faces' materials are registered.
        size_xyz: extent along local x, y, z, metres. Local front is -y, top is +z.
        center_xyz: centre, metres (in the frame the mesh is built in).
        faces: texture per face name ("front", "back", "left", "right", "top", "bottom").
        default: texture of faces not named in `faces`.
        yaw_rad: rotation about +z applied around the centre.
        skip: faces to leave out (e.g. a bottom on the floor).
        uv_offset: shift of tiled textures, in repeats (hides seams between pieces).
        max_cell_m: largest cell side of the face grids, metres (default: one cell per face;
            finer grids only help per-vertex consumers).

    Returns:
        The mesh.
    """
    faces = faces or {}
    skip = set(skip)
    half = np.asarray(size_xyz, np.float64) / 2.0
    rot = pose_matrix(0.0, 0.0, yaw_rad)[:3, :3]
    center = np.asarray(center_xyz, np.float64)
    size = lib.size_px
    verts: list[np.ndarray] = []
    tris: list[np.ndarray] = []
    uvs: list[np.ndarray] = []
    mats: list[np.ndarray] = []
    dens: list[np.ndarray] = []
    face_ids: list[np.ndarray] = []
    n_v = 0
    for name in FACES:
        if name in skip:
            continue
        spec = faces.get(name, default)
        corners = np.asarray(_FACE_CORNERS[name], np.float64) * half
        tl, tr, bl = corners[0], corners[1], corners[3]
        w = float(np.linalg.norm(tr - tl))
        h = float(np.linalg.norm(bl - tl))
        nu = max(1, math.ceil(w / max_cell_m - 1e-9))
        nv = max(1, math.ceil(h / max_cell_m - 1e-9))
        sg2, rg2 = np.meshgrid(np.linspace(0, 1, nu + 1), np.linspace(0, 1, nv + 1))
        sg, rg = sg2.reshape(-1), rg2.reshape(-1)
        pts = tl + sg[:, None] * (tr - tl) + rg[:, None] * (bl - tl)
        if spec.tile_m is None:
            e = 0.5 / size  # keep samples on texel centres, never exactly 1.0
            uv = np.stack([e + sg * (1 - 2 * e), e + rg * (1 - 2 * e)], 1)
            mat = lib.get(spec.key, aspect=w / max(h, 1e-9))
            density = size * max(1.0 / max(w, 1e-9), 1.0 / max(h, 1e-9))
        else:
            uv = np.stack([sg * w, rg * h], 1) / spec.tile_m + np.asarray(uv_offset)
            mat = lib.get(spec.key)
            density = size / spec.tile_m
        verts.append(pts @ rot.T + center)
        ii, jj = np.meshgrid(np.arange(nv), np.arange(nu), indexing="ij")
        p00 = (ii * (nu + 1) + jj).reshape(-1)
        p10 = p00 + (nu + 1)  # one row down
        cell = np.concatenate(
            [np.stack([p00, p10, p10 + 1], 1), np.stack([p00, p10 + 1, p00 + 1], 1)]
        )
        tris.append(cell + n_v)
        uvs.append(uv[cell])
        mats.append(np.full(cell.shape[0], mat))
        dens.append(np.full(cell.shape[0], density))
        face_ids.append(np.full(cell.shape[0], len(face_ids)))
        n_v += pts.shape[0]
    return Mesh(
        np.concatenate(verts),
        np.concatenate(tris).astype(np.int32),
        np.concatenate(uvs).astype(np.float32),
        np.concatenate(mats).astype(np.int32),
        np.concatenate(dens).astype(np.float32),
        np.concatenate(face_ids).astype(np.int32),
    )


# --------------------------------------------------------------------------------------------
# Objects and scenes
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class GroundTruthBox:
    """An oriented box standing on its support, in the world frame.

    Attributes:
        center_m: (3,) box centre, world frame, metres.
        size_lwh: (length, width, height), metres, length >= width.
        yaw_rad: heading of the length axis (the object's local +x) in the world, CCW from +x.
    """

    center_m: tuple[float, float, float]
    size_lwh: tuple[float, float, float]
    yaw_rad: float

    def corners(self) -> np.ndarray:
        """(8, 3) world corners: bottom 4 counter-clockwise seen from above, then top 4.

        Corner 0 is the object's front-left-bottom (local (-l/2, -w/2, -h/2); the front is
        local -y), then front-right, back-right, back-left.
        """
        bottom = [[-1, -1, -1], [1, -1, -1], [1, 1, -1], [-1, 1, -1]]
        signs = np.array([*bottom, *([x, y, 1] for x, y, _ in bottom)], np.float64)
        local = signs * (np.asarray(self.size_lwh, np.float64) / 2.0)
        rot = pose_matrix(0.0, 0.0, self.yaw_rad)[:3, :3]
        return local @ rot.T + np.asarray(self.center_m)


@dataclass
class SceneObject:
    """One labelled object: its mesh (world frame), ground-truth box and affordances.

    Attributes:
        label: class name ("door", "desk", "bed", "cabinet", "box", or "occluder").
        instance_id: id in the instance image, >= 1 (0 is the room).
        mesh: world-frame textured mesh.
        box: ground-truth oriented box.
        affordance: class-specific ground truth (door: opening_width_m …; see each builder).
    """

    label: str
    instance_id: int
    mesh: Mesh
    box: GroundTruthBox
    affordance: dict[str, Any] = field(default_factory=dict)


@dataclass
class Light:
    """A point light with Lambert shading.

    Attributes:
        position_m: (x, y, z) world position, metres.
        ambient: shade of a surface facing away from the light (0..1).
        diffuse: extra shade of a surface facing the light squarely.
    """

    position_m: tuple[float, float, float] = (3.0, 0.0, 2.5)
    ambient: float = 0.45
    diffuse: float = 0.65


@dataclass
class Scene:
    """Everything the renderer needs: static room mesh, objects, materials and light.

    Attributes:
        name: scene name.
        room: static geometry (floor, walls, ceiling), instance id 0.
        objects: labelled objects, instance ids 1..N.
        materials: texture library shared by all meshes.
        light: the scene's light.
        background_bgr: colour of rays that hit nothing.
        start_pose: a sensible chair pose (x_m, y_m, yaw_rad) to look from.
        metadata: scene parameters and measured facts (e.g. achieved occlusion).
    """

    name: str
    room: Mesh
    objects: list[SceneObject]
    materials: MaterialLibrary
    light: Light = field(default_factory=Light)
    background_bgr: tuple[int, int, int] = (40, 40, 40)
    start_pose: tuple[float, float, float] = (0.0, 0.0, 0.0)
    metadata: dict[str, Any] = field(default_factory=dict)

    def object(self, label: str) -> SceneObject:
        """The first object with that label.

        Raises:
            KeyError: no such object.
        """
        for o in self.objects:
            if o.label == label:
                return o
        raise KeyError(
            f"scene {self.name!r} has no {label!r}; has {[o.label for o in self.objects]}"
        )


# --------------------------------------------------------------------------------------------
# Object builders. Each returns (local mesh, size_lwh, affordance) in the object's own frame:
# origin on the floor under the box centre, +x along the length, front facing -y, +z up.
# --------------------------------------------------------------------------------------------

DOOR_WALL_THICKNESS_M = 0.12
JAMB_WIDTH_M = 0.06
HEAD_THICKNESS_M = 0.05
FRAME_PROUD_M = 0.01  # the frame stands this far out of each wall face


def _door(
    lib: MaterialLibrary,
    opening_width_m: float = 0.90,
    height_m: float = 2.0,
    open_angle_deg: float = 0.0,
    wall_thickness_m: float = DOOR_WALL_THICKNESS_M,
) -> tuple[Mesh, tuple[float, float, float], dict[str, Any]]:
    """Door frame (two jambs + head) and a hinged leaf that swings toward the front (-y).

    The leaf hangs on the left jamb (seen from the front); open_angle_deg 0 = closed, 90 = open
    square to the wall. Ground-truth box: jambs' outer extent x frame depth (wall thickness +
    the frame standing 1 cm proud on each side) x frame height (opening + head). Affordance:
    opening_width_m (clear width between the jambs), opening_height_m, leaf_open_deg and
    passage_width_m (what the swung leaf leaves free: 0 when closed, opening - gap - leaf
    thickness at 90 deg).
    """
    if not 0.7 <= opening_width_m <= 1.4:
        raise ValueError(f"opening_width_m={opening_width_m}: expected 0.7..1.4 m")
    if not 0.0 <= open_angle_deg <= 90.0:
        raise ValueError(f"open_angle_deg={open_angle_deg}: expected 0..90")
    depth = wall_thickness_m + 2 * FRAME_PROUD_M
    outer_w = opening_width_m + 2 * JAMB_WIDTH_M
    outer_h = height_m + HEAD_THICKNESS_M
    frame = FaceSpec("frame", 0.5)
    parts = [
        cuboid(
            lib,
            (JAMB_WIDTH_M, depth, outer_h),
            (sx * (outer_w - JAMB_WIDTH_M) / 2, 0, outer_h / 2),
            default=frame,
        )
        for sx in (-1, 1)
    ]
    parts.append(
        cuboid(
            lib,
            (opening_width_m, depth, HEAD_THICKNESS_M),
            (0, 0, height_m + HEAD_THICKNESS_M / 2),
            default=frame,
            skip=("left", "right"),
        )
    )
    gap, leaf_t = 0.004, 0.04
    leaf_w, leaf_h = opening_width_m - 2 * gap, height_m - 0.012
    leaf = cuboid(
        lib,
        (leaf_w, leaf_t, leaf_h),
        (leaf_w / 2, leaf_t / 2, leaf_h / 2 + 0.008),
        faces={"front": FaceSpec("door_front"), "back": FaceSpec("door_back")},
        default=FaceSpec("frame", 0.5),
    )
    # Hinge axis: left jamb's inner face, flush with the wall's front face.
    hinge = pose_matrix(
        -opening_width_m / 2 + gap, -wall_thickness_m / 2, -math.radians(open_angle_deg)
    )
    parts.append(leaf.transformed(hinge))
    # What the swung leaf leaves free of the opening's width (on the side it opens to).
    th = math.radians(open_angle_deg)
    taken = gap + leaf_w * math.cos(th) + leaf_t * math.sin(th)
    aff = {
        "opening_width_m": float(opening_width_m),
        "opening_height_m": float(height_m),
        "leaf_open_deg": float(open_angle_deg),
        "passage_width_m": float(max(0.0, opening_width_m - taken)) if open_angle_deg > 0 else 0.0,
        "wall_thickness_m": float(wall_thickness_m),
    }
    return Mesh.concat(parts), (outer_w, depth, outer_h), aff


def _desk(
    lib: MaterialLibrary,
    length_m: float = 1.2,
    depth_m: float = 0.6,
    top_height_m: float = 0.74,
    top_thickness_m: float = 0.03,
    pedestal: bool = True,
    pedestal_width_m: float = 0.40,
    leg_m: float = 0.05,
) -> tuple[Mesh, tuple[float, float, float], dict[str, Any]]:
    """Desk: top, legs (or a drawer pedestal on the right + two legs), back modesty panel.

    Affordance: knee_height_m (floor to the underside of the top) and knee_width_m (clear width
    between the left legs and the pedestal, or between left and right legs).
    """
    under = top_height_m - top_thickness_m
    wood = FaceSpec("wood", 0.5)
    parts = [
        cuboid(
            lib,
            (length_m, depth_m, top_thickness_m),
            (0, 0, top_height_m - top_thickness_m / 2),
            faces={"top": FaceSpec("desk_top")},
            default=wood,
        )
    ]
    xl = -length_m / 2 + leg_m / 2
    xr = length_m / 2 - leg_m / 2
    yf, yb = -depth_m / 2 + leg_m / 2, depth_m / 2 - leg_m / 2
    legs_x = [xl] if pedestal else [xl, xr]
    for x in legs_x:
        for y in (yf, yb):
            parts.append(
                cuboid(
                    lib,
                    (leg_m, leg_m, under),
                    (x, y, under / 2),
                    default=FaceSpec("metal", 0.3),
                    skip=("bottom",),
                )
            )
    if pedestal:
        ped_d = depth_m - 0.04
        parts.append(
            cuboid(
                lib,
                (pedestal_width_m, ped_d, under),
                (length_m / 2 - pedestal_width_m / 2, 0.0, under / 2),
                faces={"front": FaceSpec("desk_drawers")},
                default=wood,
                skip=("bottom",),
            )
        )
        knee_right = length_m / 2 - pedestal_width_m
    else:
        knee_right = length_m / 2 - leg_m
    knee_left = -length_m / 2 + leg_m
    panel_h, panel_t = 0.40, 0.018
    parts.append(
        cuboid(
            lib,
            (knee_right - knee_left, panel_t, panel_h),
            ((knee_left + knee_right) / 2, depth_m / 2 - leg_m / 2, under - panel_h / 2),
            faces={"front": FaceSpec("desk_modesty")},
            default=wood,
        )
    )
    aff = {
        "knee_height_m": float(under),
        "knee_width_m": float(knee_right - knee_left),
        "knee_depth_m": float(depth_m - leg_m),
        "top_height_m": float(top_height_m),
        "pedestal": bool(pedestal),
    }
    return Mesh.concat(parts), (length_m, depth_m, top_height_m), aff


def _bed(
    lib: MaterialLibrary,
    length_m: float = 2.0,
    width_m: float = 0.9,
    mattress_top_m: float = 0.5,
    headboard_height_m: float = 0.9,
) -> tuple[Mesh, tuple[float, float, float], dict[str, Any]]:
    """Bed: wooden base, covered mattress, pillow, headboard at the +x end (foot at -x).

    Free-side ground truth is filled in by the scene (it depends on the surroundings).
    """
    hb_t = 0.05
    base_h = 0.30
    body_l = length_m - hb_t
    xc = -length_m / 2 + body_l / 2
    wood = FaceSpec("wood", 0.5)
    cover = FaceSpec("bed_cover", 0.9)  # a bedspread: tiled so thin sides keep full detail
    sides = {f: cover for f in ("top", "front", "back", "left")}
    parts = [
        # Base with the bedspread's valance hanging over its sides and foot.
        cuboid(
            lib,
            (body_l, width_m, base_h - 0.05),
            (xc, 0, 0.05 + (base_h - 0.05) / 2),
            faces={f: cover for f in ("front", "back", "left")},
            default=wood,
        ),
        cuboid(
            lib,
            (body_l, width_m, mattress_top_m - base_h),
            (xc, 0, base_h + (mattress_top_m - base_h) / 2),
            faces=sides,
            default=FaceSpec("fabric", 0.5),
            skip=("bottom",),
        ),
        cuboid(
            lib,
            (0.35, width_m * 0.7, 0.12),
            (length_m / 2 - hb_t - 0.22, 0, mattress_top_m + 0.06),
            default=FaceSpec("fabric", 0.4),
            skip=("bottom",),
        ),
        cuboid(
            lib,
            (hb_t, width_m, headboard_height_m),
            (length_m / 2 - hb_t / 2, 0, headboard_height_m / 2),
            faces={"left": FaceSpec("bed_headboard"), "right": FaceSpec("bed_headboard")},
            default=wood,
        ),
    ]
    # Short legs under the base (the base floats 5 cm above the floor).
    for x in (-length_m / 2 + 0.04, length_m / 2 - hb_t - 0.04):
        for y in (-width_m / 2 + 0.04, width_m / 2 - 0.04):
            parts.append(
                cuboid(lib, (0.05, 0.05, 0.05), (x, y, 0.025), default=wood, skip=("bottom",))
            )
    aff = {"mattress_top_m": float(mattress_top_m)}
    return Mesh.concat(parts), (length_m, width_m, headboard_height_m), aff


def _cabinet(
    lib: MaterialLibrary, length_m: float = 0.8, width_m: float = 0.4, height_m: float = 1.2
) -> tuple[Mesh, tuple[float, float, float], dict[str, Any]]:
    """Cabinet: a carcass with printed double doors (front) and printed sides."""
    mesh = cuboid(
        lib,
        (length_m, width_m, height_m),
        (0, 0, height_m / 2),
        faces={
            "front": FaceSpec("cabinet_doors"),
            "left": FaceSpec("cabinet_sides"),
            "right": FaceSpec("cabinet_sides"),
        },
        default=FaceSpec("wood", 0.5),
        skip=("bottom",),
    )
    return mesh, (length_m, width_m, height_m), {}


def _box(
    lib: MaterialLibrary, length_m: float = 0.4, width_m: float = 0.3, height_m: float = 0.3
) -> tuple[Mesh, tuple[float, float, float], dict[str, Any]]:
    """Cardboard box printed on every side."""
    mesh = cuboid(
        lib,
        (length_m, width_m, height_m),
        (0, 0, height_m / 2),
        faces={
            "front": FaceSpec("box_front"),
            "back": FaceSpec("box_front"),
            "left": FaceSpec("box_sides"),
            "right": FaceSpec("box_sides"),
            "top": FaceSpec("box_top"),
        },
        skip=("bottom",),
    )
    return mesh, (length_m, width_m, height_m), {}


_BUILDERS: dict[str, Callable[..., tuple[Mesh, tuple[float, float, float], dict[str, Any]]]] = {
    "door": _door,
    "desk": _desk,
    "bed": _bed,
    "cabinet": _cabinet,
    "box": _box,
}


def make_object(
    lib: MaterialLibrary,
    label: str,
    instance_id: int,
    x_m: float,
    y_m: float,
    yaw_rad: float,
    z_m: float = 0.0,
    **params: Any,
) -> SceneObject:
    """Build a labelled object standing at (x, y, z) with its length axis at yaw in the world.

    Args:
        lib: material library of the scene.
        label: one of LABELS.
        instance_id: id >= 1.
        x_m, y_m: floor position of the box centre, metres.
        yaw_rad: heading of the object's length axis (local +x), CCW from world +x.
        z_m: height of the support (0 = floor).
        **params: builder parameters (door: opening_width_m, height_m, open_angle_deg; desk:
            length_m, depth_m, top_height_m, pedestal; bed: length_m, width_m …).

    Returns:
        The placed object.
    """
    if label not in _BUILDERS:
        raise ValueError(f"label={label!r}: expected one of {sorted(_BUILDERS)}")
    mesh, size, aff = _BUILDERS[label](lib, **params)
    t = pose_matrix(x_m, y_m, yaw_rad, z_m)
    box = GroundTruthBox((float(x_m), float(y_m), float(z_m + size[2] / 2)), size, float(yaw_rad))
    return SceneObject(label, instance_id, mesh.transformed(t), box, aff)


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
    if label not in _BUILDERS:
        raise ValueError(f"label={label!r}: expected one of {sorted(_BUILDERS)}")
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
