"""Frames for the structure detectors: the synthetic driver's rooms with the real Kinect's
artefacts (`KinectNoise.fitted_to_real()`), and the real frames of tests/data/real."""

from __future__ import annotations

import functools
import json
import math
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from wheelchair_perception.drivers.synthetic.clutter import people_scene, person
from wheelchair_perception.drivers.synthetic.mesh import Mesh, pose_matrix
from wheelchair_perception.drivers.synthetic.noise import KinectNoise
from wheelchair_perception.drivers.synthetic.render import Renderer
from wheelchair_perception.drivers.synthetic.scene import build_scene
from wheelchair_perception.drivers.synthetic.truth import RenderResult
from wheelchair_perception.schemas.frames import CameraIntrinsics, CameraMount
from wheelchair_perception.service.vision3d.locate import FrameArrays, PreparedFrame, prepare_frame

REAL = Path(__file__).resolve().parents[2] / "data" / "real"
REAL_FRAMES = ("laptop_and_box", "mug_on_table_stereo", "objects_on_floor", "people_corridor")


@functools.lru_cache(maxsize=64)
def _render(
    name: str,
    params: tuple[tuple[str, Any], ...],
    pose: tuple[float, float, float],
    tilt: float,
    seeds: tuple[int, int, int],
) -> RenderResult:
    p = dict(params)
    people = p.pop("person_at", None)
    scene_seed, noise_seed, frame_index = seeds
    scene = (
        people_scene(seed=scene_seed)
        if name == "people"
        else build_scene(name, seed=scene_seed, **p)
    )
    if people is not None:
        rng = np.random.default_rng(3)
        mesh, _ = person(scene.materials, rng, textured=False)
        x, y = people
        scene.room = Mesh.concat([scene.room, mesh.transformed(pose_matrix(x, y, -math.pi / 2))])
    mount = CameraMount(tilt_deg=tilt)
    renderer = Renderer(scene, mount=mount, noise=KinectNoise.fitted_to_real(), seed=noise_seed)
    return renderer.render(pose, frame_index=frame_index)


def render(
    name: str,
    *,
    pose: tuple[float, float, float] = (1.0, 0.0, 0.0),
    tilt: float = 10.0,
    seeds: tuple[int, int, int] = (0, 1, 0),
    **params: Any,
) -> tuple[PreparedFrame, RenderResult]:
    """A synthetic frame, prepared for the 3D stage (with its mount), and its ground truth.

    `seeds`: (scene seed, noise seed, frame index); a `perception bench structures` door
    approach's frame k is (seed, seed, k), a people negative's (s, 880 + s, 0)."""
    res = _render(name, tuple(sorted(params.items())), pose, tilt, seeds)
    return prepare_frame(FrameArrays(res.depth, res.intrinsics, res.mount)), res


def real(name: str) -> PreparedFrame:
    """A real frame of tests/data/real, prepared without a mount (the floor is fitted)."""
    folder = REAL / name
    depth = cv2.imread(str(folder / "depth.png"), cv2.IMREAD_UNCHANGED)
    k = CameraIntrinsics(**json.loads((folder / "intrinsics.json").read_text()))
    return prepare_frame(FrameArrays(depth, k))


def base_xy_of(res: RenderResult, label: str) -> np.ndarray:
    """The ground truth centre of an object in the chair's base frame (x forward, y left)."""
    obj = res.object(label)
    assert obj is not None, f"{label} not in view"
    return np.asarray(obj.center_base[:2])
