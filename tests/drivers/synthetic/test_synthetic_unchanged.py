"""Existing scenes render byte for byte as before the clutter and artefact work (issue 14).

The hashes were taken from renders at a8409f2, before drivers/synthetic gained clutter and the
extra Kinect artefacts; every new feature is off unless a parameter asks for it, so the demo's
and the benchmarks' figures do not move.
"""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
from wheelchair_perception.drivers.synthetic.noise import KinectNoise
from wheelchair_perception.drivers.synthetic.render import Renderer
from wheelchair_perception.drivers.synthetic.scene import build_scene
from wheelchair_perception.drivers.synthetic.single import single_object_scene

BEFORE = {
    "room": "98c347e97c0fd50accd5cc09e67a59e6089d0702166ce4401a09bfee214ec635",
    "box": "e5ca072c59e496f52e19b3458c813d325a7908293759638ce64bc007d386be72",
    "desk": "994ce28c04086767194762592ba67481fc9c20649ad57bac2da01f1ccbe5105a",
}


def _digest(res: object) -> str:
    m = hashlib.sha256()
    for a in (res.color, res.depth, res.instance_ids):  # type: ignore[attr-defined]
        m.update(np.ascontiguousarray(a).tobytes())
    return m.hexdigest()


def test_default_room_frame_unchanged() -> None:
    scene = build_scene("room")
    res = Renderer(scene, seed=3).render(scene.start_pose, frame_index=1)
    assert _digest(res) == BEFORE["room"]


@pytest.mark.parametrize("label", ["box", "desk"])
def test_single_object_frames_unchanged(label: str) -> None:
    scene = single_object_scene(label, 2.0, 25.0, occlusion=0.3, seed=5)
    res = Renderer(scene, noise=KinectNoise(), seed=5).render((0.0, 0.0, 0.0))
    assert _digest(res) == BEFORE[label]


def test_default_noise_has_the_new_artefacts_off() -> None:
    n = KinectNoise()
    assert not n.uses_surface and n.registration_offset_m == 0.0
    assert n.flying_pixel_prob == 0.0 and n.dropout_blob_px == 0.0
    assert KinectNoise.fitted_to_real().uses_surface
