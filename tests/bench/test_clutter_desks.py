"""Desks in clutter from a grown quad with seeds: the box holds the desk and nothing behind it.

Three cases of `perception bench 3d`'s clutter sweep that took in background before the
seed-based wall and reach rules (sizes in m, truth 1.20 × 0.60 × 0.74):

- a frame-filling desk at 1.25 m before a wall 0.5 m behind it, no clutter: the grown quad
  covers the whole image, so no wall shows past its sides (3.44 × 1.65 × 0.74);
- a desk at 2.5 m with a bookcase behind it, seen through the knee space (1.39 × 1.34 × 0.82);
- a desk at 1.25 m turned 20°, where the quad-based group took in the wall (2.34 × 1.17 × 0.76);
- a desk at 2.0 m turned -30°, the bookcase's shelf seen over its top (1.40 × 1.11 × 0.95).
"""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip(
    "wheelchair_perception.drivers.synthetic.render", reason="drivers.synthetic is not importable"
)

from wheelchair_perception.bench import vision3d_clutter as bc
from wheelchair_perception.drivers.synthetic.noise import KinectNoise
from wheelchair_perception.drivers.synthetic.render import Renderer
from wheelchair_perception.schemas.frames import CameraIntrinsics, CameraMount
from wheelchair_perception.service.vision3d.locate import (
    FrameArrays,
    locate_object_full,
    prepare_frame,
)

CASES = [(1.25, -30.0, False), (2.5, -30.0, True), (1.25, 20.0, True), (2.0, -30.0, True)]


@pytest.mark.parametrize(("distance", "yaw", "cluttered"), CASES)
def test_a_desk_in_clutter_measures_the_desk_alone(
    distance: float, yaw: float, cluttered: bool
) -> None:
    case = next(
        c
        for c in bc.clutter_cases(False)
        if c.label == "desk" and c.distance_m == distance and c.yaw_deg == yaw
    )
    intr, mount = CameraIntrinsics.kinect_v1(), CameraMount(tilt_deg=case.tilt_deg)
    scene = next(sc for cl, sc, _ in bc._scenes(case, mount, intr) if cl == cluttered)
    res = Renderer(
        scene, intrinsics=intr, mount=mount, noise=KinectNoise.fitted_to_real(), seed=case.seed
    ).render((0.0, 0.0, 0.0))
    gt = res.object("desk")
    assert gt is not None
    seeds = bc.seeds_from_truth(res.color, res.instance_ids, gt.instance_id, None)
    prepared = prepare_frame(FrameArrays(res.depth, intr, mount))
    det2d = {
        "label": "desk",
        "score": 1.0,
        "corners_px": bc.grow_quad(gt.corners_px).tolist(),
        "seeds_px": seeds.tolist(),
    }
    d = locate_object_full(prepared, det2d).detection
    assert d.size_m is not None, d.reason
    err = np.abs(np.asarray(d.size_m) - np.asarray(gt.size_lwh))
    # The clutter set's criterion: no size error above 10 cm (the box took in background).
    assert np.all(err <= bc.BIG_ERROR_M), (d.size_m, gt.size_lwh)
