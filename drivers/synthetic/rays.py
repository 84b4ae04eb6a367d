"""Ray geometry of the renderer: per-intrinsics pixel rays, the coarse lattice, face table."""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np
import open3d as o3d
from wheelchair_perception.schemas.frames import CameraIntrinsics

from .mesh import Mesh, o3d_tensor


def _add_mesh(rc: o3d.t.geometry.RaycastingScene, mesh: Mesh) -> int:
    return int(
        rc.add_triangles(
            o3d_tensor(mesh.vertices.astype(np.float32)),
            o3d_tensor(mesh.triangles.astype(np.uint32)),
        )
    )


def _from_numpy(array: np.ndarray) -> Any:
    """Zero-copy Open3D view of a contiguous array."""
    return o3d.core.Tensor.from_numpy(array)


@dataclass
class _RayGrid:
    """Per-intrinsics ray geometry: pixel directions and the coarse sampling lattice.

    Directions are in the camera frame with z = 1 (so t_hit is the depth), as contiguous
    columns. The coarse lattice samples every second row and column (plus the last ones); a
    pixel's cell is the 2 x 2 lattice square around it.
    """

    height: int
    width: int
    x: np.ndarray  # (N,) float32
    y: np.ndarray  # (N,) float32
    norm: np.ndarray  # (N,) float32 |(x, y, 1)|
    coarse: np.ndarray  # (Nc,) flat pixel index of each lattice sample, row-major
    coarse_shape: tuple[int, int]
    cell: np.ndarray  # (N,) flat index (into the lattice) of the cell's top-left sample
    sample_of: np.ndarray  # (N,) lattice index when the pixel is a sample, else -1
    map_x: np.ndarray  # (H, W) float32 lattice column coordinate of each pixel (cv2.remap)
    map_y: np.ndarray  # (H, W) float32 lattice row coordinate of each pixel

    @classmethod
    def make(cls, intr: CameraIntrinsics) -> _RayGrid:
        H, W = intr.height, intr.width
        u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
        x = ((u - intr.cx) / intr.fx).reshape(-1)
        y = ((v - intr.cy) / intr.fy).reshape(-1)
        norm = np.sqrt(x * x + y * y + 1.0)
        rows = np.unique(np.minimum(np.arange(0, H + 1, 2), H - 1))
        cols = np.unique(np.minimum(np.arange(0, W + 1, 2), W - 1))
        hc, wc = rows.size, cols.size
        coarse = (rows[:, None] * W + cols[None, :]).reshape(-1)
        ci = np.clip(np.searchsorted(rows, np.arange(H), side="right") - 1, 0, max(hc - 2, 0))
        cj = np.clip(np.searchsorted(cols, np.arange(W), side="right") - 1, 0, max(wc - 2, 0))
        cell = (ci[:, None] * wc + cj[None, :]).reshape(-1)
        sample_of = np.full(H * W, -1, np.intp)
        sample_of[coarse] = np.arange(coarse.size)
        lx = np.interp(np.arange(W), cols, np.arange(wc)).astype(np.float32)
        ly = np.interp(np.arange(H), rows, np.arange(hc)).astype(np.float32)
        map_x = np.ascontiguousarray(np.broadcast_to(lx[None, :], (H, W)))
        map_y = np.ascontiguousarray(np.broadcast_to(ly[:, None], (H, W)))
        return cls(
            H,
            W,
            x.astype(np.float32),
            y.astype(np.float32),
            norm.astype(np.float32),
            coarse.astype(np.intp),
            (hc, wc),
            cell.astype(np.intp),
            sample_of,
            map_x,
            map_y,
        )

    def directions(
        self, R: np.ndarray, index: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World-frame components (dx, dy, dz) of the rays (all, or those at flat `index`)."""
        r = R.astype(np.float32)
        x = self.x if index is None else self.x[index]
        y = self.y if index is None else self.y[index]
        dx, dy, dz = (r[i, 0] * x + r[i, 1] * y + r[i, 2] for i in range(3))
        return dx, dy, dz


def _rays(origin: np.ndarray, dx: np.ndarray, dy: np.ndarray, dz: np.ndarray) -> np.ndarray:
    """(N, 6) float32 Open3D rays from one origin."""
    n = dx.shape[0]
    out = np.empty((n, 6), np.float32)
    out[:, 0] = origin[0]
    out[:, 1] = origin[1]
    out[:, 2] = origin[2]
    out[:, 3] = dx
    out[:, 4] = dy
    out[:, 5] = dz
    return out


# Columns of the per-face table (one row per face plus a sentinel row of zeros for misses).
_NX, _NY, _NZ, _D = 0, 1, 2, 3
_AU, _AV = 4, 8  # u = A[AU:AU+3] . p + A[AU+3]; v likewise
_DENSITY, _MATERIAL, _INSTANCE = 12, 13, 14
_FACE_COLUMNS = 15


@lru_cache(maxsize=16)
def _ray_grid(intr: CameraIntrinsics) -> _RayGrid:
    """The ray grid of an intrinsics, shared by every renderer (read-only arrays)."""
    g = _RayGrid.make(intr)
    for a in (g.x, g.y, g.norm, g.coarse, g.cell, g.sample_of, g.map_x, g.map_y):
        a.setflags(write=False)
    return g


def face_table(mesh: Mesh, tri_instance: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-face plane, affine texture map, texel density, material and instance (renderer).

    Returns:
        (F + 1, 15) float64 table (last row: zeros, for misses) and the (T + 1,) face index
        of every triangle (last entry: the sentinel face).
    """
    n = mesh.n_triangles
    face = mesh.face_ids()
    n_faces = int(face.max()) + 1 if n else 0
    tab = np.zeros((n_faces + 1, _FACE_COLUMNS), np.float64)
    tri_face = np.append(face, n_faces).astype(np.intp)
    if n == 0:
        return tab, tri_face
    first = np.full(n_faces, -1, np.intp)
    first[face[::-1]] = np.arange(n)[::-1]  # first triangle of each face
    p = mesh.vertices[mesh.triangles[first]]  # (F, 3, 3)
    e1, e2 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
    nrm = np.cross(e1, e2)
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True) + 1e-300
    tab[:-1, _NX : _NZ + 1] = nrm
    tab[:-1, _D] = np.einsum("fk,fk->f", nrm, p[:, 0])
    # Dual basis of (e1, e2) in the plane: p = p0 + a e1 + b e2, (a, b) = G (p - p0).
    E = np.stack([e1, e2], axis=2)  # (F, 3, 2)
    G = np.linalg.pinv(E)  # (F, 2, 3)
    uv = mesh.uvs[first].astype(np.float64)  # (F, 3, 2)
    duv = np.stack([uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]], axis=2)  # (F, 2, 2)
    A = duv @ G  # (F, 2, 3): uv = uv0 + A (p - p0)
    c = uv[:, 0] - np.einsum("fij,fj->fi", A, p[:, 0])
    tab[:-1, _AU : _AU + 3] = A[:, 0]
    tab[:-1, _AU + 3] = c[:, 0]
    tab[:-1, _AV : _AV + 3] = A[:, 1]
    tab[:-1, _AV + 3] = c[:, 1]
    tab[:-1, _DENSITY] = mesh.texel_density[first]
    tab[:-1, _MATERIAL] = mesh.material[first]
    tab[:-1, _INSTANCE] = tri_instance[first]
    return tab, tri_face
