"""Fixtures of the 3D tests: ray-cast boxes on a floor, seen by the default chair camera."""

from __future__ import annotations

import numpy as np
import pytest
from wheelchair_perception.schemas.frames import CameraIntrinsics, CameraMount
from wheelchair_perception.service.vision3d.transforms import LevelFrame

from tests.service.vision3d.scenes import Scene, quad_of, render_depth


class Rendered:
    """A rendered fixture: depth, ground-truth corners of the object and its quad."""

    def __init__(self, scene: Scene, *, noise: bool = False, seed: int = 0) -> None:
        self.intrinsics = CameraIntrinsics.kinect_v1()
        self.mount = CameraMount()
        self.level = LevelFrame.from_mount(self.mount)
        assert self.level.floor_y_m is not None
        self.scene = scene
        self.depth_m = render_depth(scene, self.intrinsics, self.mount, noise=noise, seed=seed)
        self.corners_level = np.vstack(
            [scene.boxes[i].corners(self.level.floor_y_m) for i in scene.object_parts]
        )
        self.quad = quad_of(self.corners_level, self.intrinsics, self.mount)


@pytest.fixture
def render() -> type[Rendered]:
    return Rendered
