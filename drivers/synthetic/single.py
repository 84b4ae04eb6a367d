"""Single-object scenes for the 3D benchmark: one object at a set distance and yaw, occluded."""

from __future__ import annotations

import math
from typing import Any

import cv2
import numpy as np
from wheelchair_perception.schemas.frames import CameraIntrinsics, CameraMount

from .furniture import LABELS, make_object
from .materials import MaterialLibrary
from .mesh import FaceSpec, GroundTruthBox, Light, Mesh, Scene, SceneObject, cuboid
from .scene import WALL_HEIGHT_M, _finish, _slab, _wall, log


def yaw_world_from_camera(yaw_deg: float, chair_yaw_rad: float = 0.0) -> float:
    """World heading (rad) of a length axis that has camera yaw `yaw_deg` for a chair at yaw.

    The camera's horizontal right axis is the chair's -y, i.e. world heading chair_yaw - 90°.
    """
    return chair_yaw_rad - math.pi / 2 + math.radians(yaw_deg)


def _nearest_corner_distance(box: GroundTruthBox, camera_xyz: np.ndarray) -> float:
    return float(np.min(np.linalg.norm(box.corners() - camera_xyz, axis=1)))


def _centre_x_at_distance(
    probe: GroundTruthBox, yaw_w: float, cam: np.ndarray, distance_m: float, what: str
) -> float:
    """Centre x on the world x axis putting the box's nearest corner distance_m from cam."""
    length, w, h = probe.size_lwh

    def box_at(x: float) -> GroundTruthBox:
        return GroundTruthBox((x, 0.0, h / 2), (length, w, h), yaw_w)

    # Start where the whole box is ahead of the camera: from there on the nearest-corner
    # distance grows monotonically with x.
    lo = float(cam[0] + 0.05 - (box_at(0.0).corners()[:, 0].min()))
    hi = lo + 60.0
    nearest = _nearest_corner_distance(box_at(lo), cam)
    if nearest > distance_m:
        raise ValueError(
            f"distance_m={distance_m}: {what} deg cannot be that close to a "
            f"camera {cam[2]:.2f} m high (nearest possible {nearest:.2f} m)"
        )
    for _ in range(60):
        mid = (lo + hi) / 2
        if _nearest_corner_distance(box_at(mid), cam) < distance_m:
            lo = mid
        else:
            hi = mid
    return (lo + hi) / 2


def _single_room(
    lib: MaterialLibrary,
    target: SceneObject,
    x_c: float,
    size_lwh: tuple[float, float, float],
    yaw_w: float,
    back_wall_gap_m: float | None,
) -> Mesh:
    """Floor, the door's own wall (a door only) and the back wall of a single-object scene."""
    label = target.label
    length, _, h = size_lwh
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
    return Mesh.concat(parts)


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
    x_c = _centre_x_at_distance(probe.box, yaw_w, cam, distance_m, f"a {label} at yaw {yaw_deg}")
    target = make_object(lib, label, 1, x_c, 0.0, yaw_w, **params)
    room = _single_room(lib, target, x_c, probe.box.size_lwh, yaw_w, back_wall_gap_m)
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


def _alone_silhouette(
    lib: MaterialLibrary, target: SceneObject, mount: CameraMount, intrinsics: CameraIntrinsics
) -> tuple[np.ndarray, int, int, int]:
    """The target's pixels rendered alone (by the renderer that later measures them).

    Returns the hit mask cropped to their bounding box, the crop's top row and left column,
    and the number of pixels.
    """
    from .render import Renderer

    alone = Scene("alone", Mesh.empty(), [target], lib, Light())
    res = Renderer(alone, intrinsics=intrinsics, mount=mount, noise=None).render((0.0, 0.0, 0.0))
    hit = res.instance_ids == target.instance_id
    n_alone = int(hit.sum())
    if n_alone == 0:
        raise ValueError("occlusion requested but the object is not in view")
    rows, cols = np.nonzero(hit)
    r0, c0 = int(rows.min()), int(cols.min())
    return hit[r0 : int(rows.max()) + 1, c0 : int(cols.max()) + 1], r0, c0, n_alone


def _occluder(
    lib: MaterialLibrary, x_front: float, thick: float, y0: float, y1: float, height: float
) -> SceneObject:
    """The grey occluder box spanning x_front..x_front + thick and y0..y1 on the floor."""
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
    return SceneObject("occluder", 2, mesh, box, {})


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
    hit_crop, r0, c0, n_alone = _alone_silhouette(lib, target, mount, intrinsics)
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
    occ = _occluder(lib, x_front, thick, *slab(edge), height)
    achieved = covered(edge)
    log.info(
        "event=occluder_fitted requested=%.3f achieved=%.3f side=%s",
        fraction,
        achieved,
        "left" if from_left else "right",
    )
    return occ, achieved
