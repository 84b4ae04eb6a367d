"""No structure invented: real frames without one, no floor, empty or broken depth."""

from __future__ import annotations

import numpy as np
import pytest
from wheelchair_perception.schemas.frames import CameraIntrinsics
from wheelchair_perception.service.structures import detect_structures
from wheelchair_perception.service.vision3d.locate import FrameArrays, prepare_frame

from .conftest import REAL_FRAMES, real, render

K = CameraIntrinsics.kinect_v1()


@pytest.mark.parametrize("name", REAL_FRAMES)
def test_real_frames_without_a_doorway_desk_or_bed_report_none(name: str) -> None:
    assert detect_structures(real(name)) == []


@pytest.mark.parametrize(
    "depth",
    [
        np.zeros((480, 640), np.uint16),
        np.full((480, 640), np.nan, np.float32),
        np.full((480, 640), 1.2, np.float32),  # a wall filling the view, square to the camera
        np.random.default_rng(0).uniform(0.3, 8.0, (480, 640)).astype(np.float32),
    ],
    ids=["all_zero", "all_nan", "wall_filling_the_view", "noise"],
)
def test_degenerate_depth_gives_nothing_and_no_exception(depth: np.ndarray) -> None:
    assert detect_structures(prepare_frame(FrameArrays(depth, K))) == []


def test_without_a_floor_nothing_is_reported() -> None:
    # No mount and a floor fit that finds nothing: the level frame has no floor.
    depth = np.full((480, 640), 2.0, np.float32)
    prepared = prepare_frame(FrameArrays(depth, K))
    assert prepared.level.floor_y_m is None
    assert detect_structures(prepared) == []


@pytest.mark.parametrize(
    ("scene", "params"),
    [
        ("people", {}),
        ("clutter", {"label": "cabinet", "distance_m": 2.0, "yaw_deg": 20.0}),
        ("clutter", {"label": "box", "distance_m": 1.5, "yaw_deg": -30.0}),
        # Two shelves side by side with the wall seen between them frame a gap like jambs.
        ("clutter", {"label": "box", "distance_m": 1.8, "yaw_deg": 20.0}),
        ("clutter", {"label": "cabinet", "distance_m": 2.5, "yaw_deg": -25.0}),
    ],
)
def test_people_and_clutter_make_no_structure(scene: str, params: dict) -> None:
    """A row of people (hands hanging at desk height over the view behind) and shelves,
    benches and plants around an object are no doorway, desk or bed."""
    prepared, res = render(scene, pose=(0.0, 0.0, 0.0), **params)
    assert not [o for o in res.objects if o.label in ("door", "desk", "bed")]
    assert detect_structures(prepared) == []
