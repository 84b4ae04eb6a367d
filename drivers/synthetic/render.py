"""Ray-cast RGB-D renderer of a synthetic Scene with per-object ground truth (Open3D)."""

from __future__ import annotations

import logging
import time

import cv2
import numpy as np
import open3d as o3d
from wheelchair_perception.schemas.frames import CameraIntrinsics, CameraMount

from .materials import texture_atlas
from .mesh import Mesh, Scene, SceneObject
from .noise import ColorEffects, KinectNoise
from .rays import (
    _AU,
    _AV,
    _DENSITY,
    _INSTANCE,
    _MATERIAL,
    _NX,
    _NY,
    _NZ,
    _add_mesh,
    _from_numpy,
    _ray_grid,
    _RayGrid,
    _rays,
    face_table,
)
from .truth import (
    ChairPose,
    GroundTruthObject,
    RenderResult,
    _axis_yaw_deg,
    chair_pose_of,
    chair_to_world,
)

log = logging.getLogger(__name__)

KINECT_V1 = CameraIntrinsics.kinect_v1()
DEFAULT_MOUNT = CameraMount()
KINECT_NOISE = KinectNoise()

_INVALID = o3d.t.geometry.RaycastingScene.INVALID_ID


class Renderer:
    """Renders colour, noisy depth, instance ids and ground truth of a Scene.

    The Open3D ray-casting structure is built once per scene. Rays are cast adaptively: on a
    lattice of every second row and column first (a quarter of the pixels); inside a cell whose
    four samples hit one planar face, depth and texture coordinates follow exactly from the
    samples (1/t, u/t, v/t and n . d are affine in the image over a plane), and only the other
    pixels (about 3 % of a room frame: face borders and silhouettes) are cast. The result equals
    a full cast except for features thinner than 2 pixels that fall wholly between samples
    (`adaptive=False` casts every pixel).

    Colour: texture coordinates are affine over each face; the nearest texel is read from the
    mip level that matches the pixel's footprint, then shaded Lambert + ambient by the scene's
    point light (exact at the samples and border pixels, bilinear in between; no cast shadows).

    Determinism: the noise of a render comes from np.random.SeedSequence([seed, frame_index]),
    so the same scene, seed, pose and frame_index always give identical bytes.

    Args:
        scene: what to render.
        intrinsics: pinhole intrinsics (default Kinect v1 640x480, fx = fy = 525 px).
        mount: camera-to-base transform (default 1.0 m high, 10 deg down).
        noise: depth noise model; None gives the clean depth rounded to millimetres.
        color: photometric effects; None leaves the colour image as shaded.
        seed: noise seed (>= 0).
        threads: Open3D ray-casting threads (0 = all cores).
        adaptive: cast the coarse lattice and borders only (see above); False casts every ray.
    """

    def __init__(
        self,
        scene: Scene,
        intrinsics: CameraIntrinsics = KINECT_V1,
        mount: CameraMount = DEFAULT_MOUNT,
        noise: KinectNoise | None = KINECT_NOISE,
        color: ColorEffects | None = None,
        seed: int = 0,
        threads: int = 0,
        adaptive: bool = True,
    ) -> None:
        if seed < 0:
            raise ValueError(f"seed={seed}: expected >= 0")
        self.scene = scene
        self.intrinsics = intrinsics
        self.mount = mount
        self.noise = noise
        self.color = color
        self.seed = seed
        self.threads = threads
        self.adaptive = adaptive
        self._cam_to_base = mount.camera_to_base()
        self.timings_ms: dict[str, float] = {}
        """Stage times of the last render, milliseconds."""

        self._rc = o3d.t.geometry.RaycastingScene()
        meshes: list[tuple[int, Mesh]] = []
        if scene.room.n_triangles:
            meshes.append((0, scene.room))
        meshes += [(o.instance_id, o.mesh) for o in scene.objects]
        offsets: list[int] = []
        n_tri = 0
        for _, m in meshes:
            gid = _add_mesh(self._rc, m)
            if gid != len(offsets):
                raise RuntimeError(f"Open3D geometry id {gid}: expected {len(offsets)}")
            offsets.append(n_tri)
            n_tri += m.n_triangles
        # Misses (geometry id -1 as int32) land on the sentinel entries at the end.
        self._geom_offset = np.asarray([*offsets, n_tri], np.intp)
        self._n_tri = n_tri
        all_mesh = Mesh.concat(m for _, m in meshes)
        tri_instance = (
            np.concatenate([np.full(m.n_triangles, iid, np.int32) for iid, m in meshes])
            if meshes
            else np.zeros(0, np.int32)
        )
        faces, self._tri_face = face_table(all_mesh, tri_instance)
        self._n_faces = faces.shape[0] - 1
        self._face_instance = faces[:, _INSTANCE].astype(np.int32)
        self._faces = np.ascontiguousarray(faces.T, dtype=np.float32)  # (15, F + 1)
        # Texture atlas: every material and mip level packed as BGRA uint32 in one flat array;
        # level k of material m starts at level_offset[k] + m * (S >> k)^2.
        mats = scene.materials.materials
        self._size = scene.materials.size_px
        self._n_levels = len(mats[0].levels) if mats else 1
        self._atlas, self._level_offset = texture_atlas(mats, self._n_levels)
        self._specular = np.asarray([m.specular for m in mats] or [False], bool)
        self._background = np.asarray(scene.background_bgr, np.uint8)
        # Each object alone, to count the pixels it would cover without occluders.
        self._alone: dict[int, o3d.t.geometry.RaycastingScene] = {}
        for o in scene.objects:
            rc = o3d.t.geometry.RaycastingScene()
            _add_mesh(rc, o.mesh)
            self._alone[o.instance_id] = rc
        log.debug(
            "event=renderer_ready scene=%s triangles=%d faces=%d materials=%d size=%dx%d",
            scene.name,
            n_tri,
            self._n_faces,
            len(mats),
            intrinsics.width,
            intrinsics.height,
        )

    # ----------------------------------------------------------------------------------------

    def _grid(self, intr: CameraIntrinsics) -> _RayGrid:
        return _ray_grid(intr)

    def world_from_camera(self, chair_pose: ChairPose) -> np.ndarray:
        """4x4 camera-to-world transform for a chair pose."""
        return chair_to_world(chair_pose) @ self._cam_to_base

    def render(self, chair_pose: ChairPose, *, frame_index: int = 0) -> RenderResult:
        """Render the view from a chair pose.

        Args:
            chair_pose: (x_m, y_m, yaw_rad) of the base frame on the floor, world frame.
            frame_index: selects the noise realisation (with the renderer's seed).

        Returns:
            The frame and its ground truth.
        """
        pose = (float(chair_pose[0]), float(chair_pose[1]), float(chair_pose[2]))
        T_wb = chair_to_world(pose)
        return self.render_camera(
            T_wb @ self._cam_to_base, frame_index=frame_index, world_from_base=T_wb, chair_pose=pose
        )

    def _cast(
        self, origin: np.ndarray, dx: np.ndarray, dy: np.ndarray, dz: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Cast rays; returns (face index, t) per ray (sentinel face and inf for misses)."""
        if dx.size == 0:
            return np.zeros(0, np.intp), np.zeros(0, np.float32)
        ans = self._rc.cast_rays(_from_numpy(_rays(origin, dx, dy, dz)), nthreads=self.threads)
        geom = ans["geometry_ids"].numpy().view(np.int32)
        tri = np.take(self._geom_offset, geom) + ans["primitive_ids"].numpy().view(np.int32)
        tri[geom == -1] = self._n_tri
        return np.take(self._tri_face, tri), ans["t_hit"].numpy()

    def render_camera(
        self,
        world_from_camera: np.ndarray,
        *,
        frame_index: int = 0,
        intrinsics: CameraIntrinsics | None = None,
        world_from_base: np.ndarray | None = None,
        chair_pose: ChairPose | None = None,
    ) -> RenderResult:
        """Render from an arbitrary camera pose (training views, custom rigs).

        Args:
            world_from_camera: 4x4 camera-optical-frame-to-world transform.
            frame_index: selects the noise realisation.
            intrinsics: override the renderer's intrinsics for this call.
            world_from_base: 4x4 base-to-world transform for the base-frame ground truth
                (default: derived from world_from_camera and the mount).
            chair_pose: recorded in the result (default: derived from world_from_base).

        Returns:
            The frame and its ground truth.
        """
        t0 = time.perf_counter()
        intr = intrinsics or self.intrinsics
        H, W = intr.height, intr.width
        T_wc = np.asarray(world_from_camera, np.float64)
        if world_from_base is None:
            world_from_base = T_wc @ np.linalg.inv(self._cam_to_base)
        if chair_pose is None:
            chair_pose = chair_pose_of(world_from_base)
        grid = self._grid(intr)
        R = T_wc[:3, :3]
        o = T_wc[:3, 3].astype(np.float32)
        dx, dy, dz = grid.directions(R)
        t1 = time.perf_counter()
        if self.adaptive and H >= 2 and W >= 2:
            face, t, u, v, ndd, shade, n_cast = self._adaptive(grid, o, (dx, dy, dz))
        else:
            face, t = self._cast(o, dx, dy, dz)
            n_cast = int(face.size)
            t = np.where(face != self._n_faces, t, np.float32(0.0))
            u, v, ndd, shade = self._surface(face, t, o, (dx, dy, dz))
        t2 = time.perf_counter()
        hit = face != self._n_faces
        depth_clean = np.where(hit, t, np.float32(np.nan)).reshape(H, W)
        instance = np.take(self._face_instance, face).reshape(H, W)
        cos_inc = np.abs(ndd)
        cos_inc /= grid.norm
        image, albedo, mat = self._shade(face, t, u, v, shade, grid.norm, cos_inc, intr)
        image = image.reshape(H, W, 3)
        if not hit.all():
            image[~hit.reshape(H, W)] = self._background
        t3 = time.perf_counter()
        surface = (albedo, mat.reshape(H, W))
        depth, image = self._add_noise(
            depth_clean, image, cos_inc.reshape(H, W), intr, frame_index, surface
        )
        t4 = time.perf_counter()
        objects = self._ground_truth(T_wc, world_from_base, instance, depth_clean, grid, intr)
        t5 = time.perf_counter()
        self.timings_ms = {
            "rays": (t1 - t0) * 1e3,
            "cast": (t2 - t1) * 1e3,
            "shade": (t3 - t2) * 1e3,
            "noise": (t4 - t3) * 1e3,
            "ground_truth": (t5 - t4) * 1e3,
            "total": (t5 - t0) * 1e3,
            "rays_cast": float(n_cast),
        }
        return RenderResult(
            color=image,
            depth=depth,
            depth_clean_m=depth_clean,
            instance_ids=instance,
            objects=objects,
            chair_pose=chair_pose,
            intrinsics=intr,
            mount=self.mount,
            world_from_camera=T_wc,
        )

    def _add_noise(
        self,
        depth_clean: np.ndarray,
        image: np.ndarray,
        cos_inc: np.ndarray,
        intr: CameraIntrinsics,
        frame_index: int,
        surface: tuple[np.ndarray, np.ndarray],
    ) -> tuple[np.ndarray, np.ndarray]:
        """The uint16 depth image (noisy, or the clean depth in mm) and the colour with effects.

        surface: the (H, W, 3) uint8 albedo and (H, W) material index of each pixel's hit, for
        the noise model's dark and specular dropouts.
        """
        ss = np.random.SeedSequence([self.seed, int(frame_index)])
        depth_rng, color_rng = (np.random.default_rng(s) for s in ss.spawn(2))
        if self.noise is not None:
            kw: dict[str, np.ndarray] = {}
            if self.noise.uses_surface:
                grey = cv2.cvtColor(surface[0], cv2.COLOR_BGR2GRAY)
                kw["albedo"] = grey.astype(np.float32) * np.float32(1.0 / 255.0)
                kw["specular"] = np.take(self._specular, surface[1])
            depth = self.noise.apply(
                depth_clean, depth_rng, cos_incidence=cos_inc, fx_px=intr.fx, **kw
            )
        else:
            mm = np.rint(np.nan_to_num(depth_clean, nan=0.0) * np.float32(intr.depth_scale))
            depth = np.clip(mm, 0, 65535).astype(np.uint16)
        if self.color is not None:
            image = self.color.apply(image, color_rng)
        return depth, image

    # ----------------------------------------------------------------------------------------

    def _surface(
        self,
        face: np.ndarray,
        t: np.ndarray,
        o: np.ndarray,
        d: tuple[np.ndarray, np.ndarray, np.ndarray],
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Exact surface quantities of rays that hit `face` at depth `t`.

        Args:
            face: (N,) face index (the sentinel for misses).
            t: (N,) depth of the hit, metres (finite; 0 for misses).
            o: (3,) camera centre, world.
            d: (N,) x, y, z of the world ray directions (camera z component 1).

        Returns:
            u, v (texture coordinates, unwrapped), n . d (face normal . ray direction) and the
            Lambert + ambient shade, each (N,) float32.
        """
        f32 = np.float32
        tab = self._faces

        def col(k: int) -> np.ndarray:
            return np.take(tab[k], face)

        nx, ny, nz = col(_NX), col(_NY), col(_NZ)
        ndd = nx * d[0] + ny * d[1] + nz * d[2]
        px = o[0] + d[0] * t
        py = o[1] + d[1] * t
        pz = o[2] + d[2] * t
        u = col(_AU) * px + col(_AU + 1) * py + col(_AU + 2) * pz + col(_AU + 3)
        v = col(_AV) * px + col(_AV + 1) * py + col(_AV + 2) * pz + col(_AV + 3)
        # Lambert + ambient from the point light, normals turned toward the camera.
        light = self.scene.light
        lx = f32(light.position_m[0]) - px
        ly = f32(light.position_m[1]) - py
        lz = f32(light.position_m[2]) - pz
        ndl = nx * lx + ny * ly + nz * lz
        ndl /= np.sqrt(lx * lx + ly * ly + lz * lz) + f32(1e-9)
        ndl *= np.where(ndd > 0, f32(-1.0), f32(1.0))
        shade = f32(light.ambient) + f32(light.diffuse) * np.maximum(ndl, f32(0.0))
        return u, v, ndd, shade

    def _adaptive(
        self, grid: _RayGrid, o: np.ndarray, d: tuple[np.ndarray, np.ndarray, np.ndarray]
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
        """Adaptive cast: the lattice, then exact rays only where a cell spans several faces.

        Inside a cell whose four lattice samples hit one planar face, 1/t, u/t, v/t and n . d
        are affine in the pixel coordinates, so bilinear interpolation of the samples gives
        them exactly; the smooth shade is interpolated the same way.

        Returns:
            face, t, u, v, n . d, shade (each (N,)) and the number of rays cast.
        """
        f32 = np.float32
        dx, dy, dz = d
        c = grid.coarse
        face_c, t_c = self._cast(o, dx[c], dy[c], dz[c])
        hit_c = face_c != self._n_faces
        t_c = np.where(hit_c, t_c, f32(0.0))
        u_c, v_c, ndd_c, sh_c = self._surface(face_c, t_c, o, (dx[c], dy[c], dz[c]))
        inv_c = np.zeros_like(t_c)
        np.divide(f32(1.0), t_c, out=inv_c, where=hit_c)
        hc, wc = grid.coarse_shape
        up = [
            cv2.remap(q.reshape(hc, wc), grid.map_x, grid.map_y, cv2.INTER_LINEAR).reshape(-1)
            for q in (inv_c, u_c * inv_c, v_c * inv_c, ndd_c, sh_c)
        ]
        F = face_c.reshape(hc, wc)
        same = (
            (F[:-1, :-1] == F[1:, :-1]) & (F[:-1, :-1] == F[:-1, 1:]) & (F[:-1, :-1] == F[1:, 1:])
        )
        uniform = np.zeros((hc, wc), bool)
        uniform[:-1, :-1] = same
        face = np.take(face_c, grid.cell)
        is_sample = grid.sample_of >= 0
        exact = ~np.take(uniform.reshape(-1), grid.cell)
        exact &= ~is_sample
        face[is_sample] = face_c  # lattice samples are exact already
        idx = np.flatnonzero(exact)
        d_e = (dx[idx], dy[idx], dz[idx])
        face_e, t_e = self._cast(o, *d_e)
        t_e = np.where(face_e != self._n_faces, t_e, f32(0.0))
        u_e, v_e, ndd_e, sh_e = self._surface(face_e, t_e, o, d_e)
        face[idx] = face_e
        inv, ut, vt, ndd, shade = up
        t = np.zeros_like(inv)
        np.divide(f32(1.0), inv, out=t, where=inv > 0)
        t[is_sample] = t_c
        u = ut * t
        v = vt * t
        t[idx], u[idx], v[idx], ndd[idx], shade[idx] = t_e, u_e, v_e, ndd_e, sh_e
        return face, t, u, v, ndd, shade, int(face_c.size + idx.size)

    def _shade(
        self,
        face: np.ndarray,
        t: np.ndarray,
        u: np.ndarray,
        v: np.ndarray,
        shade: np.ndarray,
        ray_norm: np.ndarray,
        cos_inc: np.ndarray,
        intr: CameraIntrinsics,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Textured, shaded colour per ray, (N, 3) uint8 BGR; the albedo and material read.

        Args:
            face: (N,) face index per ray (the sentinel for misses).
            t: (N,) depth of the hit (0 for misses), metres.
            u, v: (N,) texture coordinates (unwrapped; repeats are folded here).
            shade: (N,) Lambert + ambient factor.
            ray_norm: (N,) length of the ray direction.
            cos_inc: (N,) |cos| of the incidence angle.
            intr: intrinsics (focal length for the mip footprint).
        """
        f32 = np.float32
        tab = self._faces
        s = self._size
        u = u - np.floor(u)
        v = v - np.floor(v)
        x0 = np.minimum((u * s).astype(np.int32), s - 1)
        y0 = np.minimum((v * s).astype(np.int32), s - 1)
        # Mip level: log2 of the texels one pixel covers on the surface, rounded.
        footprint = np.take(tab[_DENSITY], face) * t
        footprint *= ray_norm
        footprint /= np.maximum(cos_inc, f32(0.25)) * f32(intr.fx)
        level = np.zeros(t.shape[0], np.int32)
        for k in range(1, self._n_levels):
            level += footprint > f32(2.0 ** (k - 0.5))
        sk = np.right_shift(np.int32(s), level)
        mat = np.take(tab[_MATERIAL], face).astype(np.int32)
        idx = (mat * sk + (y0 >> level)) * sk + (x0 >> level)
        idx += np.take(self._level_offset, level)
        # cv2 works row by row: give it image-shaped (H, W, C) arrays, not (N, 1, C).
        rows = intr.height
        bgra = np.take(self._atlas, idx).view(np.uint8).reshape(rows, -1, 4)
        albedo = cv2.cvtColor(bgra, cv2.COLOR_BGRA2BGR)
        s8 = np.clip(shade * f32(128.0), 0, 255).astype(np.uint8).reshape(rows, -1)
        lit = cv2.multiply(albedo, cv2.merge([s8, s8, s8]), scale=1.0 / 128.0).reshape(-1, 3)
        return lit, albedo, mat

    def _ground_truth(
        self,
        T_wc: np.ndarray,
        T_wb: np.ndarray,
        instance: np.ndarray,
        depth_clean: np.ndarray,
        grid: _RayGrid,
        intr: CameraIntrinsics,
    ) -> list[GroundTruthObject]:
        """Ground truth of every object at least partly in view."""
        H, W = instance.shape
        T_cw = np.linalg.inv(T_wc)
        T_bw = np.linalg.inv(T_wb)
        K = intr.matrix()
        n_ids = 1 + max((o.instance_id for o in self.scene.objects), default=0)
        counts = np.bincount(instance.reshape(-1), minlength=n_ids)
        right_xy = T_wc[:2, 0]
        base_right_xy = -T_wb[:2, 1]
        out: list[GroundTruthObject] = []
        for obj in self.scene.objects:
            alone = self._alone_pixels(obj, T_wc, T_cw, instance, depth_clean, grid, intr)
            if alone == 0:
                continue
            visible = int(counts[obj.instance_id])
            cw = obj.box.corners()
            cc = cw @ T_cw[:3, :3].T + T_cw[:3, 3]
            in_front = bool(np.all(cc[:, 2] > 1e-6))
            with np.errstate(divide="ignore", invalid="ignore"):
                proj = cc @ K.T
                px = proj[:, :2] / proj[:, 2:3]
            umin, vmin = px.min(axis=0)
            umax, vmax = px.max(axis=0)
            rect = np.array([[umin, vmin], [umax, vmin], [umax, vmax], [umin, vmax]])
            inside = umin >= -0.5 and vmin >= -0.5 and umax <= W - 0.5 and vmax <= H - 0.5
            c_w = np.asarray(obj.box.center_m)
            ln, wd, ht = (float(x) for x in obj.box.size_lwh)
            out.append(
                GroundTruthObject(
                    label=obj.label,
                    instance_id=obj.instance_id,
                    center_cam=c_w @ T_cw[:3, :3].T + T_cw[:3, 3],
                    size_lwh=(ln, wd, ht),
                    yaw_deg=_axis_yaw_deg(right_xy, obj.box.yaw_rad),
                    corners_cam=cc,
                    center_base=c_w @ T_bw[:3, :3].T + T_bw[:3, 3],
                    yaw_from_base_right_deg=_axis_yaw_deg(base_right_xy, obj.box.yaw_rad),
                    corners_px=rect,
                    projected_corners_px=px,
                    visible_fraction=min(1.0, visible / alone),
                    distance_m=float(np.min(np.linalg.norm(cc, axis=1))),
                    affordance=dict(obj.affordance),
                    visible_px=visible,
                    alone_px=alone,
                    in_front=in_front,
                    truncated=not (in_front and inside),
                )
            )
        return out

    def _alone_pixels(
        self,
        obj: SceneObject,
        T_wc: np.ndarray,
        T_cw: np.ndarray,
        instance: np.ndarray,
        depth_clean: np.ndarray,
        grid: _RayGrid,
        intr: CameraIntrinsics,
    ) -> int:
        """Pixels the object would cover with nothing else in the scene (inside the image).

        Pixels the object already owns count directly. Of the others only those that could hide
        it are re-cast against the object alone: inside the convex hull of its projected
        vertices, and with a first hit nearer than the object's farthest vertex (a farther first
        hit proves the ray misses the object, or the object would have been hit first).
        """
        H, W = instance.shape
        vc = obj.mesh.vertices @ T_cw[:3, :3].T + T_cw[:3, 3]
        near = 0.02
        z = vc[:, 2]
        if np.all(z <= near):
            return 0
        far = float(np.max(z)) + 0.01
        pts = vc[z > near]
        if np.any(z <= near):
            # Clip the mesh at the near plane: its visible part projects inside the hull of
            # the remaining vertices and of the edge crossings.
            e = obj.mesh.triangles[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
            cross = (z[e[:, 0]] > near) != (z[e[:, 1]] > near)
            a, b = vc[e[cross, 0]], vc[e[cross, 1]]
            s = (near - a[:, 2]) / (b[:, 2] - a[:, 2])
            pts = np.concatenate([pts, a + s[:, None] * (b - a)])
        uu = intr.fx * pts[:, 0] / pts[:, 2] + intr.cx
        vv = intr.fy * pts[:, 1] / pts[:, 2] + intr.cy
        u0 = max(0, int(np.floor(max(uu.min(), -1.0))) - 1)
        v0 = max(0, int(np.floor(max(vv.min(), -1.0))) - 1)
        u1 = min(W, int(np.ceil(min(uu.max(), W + 1.0))) + 2)
        v1 = min(H, int(np.ceil(min(vv.max(), H + 1.0))) + 2)
        if u0 >= u1 or v0 >= v1:
            return 0
        hull: np.ndarray | None = None
        if np.abs(uu).max() < 8 * W and np.abs(vv).max() < 8 * H:  # fixed-point range
            hull = cv2.convexHull(np.round(np.stack([uu - u0, vv - v0], 1) * 16).astype(np.int32))
        region = instance[v0:v1, u0:u1]
        own = region == obj.instance_id
        n_own = int(np.count_nonzero(own))
        cand = ~own & ~(depth_clean[v0:v1, u0:u1] > far)  # NaN (no hit) stays a candidate
        if hull is not None:
            poly = np.zeros(region.shape, np.uint8)
            cv2.fillConvexPoly(poly, hull, 1, lineType=cv2.LINE_8, shift=4)
            cand &= cv2.dilate(poly, np.ones((3, 3), np.uint8)).astype(bool)
        rows, cols = np.nonzero(cand)
        if rows.size == 0:
            return n_own
        flat = (rows + v0) * W + (cols + u0)
        R = T_wc[:3, :3].astype(np.float32)
        xs, ys = grid.x[flat], grid.y[flat]
        rays = np.empty((flat.size, 6), np.float32)
        rays[:, :3] = T_wc[:3, 3].astype(np.float32)
        for i in range(3):
            rays[:, 3 + i] = R[i, 0] * xs + R[i, 1] * ys + R[i, 2]
        geom = (
            self._alone[obj.instance_id]
            .cast_rays(_from_numpy(rays), nthreads=self.threads)["geometry_ids"]
            .numpy()
        )
        return n_own + int(np.count_nonzero(geom != _INVALID))
