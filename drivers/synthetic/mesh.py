"""Textured triangle meshes, cuboids and the scene containers (objects, ground truth, lights)."""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from .materials import MaterialLibrary

FaceName = Literal["front", "back", "left", "right", "top", "bottom"]
FACES: tuple[FaceName, ...] = ("front", "back", "left", "right", "top", "bottom")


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


def _face_texture(
    lib: MaterialLibrary,
    spec: FaceSpec,
    sg: np.ndarray,
    rg: np.ndarray,
    w: float,
    h: float,
    uv_offset: tuple[float, float],
) -> tuple[np.ndarray, int, float]:
    """Texture coordinates of a w x h face's grid points (sg, rg in 0..1), material, density."""
    size = lib.size_px
    if spec.tile_m is None:
        e = 0.5 / size  # keep samples on texel centres, never exactly 1.0
        uv = np.stack([e + sg * (1 - 2 * e), e + rg * (1 - 2 * e)], 1)
        mat = lib.get(spec.key, aspect=w / max(h, 1e-9))
        density = size * max(1.0 / max(w, 1e-9), 1.0 / max(h, 1e-9))
    else:
        uv = np.stack([sg * w, rg * h], 1) / spec.tile_m + np.asarray(uv_offset)
        mat = lib.get(spec.key)
        density = size / spec.tile_m
    return uv, mat, density


def _grid_triangles(nu: int, nv: int) -> np.ndarray:
    """(2 nu nv, 3) triangles of a (nv + 1) x (nu + 1) row-major grid of points."""
    ii, jj = np.meshgrid(np.arange(nv), np.arange(nu), indexing="ij")
    p00 = (ii * (nu + 1) + jj).reshape(-1)
    p10 = p00 + (nu + 1)  # one row down
    return np.concatenate([np.stack([p00, p10, p10 + 1], 1), np.stack([p00, p10 + 1, p00 + 1], 1)])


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
        uv, mat, density = _face_texture(lib, spec, sg, rg, w, h, uv_offset)
        verts.append(pts @ rot.T + center)
        cell = _grid_triangles(nu, nv)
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
