"""The pipeline runs the structure detectors beside the objects' 3D stage, at a bounded rate."""

from __future__ import annotations

import numpy as np
from wheelchair_perception.schemas.frames import CameraIntrinsics, RgbdFrame
from wheelchair_perception.service.pipeline import Pipeline, PipelineConfig

from .conftest import render

K = CameraIntrinsics.kinect_v1()


def _frame(seq: int, stamp_ns: int) -> RgbdFrame:
    return RgbdFrame.from_arrays(
        np.zeros((480, 640, 3), np.uint8), np.zeros((480, 640), np.uint16), K,
        seq=seq, stamp_ns=stamp_ns,
    )  # fmt: skip


def test_the_detectors_run_at_most_structures_hz_by_the_frames_stamps() -> None:
    p = Pipeline(None, PipelineConfig(structures_hz=10.0))
    at_30 = [p.geometry_on(_frame(i, 10**9 + i * 33_333_333)) for i in range(9)]
    assert at_30 == [True, False, False] * 3  # every third frame of a 30 Hz stream
    q = Pipeline(None)  # the default, 5 Hz: every frame of a 5 Hz stream
    assert all(q.geometry_on(_frame(i, 10**9 + i * 200_000_000)) for i in range(5))
    # A stamp earlier than the last run (a replay looping, a clock set back) runs them.
    assert q.geometry_on(_frame(9, 10**9))
    every = Pipeline(None, PipelineConfig(structures_hz=0.0))
    assert all(every.geometry_on(_frame(i, 10**9 + i * 1_000)) for i in range(3))
    off = Pipeline(None, PipelineConfig(structures=None))
    assert not off.geometry and not off.geometry_on(_frame(0, 10**9))


def test_the_pipeline_publishes_a_doorway_found_by_geometry_alone() -> None:
    _, res = render("door", opening_width_m=1.1, open_angle_deg=90.0, distance_m=2.5)
    frame = res.frame(seq=1, stamp_ns=10**9)
    out = Pipeline(None).finish(frame, [], {}, 0.0)
    doors = [d for d in out.detections if d.label == "door"]
    assert len(doors) == 1 and doors[0].source == "geometry"
    assert doors[0].door is not None and doors[0].door.passable
    assert "structures" in out.timings_ms and "structures.doorways" in out.timings_ms
