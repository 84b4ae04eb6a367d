"""locate: every bad input gives a Detection with a reason and no 3D fields; affordances."""

from __future__ import annotations

import numpy as np
import pytest
from wheelchair_perception.schemas.detections import Detection
from wheelchair_perception.schemas.frames import RgbdFrame
from wheelchair_perception.service.vision3d.locate import (
    FrameArrays,
    locate,
    locate_object,
    prepare_frame,
)

from tests.service.vision3d.scenes import box_scene, desk_scene, door_scene

THREE_D = ("center_m", "size_m", "yaw_deg", "distance_m", "corners_m", "base_position_m")


def no_3d(d: Detection) -> bool:
    return all(getattr(d, f) is None for f in THREE_D) and d.reason is not None


def test_locate_fills_every_field(render) -> None:
    r = render(box_scene(2.0, 30.0), noise=True)
    timings: dict[str, float] = {}
    [d] = locate(
        FrameArrays(r.depth_m, r.intrinsics, r.mount),
        [{"label": "box", "score": 0.8, "corners_px": r.quad, "inliers": 12}],
        timings=timings,
    )
    assert d.reason is None
    assert d.label == "box" and d.score == 0.8 and d.inliers == 12
    for f in (*THREE_D, "base_yaw_deg", "uncertainty_m"):
        assert getattr(d, f) is not None, f
    assert d.n_points > 100
    assert d.corners_m is not None and len(d.corners_m) == 8
    assert d.base_position_m is not None and d.base_position_m[0] > 1.5  # ahead of the chair
    assert timings["geometry"] > 0 and timings["extract.total"] > 0
    Detection.model_validate_json(d.model_dump_json())


def test_locate_from_wire_frame(render) -> None:
    r = render(box_scene(2.0, -20.0))
    depth = np.nan_to_num(r.depth_m * 1000.0).astype(np.uint16)
    color = np.zeros((480, 640, 3), np.uint8)
    frame = RgbdFrame.from_arrays(color, depth, r.intrinsics, seq=1, stamp_ns=0, mount=r.mount)
    [d] = locate(frame, [{"label": "box", "score": 1.0, "corners_px": r.quad}])
    assert d.size_m is not None
    np.testing.assert_allclose(d.size_m, (0.8, 0.5, 0.6), atol=0.02)


@pytest.mark.parametrize(
    ("corners", "reason"),
    [
        ([[700, 10], [800, 10], [800, 90], [700, 90]], "outside_image"),
        ([[10, 10], [20, 20], [30, 30], [40, 40]], "degenerate_quad"),
        ([[10, 10], [20, 20], [30, 30]], "bad_corners"),
        ([[np.nan, 10], [90, 10], [90, 90], [10, 90]], "bad_corners"),
        ("not corners", "bad_corners"),
        (None, "bad_corners"),
    ],
)
def test_bad_corners_never_raise(render, corners, reason: str) -> None:
    r = render(box_scene())
    [d] = locate(
        FrameArrays(r.depth_m, r.intrinsics, r.mount),
        [{"label": "box", "score": 0.5, "corners_px": corners}],
    )
    assert no_3d(d)
    assert d.reason is not None and d.reason.startswith(reason)


@pytest.mark.parametrize(
    "size", [(0.8, 0.5), (0.8, np.nan, 0.6), (0.8, -0.5, 0.6), (0.8, 0.5, 99.0), "big", [None] * 3]
)
def test_a_malformed_known_size_is_a_reason(render, size: object) -> None:
    r = render(box_scene())
    [d] = locate(
        FrameArrays(r.depth_m, r.intrinsics, r.mount),
        [{"label": "box", "score": 0.5, "corners_px": r.quad, "known_size_m": size}],
    )
    assert no_3d(d)
    assert d.reason is not None and d.reason.startswith("bad_known_size")


def test_a_known_size_never_shrinks_a_measured_box(render) -> None:
    """The known size completes what the camera could not see; it never cuts what it saw."""
    r = render(box_scene(2.0, 30.0))
    arrays = FrameArrays(r.depth_m, r.intrinsics, r.mount)
    [measured] = locate(arrays, [{"label": "box", "score": 1.0, "corners_px": r.quad}])
    small = {"label": "box", "score": 1.0, "corners_px": r.quad, "known_size_m": (0.3, 0.2, 0.2)}
    [d] = locate(arrays, [small])
    assert d.size_m == measured.size_m and d.center_m == measured.center_m


@pytest.mark.parametrize("fill", [0.0, np.nan])
def test_no_depth_in_region(render, fill: float) -> None:
    r = render(box_scene())
    depth = r.depth_m.copy()
    u0, v0 = np.floor(r.quad.min(axis=0)).astype(int)
    u1, v1 = np.ceil(r.quad.max(axis=0)).astype(int)
    depth[max(0, v0) : v1 + 1, max(0, u0) : u1 + 1] = fill
    [d] = locate(
        FrameArrays(depth, r.intrinsics, r.mount),
        [{"label": "box", "score": 1.0, "corners_px": r.quad}],
    )
    assert no_3d(d)
    assert d.reason is not None and d.reason.startswith("no_depth")


def test_too_few_points(render) -> None:
    r = render(box_scene(4.0, 0.0, size_lwh=(0.08, 0.05, 0.06)))
    [d] = locate(
        FrameArrays(r.depth_m, r.intrinsics, r.mount),
        [
            {
                "label": "box",
                "score": 1.0,
                "corners_px": r.quad + np.array([[-3, -3], [3, -3], [3, 3], [-3, 3]]),
            }
        ],
    )
    assert no_3d(d)


def test_bad_frames_never_raise(render) -> None:
    r = render(box_scene())
    dets = [{"label": "box", "score": 1.0, "corners_px": r.quad}]
    for frame in (
        FrameArrays(np.zeros((10, 10)), r.intrinsics, r.mount),  # wrong shape
        FrameArrays(np.zeros((480, 640)), r.intrinsics, r.mount),  # all zero
        FrameArrays(np.full((480, 640), np.nan), r.intrinsics, None),  # all NaN, no mount
        "not a frame",
    ):
        [d] = locate(frame, dets)
        assert no_3d(d)
        assert d.label == "box"


def test_per_frame_and_per_object_split_in_threads(render) -> None:
    from concurrent.futures import ThreadPoolExecutor

    r = render(box_scene(2.0, 10.0), noise=True)
    prepared = prepare_frame(FrameArrays(r.depth_m, r.intrinsics, r.mount))
    det = {"label": "box", "score": 1.0, "corners_px": r.quad}
    with ThreadPoolExecutor(2) as pool:
        out = list(pool.map(lambda _: locate_object(prepared, det), range(4)))
    assert all(d.size_m == out[0].size_m for d in out)


def test_door_opening_width(render) -> None:
    r = render(door_scene(2.5, opening_m=0.9), noise=True)
    quad = r.quad.copy()
    quad[:, 0] = np.clip(quad[:, 0], 0, 639)
    [d] = locate(
        FrameArrays(r.depth_m, r.intrinsics, r.mount),
        [{"label": "door", "score": 1.0, "corners_px": quad}],
    )
    assert d.door is not None, d.reason
    assert d.door.opening_width_m == pytest.approx(0.9, abs=0.04)
    assert d.door.passable is False  # 0.90 m < 0.90 m chair + 2 × 0.05 m
    assert d.door.approach is not None
    # On the door's centre line, 1 m before it, facing through (+x in the base frame).
    assert d.door.approach.y_m == pytest.approx(0.0, abs=0.05)
    assert d.door.approach.yaw_deg == pytest.approx(0.0, abs=5.0)
    wide = render(door_scene(2.5, opening_m=1.1))
    q2 = wide.quad.copy()
    q2[:, 0] = np.clip(q2[:, 0], 0, 639)
    [d2] = locate(
        FrameArrays(wide.depth_m, wide.intrinsics, wide.mount),
        [{"label": "door", "score": 1.0, "corners_px": q2}],
    )
    assert d2.door is not None and d2.door.passable is True


def test_desk_knee_clearance(render) -> None:
    r = render(desk_scene(2.0, 0.0, top_lwh=(1.3, 0.6, 0.04), height_m=0.75), noise=True)
    [d] = locate(
        FrameArrays(r.depth_m, r.intrinsics, r.mount),
        [{"label": "desk", "score": 1.0, "corners_px": r.quad}],
    )
    assert d.desk is not None, d.reason
    assert d.desk.knee_height_m == pytest.approx(0.71, abs=0.03)
    assert d.desk.knee_width_m == pytest.approx(1.3 - 2 * 0.05, abs=0.04)
    assert d.desk.dockable is True
    assert d.desk.approach is not None and d.desk.approach.yaw_deg == pytest.approx(0.0, abs=5)
