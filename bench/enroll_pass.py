"""Synthetic passes for the enrolment benchmark: a camera moving around one object."""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np
from wheelchair_perception.drivers.synthetic.furniture import make_object
from wheelchair_perception.drivers.synthetic.materials import MaterialLibrary
from wheelchair_perception.drivers.synthetic.mesh import (
    FaceSpec,
    GroundTruthBox,
    Light,
    Mesh,
    Scene,
    SceneObject,
    cuboid,
    pose_matrix,
)
from wheelchair_perception.drivers.synthetic.render import Renderer
from wheelchair_perception.drivers.synthetic.scene import WALL_HEIGHT_M, _slab
from wheelchair_perception.drivers.synthetic.truth import RenderResult
from wheelchair_perception.drivers.synthetic.views import view_camera
from wheelchair_perception.schemas.frames import CameraMount, RgbdFrame

#: The object's centre on the floor, world metres (the camera orbits it).
OBJECT_XY = (3.0, 0.0)
#: The printed carton no benchmark model knows (its photos are clutter textures only), metres.
CARTON_SIZE_LWH = (0.6, 0.4, 0.8)
#: Labels :func:`object_scene` builds: the synthetic furniture and the carton.
CARTON = "carton"


def _carton(lib: MaterialLibrary, x: float, y: float, yaw: float) -> SceneObject:
    """A carton printed with photos that no benchmark class uses (clock front, cat sides)."""
    faces = {
        "front": FaceSpec("clutter_clock"),
        "back": FaceSpec("clutter_clock"),
        "left": FaceSpec("clutter_print"),
        "right": FaceSpec("clutter_print"),
        "top": FaceSpec("clutter_poster"),
    }
    size = CARTON_SIZE_LWH
    mesh = cuboid(lib, size, (0.0, 0.0, size[2] / 2), faces=faces, skip=("bottom",))
    box = GroundTruthBox((x, y, size[2] / 2), size, yaw)
    return SceneObject(CARTON, 1, mesh.transformed(pose_matrix(x, y, yaw)), box, {})


@dataclass(frozen=True)
class Pose:
    """One camera pose around the object: yaw (deg), pitch down (deg), distance (m)."""

    yaw_deg: float
    pitch_deg: float
    distance_m: float


def object_scene(label: str, seed: int = 0) -> Scene:
    """One object (a synthetic furniture label or ``carton``) on a floor in front of a back
    wall, its front toward world -x."""
    lib = MaterialLibrary(seed=seed)
    if label == CARTON:
        obj = _carton(lib, OBJECT_XY[0], OBJECT_XY[1], -math.pi / 2)
    else:
        obj = make_object(lib, label, 1, OBJECT_XY[0], OBJECT_XY[1], -math.pi / 2)
    far = OBJECT_XY[0] + 2.5
    room = Mesh.concat(
        [
            _slab(lib, -3.0, far + 1.0, -8.0, 8.0, 0.0, "floor"),
            cuboid(
                lib,
                (0.1, 16.0, WALL_HEIGHT_M),
                (far, 0.0, WALL_HEIGHT_M / 2),
                default=FaceSpec("wall", 1.0),
            ),
        ]
    )
    light = Light((0.5, 1.5, 2.6), ambient=0.5, diffuse=0.6)
    return Scene(f"enroll_{label}", room, [obj], lib, light, start_pose=(0.0, 0.0, 0.0))


def orbit(
    seconds: float, rate_hz: float, yaw_range_deg: float, pitch_deg: float, distance_m: float
) -> list[Pose]:
    """A pass: yaw swept -range..+range and back to 0 at constant pitch and distance."""
    n = max(2, round(seconds * rate_hz))
    t = np.linspace(0.0, 1.0, n)
    # One smooth sweep: 0 → +range → -range → 0 (a carer walking round the object and back).
    yaws = yaw_range_deg * np.sin(2 * math.pi * t)
    return [Pose(float(y), pitch_deg, distance_m) for y in yaws]


class PassRenderer:
    """Renders poses around the scene's object as RgbdFrames (with the mount of each pose)."""

    def __init__(self, scene: Scene, *, seed: int = 0, noise: bool = True) -> None:
        kw = {} if noise else {"noise": None}
        self.renderer = Renderer(scene, seed=seed, **kw)  # type: ignore[arg-type]
        self.obj = scene.objects[0]
        self.centre = np.asarray(self.obj.box.center_m, np.float64)

    def render(self, pose: Pose, index: int) -> tuple[RgbdFrame, RenderResult]:
        """The frame of one pose and its ground truth."""
        T_wc = view_camera(self.centre, pose.yaw_deg, pose.pitch_deg, pose.distance_m)
        res = self.renderer.render_camera(T_wc, frame_index=index)
        mount = CameraMount(height_m=float(T_wc[2, 3]), tilt_deg=pose.pitch_deg)
        frame = RgbdFrame.from_arrays(
            res.color,
            res.depth,
            res.intrinsics,
            seq=index,
            stamp_ns=1_000_000_000 + index * 33_333_333,
            mount=mount,
        )
        return frame, res

    def frames(self, poses: Sequence[Pose]) -> Iterator[RgbdFrame]:
        """The pass, frame by frame."""
        for i, p in enumerate(poses):
            yield self.render(p, i)[0]
