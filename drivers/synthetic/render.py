"""Ray-cast RGB-D renderer of a synthetic Scene with per-object ground truth (Open3D)."""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
import open3d as o3d

from drivers.synthetic.noise import ColorEffects, KinectNoise
from drivers.synthetic.scene import Light, Mesh, Scene, SceneObject, o3d_tensor, pose_matrix
from schemas.frames import CameraIntrinsics, CameraMount, RgbdFrame

log = logging.getLogger(__name__)

ChairPose = tuple[float, float, float]
"""Chair (base) pose on the floor: (x_m, y_m, yaw_rad) in the world frame."""

KINECT_V1 = CameraIntrinsics.kinect_v1()
DEFAULT_MOUNT = CameraMount()
KINECT_NOISE = KinectNoise()

_INVALID = o3d.t.geometry.RaycastingScene.INVALID_ID


def wrap_axis_deg(angle_deg: float) -> float:
    """Wrap the heading of an (undirected) axis to (-90, 90] degrees."""
    return float(90.0 - ((90.0 - angle_deg) % 180.0))


def chair_to_world(chair_pose: ChairPose) -> np.ndarray:
    """4x4 transform taking base-frame points to the world for a chair pose (x, y, yaw)."""
    x, y, yaw = chair_pose
    return pose_matrix(float(x), float(y), float(yaw))


def _axis_yaw_deg(reference_xy: np.ndarray, heading_rad: float) -> float:
    """Heading of an axis relative to a horizontal reference direction, CCW about up, wrapped."""
    ref = math.atan2(float(reference_xy[1]), float(reference_xy[0]))
    return wrap_axis_deg(math.degrees(heading_rad - ref))


@dataclass
class GroundTruthObject:
    """Ground truth of one object in one rendered frame.

    Attributes:
        label: class name.
        instance_id: value of this object's pixels in `RenderResult.instance_ids`.
        center_cam: (3,) box centre, camera optical frame, metres.
        size_lwh: (length, width, height), metres, length >= width.
        yaw_deg: heading of the box's length axis relative to the camera's horizontal right
            axis, CCW seen from above, wrapped to (-90, 90]; 0 = parallel to the image rows.
        corners_cam: (8, 3) box corners, camera frame, metres: bottom 4 CCW seen from above
            (starting at the object's front-left), then the top 4 in the same order.
        center_base: (3,) box centre in the chair's base frame, metres.
        yaw_base_deg: the same yaw measured from the base -y axis (equals yaw_deg without
            camera roll).
        corners_px: (4, 2) TL, TR, BR, BL of the axis-aligned rectangle around
            projected_corners_px, pixels (not clipped to the image).
        projected_corners_px: (8, 2) corners_cam projected through K, pixels.
        visible_fraction: pixels where the object is the first hit / pixels it covers when
            rendered alone (both counted inside the image).
        distance_m: camera optical centre to the nearest box corner, metres.
        affordance: class ground truth (door: opening_width_m …; desk: knee_height_m,
            knee_width_m …; bed: free_side, free_space_m …).
        visible_px: pixels where the object is the first hit.
        alone_px: pixels the object covers when rendered alone.
        in_front: every box corner is in front of the camera (z > 0); when False the
            projected corners are not meaningful.
        truncated: some box corner projects outside the image (or lies behind the camera).
    """

    label: str
    instance_id: int
    center_cam: np.ndarray
    size_lwh: tuple[float, float, float]
    yaw_deg: float
    corners_cam: np.ndarray
    center_base: np.ndarray
    yaw_base_deg: float
    corners_px: np.ndarray
    projected_corners_px: np.ndarray
    visible_fraction: float
    distance_m: float
    affordance: dict[str, Any] = field(default_factory=dict)
    visible_px: int = 0
    alone_px: int = 0
    in_front: bool = True
    truncated: bool = False

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (arrays as nested lists)."""
        out: dict[str, Any] = {}
        for k, v in self.__dict__.items():
            if isinstance(v, np.ndarray):
                out[k] = v.tolist()
            elif isinstance(v, tuple):
                out[k] = [float(x) for x in v]
            elif isinstance(v, dict):
                out[k] = dict(v)
            else:
                out[k] = v
        return out

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> GroundTruthObject:
        """Inverse of to_dict."""
        arrays = ("center_cam", "corners_cam", "center_base", "corners_px", "projected_corners_px")
        kw = dict(d)
        for k in arrays:
            kw[k] = np.asarray(kw[k], dtype=np.float64)
        kw["size_lwh"] = tuple(float(x) for x in kw["size_lwh"])
        return cls(**kw)


@dataclass
class RenderResult:
    """One rendered RGB-D frame with its ground truth.

    Attributes:
        color: (H, W, 3) uint8 BGR.
        depth: (H, W) uint16 depth in 1/depth_scale m (millimetres), with sensor noise; 0 = no
            reading.
        depth_clean_m: (H, W) float32 exact depth along the optical axis, metres; NaN = no hit.
        instance_ids: (H, W) int32 id of the first-hit object per pixel; 0 = room / nothing.
        objects: ground truth of the objects (at least partly) in view.
        chair_pose: (x_m, y_m, yaw_rad) the frame was rendered from.
        intrinsics: camera intrinsics.
        mount: camera mount (camera-to-base transform).
        world_from_camera: 4x4 camera-to-world transform.
    """

    color: np.ndarray
    depth: np.ndarray
    depth_clean_m: np.ndarray
    instance_ids: np.ndarray
    objects: list[GroundTruthObject]
    chair_pose: ChairPose
    intrinsics: CameraIntrinsics
    mount: CameraMount
    world_from_camera: np.ndarray

    def frame(self, seq: int, stamp_ns: int, robot: str = "jiaolong") -> RgbdFrame:
        """This render as a wire RgbdFrame (mount included)."""
        return RgbdFrame.from_arrays(
            self.color,
            self.depth,
            self.intrinsics,
            seq=seq,
            stamp_ns=stamp_ns,
            robot=robot,
            mount=self.mount,
        )

    def object(self, label: str) -> GroundTruthObject | None:
        """The first ground-truth object with that label, or None."""
        return next((o for o in self.objects if o.label == label), None)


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
    """Camera-frame ray directions per pixel (z = 1, so t_hit = depth), as contiguous columns."""

    height: int
    width: int
    x: np.ndarray  # (N,) float32
    y: np.ndarray  # (N,) float32
    norm: np.ndarray  # (N,) float32 |(x, y, 1)|

    @classmethod
    def make(cls, intr: CameraIntrinsics) -> _RayGrid:
        u, v = np.meshgrid(
            np.arange(intr.width, dtype=np.float64), np.arange(intr.height, dtype=np.float64)
        )
        x = ((u - intr.cx) / intr.fx).reshape(-1)
        y = ((v - intr.cy) / intr.fy).reshape(-1)
        norm = np.sqrt(x * x + y * y + 1.0)
        return cls(
            intr.height,
            intr.width,
            x.astype(np.float32),
            y.astype(np.float32),
            norm.astype(np.float32),
        )

    def directions(self, R: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World-frame components (dx, dy, dz) of the rays for camera rotation R (3x3)."""
        r = R.astype(np.float32)
        dx, dy, dz = (r[i, 0] * self.x + r[i, 1] * self.y + r[i, 2] for i in range(3))
        return dx, dy, dz


class Renderer:
    """Renders colour, noisy depth, instance ids and ground truth of a Scene.

    The ray-casting structure is built once per scene. Colour: each hit's texture is looked up
    through its triangle's UVs (barycentric interpolation; nearest texel of the mip level that
    matches the pixel's footprint), times Lambert + ambient shading from the scene's point
    light, evaluated per vertex and interpolated (Gouraud; faces are gridded finely enough for
    that; no cast shadows). Every surface is a face of a closed box seen from outside, so the
    diffuse shading does not depend on the viewpoint and is computed once, here.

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
        self._cam_to_base = mount.camera_to_base()
        self._grids: dict[CameraIntrinsics, _RayGrid] = {}
        self.timings_ms: dict[str, float] = {}
        """Stage times of the last render, milliseconds."""

        self._rc = o3d.t.geometry.RaycastingScene()
        meshes: list[tuple[int, Mesh]] = []
        if scene.room.n_triangles:
            meshes.append((0, scene.room))
        meshes += [(o.instance_id, o.mesh) for o in scene.objects]
        offsets: list[int] = []
        inst: list[int] = []
        n_tri = 0
        for iid, m in meshes:
            gid = _add_mesh(self._rc, m)
            if gid != len(offsets):
                raise RuntimeError(f"Open3D geometry id {gid}: expected {len(offsets)}")
            offsets.append(n_tri)
            inst.append(iid)
            n_tri += m.n_triangles
        # Misses (geometry id -1 as int32) read the sentinel entries at the end of each table.
        self._geom_offset = np.asarray([*offsets, n_tri + 1], np.intp)
        self._geom_instance = np.asarray([*inst, 0], np.int32)
        self._n_tri = n_tri
        all_mesh = Mesh.concat(m for _, m in meshes)
        self._tab = self._triangle_table(all_mesh, scene.light)
        self._tri_material = np.append(all_mesh.material, 0).astype(np.int32)
        # Texture atlas: every material and mip level packed as BGRA uint32 in one flat array;
        # level k of material m starts at level_offset[k] + m * (S >> k)^2.
        mats = scene.materials.materials
        self._size = scene.materials.size_px
        self._n_levels = len(mats[0].levels) if mats else 1
        chunks, level_offset, pos = [], [], 0
        for k in range(self._n_levels):
            level_offset.append(pos)
            for mt in mats:
                lv = mt.levels[k]
                bgra = np.zeros((lv.shape[0] * lv.shape[1], 4), np.uint8)
                bgra[:, :3] = lv.reshape(-1, 3)
                chunks.append(bgra.view(np.uint32).reshape(-1))
                pos += chunks[-1].size
        self._atlas = np.concatenate(chunks) if chunks else np.zeros(1, np.uint32)
        self._level_offset = np.asarray(level_offset, np.int32)
        self._background = np.asarray(scene.background_bgr, np.uint8)
        # Each object alone, to count the pixels it would cover without occluders.
        self._alone: dict[int, o3d.t.geometry.RaycastingScene] = {}
        for o in scene.objects:
            rc = o3d.t.geometry.RaycastingScene()
            _add_mesh(rc, o.mesh)
            self._alone[o.instance_id] = rc
        log.debug(
            "renderer ready scene=%s triangles=%d materials=%d size=%dx%d",
            scene.name,
            n_tri,
            len(mats),
            intrinsics.width,
            intrinsics.height,
        )

    @staticmethod
    def _triangle_table(mesh: Mesh, light: Light) -> np.ndarray:
        """(10, T + 1) float32 per-triangle rows, one sentinel column (zeros) for misses.

        Rows: u0, u1 - u0, u2 - u0, v0, v1 - v0, v2 - v0 (texture coordinates of the corners),
        s0, s1 - s0, s2 - s0 (Lambert + ambient shade at the corners), texel density.
        """
        n = mesh.n_triangles
        tab = np.zeros((10, n + 1), np.float32)
        if n == 0:
            return tab
        uv = mesh.uvs.astype(np.float64)
        for row, c in ((0, 0), (3, 1)):
            tab[row, :n] = uv[:, 0, c]
            tab[row + 1, :n] = uv[:, 1, c] - uv[:, 0, c]
            tab[row + 2, :n] = uv[:, 2, c] - uv[:, 0, c]
        p = mesh.vertices[mesh.triangles]  # (T, 3 corners, 3)
        nrm = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True) + 1e-12
        to_l = np.asarray(light.position_m, np.float64)[None, None, :] - p
        to_l /= np.linalg.norm(to_l, axis=2, keepdims=True) + 1e-12
        lam = np.maximum(np.einsum("tk,tck->tc", nrm, to_l), 0.0)
        shade = light.ambient + light.diffuse * lam  # (T, 3)
        tab[6, :n] = shade[:, 0]
        tab[7, :n] = shade[:, 1] - shade[:, 0]
        tab[8, :n] = shade[:, 2] - shade[:, 0]
        tab[9, :n] = mesh.texel_density
        return tab

    # ----------------------------------------------------------------------------------------

    def _grid(self, intr: CameraIntrinsics) -> _RayGrid:
        g = self._grids.get(intr)
        if g is None:
            if len(self._grids) >= 8:  # training views use a new crop per view
                self._grids.pop(next(iter(self._grids)))
            g = self._grids[intr] = _RayGrid.make(intr)
        return g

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
            fwd = world_from_base[:3, 0]
            chair_pose = (
                float(world_from_base[0, 3]),
                float(world_from_base[1, 3]),
                math.atan2(float(fwd[1]), float(fwd[0])),
            )
        grid = self._grid(intr)
        dx, dy, dz = grid.directions(T_wc[:3, :3])
        o = T_wc[:3, 3].astype(np.float32)
        ones = np.ones((H, W), np.float32)
        rays = cv2.merge(
            [ones * o[0], ones * o[1], ones * o[2]] + [c.reshape(H, W) for c in (dx, dy, dz)]
        ).reshape(-1, 6)
        t1 = time.perf_counter()
        ans = self._rc.cast_rays(_from_numpy(rays), nthreads=self.threads)
        t2 = time.perf_counter()
        geom = ans["geometry_ids"].numpy().view(np.int32)
        t_hit = ans["t_hit"].numpy()
        hit = geom != -1
        all_hit = bool(hit.all())
        tri = np.take(self._geom_offset, geom) + ans["primitive_ids"].numpy().view(np.int32)
        if all_hit:
            t = t_hit
        else:
            tri[~hit] = self._n_tri
            t = np.where(hit, t_hit, np.float32(0.0))
        depth_clean = np.where(hit, t_hit, np.float32(np.nan)).reshape(H, W)
        instance = np.take(self._geom_instance, geom).reshape(H, W)
        b1, b2 = (c.reshape(-1) for c in cv2.split(ans["primitive_uvs"].numpy().reshape(H, W, 2)))
        nx, ny, nz = (
            c.reshape(-1) for c in cv2.split(ans["primitive_normals"].numpy().reshape(H, W, 3))
        )
        cos_inc = np.abs(nx * dx + ny * dy + nz * dz) / grid.norm
        image = self._shade(tri, b1, b2, t, grid.norm, cos_inc, intr).reshape(H, W, 3)
        if not all_hit:
            image[~hit.reshape(H, W)] = self._background

        t3 = time.perf_counter()
        ss = np.random.SeedSequence([self.seed, int(frame_index)])
        depth_rng, color_rng = (np.random.default_rng(s) for s in ss.spawn(2))
        if self.noise is not None:
            depth = self.noise.apply(
                depth_clean, depth_rng, cos_incidence=cos_inc.reshape(H, W), fx_px=intr.fx
            )
        else:
            mm = np.rint(np.nan_to_num(depth_clean, nan=0.0) * np.float32(intr.depth_scale))
            depth = np.clip(mm, 0, 65535).astype(np.uint16)
        if self.color is not None:
            image = self.color.apply(image, color_rng)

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

    # ----------------------------------------------------------------------------------------

    def _shade(
        self,
        tri: np.ndarray,
        b1: np.ndarray,
        b2: np.ndarray,
        t: np.ndarray,
        ray_norm: np.ndarray,
        cos_inc: np.ndarray,
        intr: CameraIntrinsics,
    ) -> np.ndarray:
        """Textured, shaded colour per ray, (N, 3) uint8 BGR.

        Args:
            tri: (N,) global triangle index per ray (the sentinel for misses).
            b1, b2: (N,) barycentric weights of triangle corners 1 and 2.
            t: (N,) depth of the hit (0 for misses), metres.
            ray_norm: (N,) length of the ray direction (z = 1).
            cos_inc: (N,) |cos| of the incidence angle.
            intr: intrinsics (focal length for the mip footprint).
        """
        f32 = np.float32
        tab = self._tab

        def interp(row: int) -> np.ndarray:
            return (
                np.take(tab[row], tri)
                + b1 * np.take(tab[row + 1], tri)
                + b2 * np.take(tab[row + 2], tri)
            )

        s = self._size
        u = interp(0)
        v = interp(3)
        u -= np.floor(u)
        v -= np.floor(v)
        x0 = np.minimum((u * f32(s)).astype(np.int32), s - 1)
        y0 = np.minimum((v * f32(s)).astype(np.int32), s - 1)
        # Mip level: log2 of the texels one pixel covers on the surface, rounded.
        footprint = np.take(tab[9], tri) * t
        footprint *= ray_norm
        footprint /= np.maximum(cos_inc, f32(0.25)) * f32(intr.fx)
        level = np.zeros(tri.shape[0], np.int32)
        for k in range(1, self._n_levels):
            level += footprint > f32(2.0 ** (k - 0.5))
        sk = np.right_shift(np.int32(s), level)
        idx = (np.take(self._tri_material, tri) * sk + (y0 >> level)) * sk + (x0 >> level)
        idx += np.take(self._level_offset, level)
        bgra = np.take(self._atlas, idx).view(np.uint8).reshape(-1, 1, 4)
        albedo = cv2.cvtColor(bgra, cv2.COLOR_BGRA2BGR)
        shade = np.clip(interp(6) * f32(128.0), 0, 255).astype(np.uint8).reshape(-1, 1)
        return cv2.multiply(albedo, cv2.merge([shade, shade, shade]), scale=1.0 / 128.0).reshape(
            -1, 3
        )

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
                    yaw_base_deg=_axis_yaw_deg(base_right_xy, obj.box.yaw_rad),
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
        if np.all(vc[:, 2] <= 1e-3):
            return 0
        far = float(np.max(vc[:, 2])) + 0.01
        hull: np.ndarray | None = None
        if np.any(vc[:, 2] <= 0.05):
            u0, v0, u1, v1 = 0, 0, W, H
        else:
            uu = intr.fx * vc[:, 0] / vc[:, 2] + intr.cx
            vv = intr.fy * vc[:, 1] / vc[:, 2] + intr.cy
            u0 = max(0, int(np.floor(uu.min())) - 1)
            v0 = max(0, int(np.floor(vv.min())) - 1)
            u1 = min(W, int(np.ceil(uu.max())) + 2)
            v1 = min(H, int(np.ceil(vv.max())) + 2)
            if u0 >= u1 or v0 >= v1:
                return 0
            pts = np.stack([uu - u0, vv - v0], 1)
            hull = cv2.convexHull(np.round(pts * 16).astype(np.int32))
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
