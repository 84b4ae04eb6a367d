"""The `make demo` room, toured: every structure found is a door, desk or bed that is there.

The room holds a closed door, a desk against the far wall (its top 0.74 m high, inside the
bed detector's band of heights), a bed, a cabinet in a corner and a box. A desk top is no bed
(it overhangs room for knees) and the room's corners are no door frame (no wall beyond them).
"""

from __future__ import annotations

import functools

import numpy as np
import pytest
from wheelchair_perception.drivers.synthetic import Renderer, build_scene, camera_path
from wheelchair_perception.drivers.synthetic.noise import KinectNoise
from wheelchair_perception.schemas.detections import Detection
from wheelchair_perception.service.structures import detect_structures
from wheelchair_perception.service.vision3d.locate import FrameArrays, prepare_frame

# The frames of the recording the service tests replay (tests/conftest.py: room_recording),
# under three noise seeds, and the real Kinect's artefacts once.
TOUR = camera_path("room_tour", 90)[30:90:2]


@functools.lru_cache(maxsize=4)
def _renderer(seed: int, real_noise: bool) -> Renderer:
    if real_noise:
        return Renderer(build_scene("room"), noise=KinectNoise.fitted_to_real(), seed=seed)
    return Renderer(build_scene("room"), seed=seed)


def _is_there(det: Detection, truth: list) -> bool:
    """A truth object of the same kind whose footprint holds the detection's centre."""
    assert det.base_position_m is not None
    p = np.asarray(det.base_position_m[:2])
    for o in truth:
        if o.label != det.label:
            continue
        reach = 0.5 * max(o.size_lwh[0], o.size_lwh[1]) + 0.3
        if float(np.linalg.norm(p - np.asarray(o.center_base[:2]))) <= reach:
            return True
    return False


@pytest.mark.parametrize(("seed", "real_noise"), [(0, False), (1, False), (2, False), (0, True)])
def test_the_room_tour_finds_no_structure_that_is_not_there(seed: int, real_noise: bool) -> None:
    renderer = _renderer(seed, real_noise)
    false: list[str] = []
    desks = 0
    for i, pose in enumerate(TOUR):
        res = renderer.render(pose, frame_index=i)
        prepared = prepare_frame(FrameArrays(res.depth, res.intrinsics, res.mount))
        for det in detect_structures(prepared):
            desks += det.label == "desk"
            if not _is_there(det, res.objects):
                pos = [round(x, 2) for x in det.base_position_m or ()]
                false.append(f"frame {i}: {det.label} at {pos} size {det.size_m}")
    assert not false, "\n".join(false)
    assert desks >= len(TOUR) // 2, "the desk the tour drives to is found in most frames"
