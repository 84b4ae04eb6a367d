"""The 3D stage in clutter: walls behind objects, neighbours in loose quads, closed doors."""

from __future__ import annotations

import numpy as np
import pytest
from wheelchair_perception.schemas.detections import Detection
from wheelchair_perception.service.vision3d.extraction import extract_object
from wheelchair_perception.service.vision3d.extraction_config import ExtractionConfig, Method
from wheelchair_perception.service.vision3d.locate import FrameArrays, LocateConfig, locate

from tests.service.vision3d.scenes import (
    Box,
    Scene,
    box_before_wall,
    closed_door_scene,
    desk_and_cabinet,
    door_scene,
    wall,
)


def _locate(r, label: str, quad: np.ndarray, config: LocateConfig | None = None) -> Detection:
    [d] = locate(
        FrameArrays(r.depth_m, r.intrinsics, r.mount),
        [{"label": label, "score": 1.0, "corners_px": quad}],
        config=config,
    )
    return d


def _loose(quad: np.ndarray, grow: float) -> np.ndarray:
    """The quad scaled about its centre by 1 + grow."""
    c = quad.mean(axis=0)
    return c + (quad - c) * (1.0 + grow)


@pytest.mark.parametrize("method", ["image", "open3d"])
def test_wall_behind_box_is_not_part_of_it(render, method: Method) -> None:
    # The box's far corner 2 cm from the wall: within the depth-jump tolerance, so the wall is
    # one cluster with the box unless it is removed as a background plane.
    r = render(box_before_wall(gap_m=0.02), noise=True, seed=3)
    cfg = ExtractionConfig(method=method)
    ex = extract_object(r.depth_m, r.intrinsics, r.quad, mount=r.mount, config=cfg)
    assert ex.ok, ex.detail
    wall_z = float(r.corners_level[:, 2].max()) + 0.02
    assert np.count_nonzero(ex.points_level[:, 2] > wall_z - 0.005) < 0.01 * ex.n_points
    d = _locate(r, "box", r.quad, LocateConfig(extraction=cfg))
    assert d.size_m is not None, d.reason
    np.testing.assert_allclose(d.size_m, (0.8, 0.5, 0.6), atol=0.02)


def test_loose_quad_over_desk_next_to_cabinet(render) -> None:
    # The quad 15% too big reaches the cabinet beside the desk and the wall behind both.
    r = render(desk_and_cabinet(distance_m=2.2, gap_m=0.15), noise=True, seed=4)
    d = _locate(r, "desk", _loose(r.quad, 0.15))
    assert d.size_m is not None, d.reason
    assert d.size_m[0] == pytest.approx(1.2, abs=0.03)
    assert d.size_m[1] == pytest.approx(0.6, abs=0.03)
    assert d.size_m[2] == pytest.approx(0.75, abs=0.03)  # not the 1.2 m cabinet


def test_front_face_filling_the_quad_is_not_background(render) -> None:
    # A cabinet seen head-on, a wall 0.5 m behind: its front is a vertical plane filling the
    # (loose) quad, but the wall lies behind it, so it is the object, not the background.
    cab = Box((0.0, 2.2), (0.8, 0.4, 1.2), 0.0)
    r = render(Scene([cab, wall(2.2 + 0.2 + 0.5)]), noise=True, seed=6)
    d = _locate(r, "cabinet", _loose(r.quad, 0.1))
    assert d.size_m is not None, d.reason
    assert d.size_m[0] == pytest.approx(0.8, abs=0.02)
    assert d.size_m[2] == pytest.approx(1.2, abs=0.02)


def test_shifted_quad_is_grown(render) -> None:
    # A quad shifted by 8% of its width still gives the whole box: the region is grown and the
    # segmentation, not the quad, bounds the object.
    r = render(box_before_wall(gap_m=0.3, yaw_deg=20.0), noise=True, seed=7)
    w = float(np.ptp(r.quad[:, 0]))
    d = _locate(r, "box", r.quad + np.array([0.08 * w, 0.0]))
    assert d.size_m is not None, d.reason
    np.testing.assert_allclose(d.size_m, (0.8, 0.5, 0.6), atol=0.03)


def test_closed_door_reports_closed(render) -> None:
    r = render(closed_door_scene(2.5, opening_m=0.9), noise=True, seed=5)
    quad = r.quad.copy()
    quad[:, 0] = np.clip(quad[:, 0], 0, 639)
    quad[:, 1] = np.clip(quad[:, 1], 0, 479)
    d = _locate(r, "door", quad)
    assert d.door is not None, d.reason
    assert d.door.closed is True
    assert d.door.passable is False
    # The frame is found standing 1 cm proud of the wall: its length, and the inner width.
    assert d.size_m is not None and d.size_m[0] == pytest.approx(1.02, abs=0.03)
    assert d.door.opening_width_m == pytest.approx(0.9, abs=0.04)
    # An empty doorway is open.
    r2 = render(door_scene(2.5, opening_m=0.9), noise=True)
    q2 = r2.quad.copy()
    q2[:, 0] = np.clip(q2[:, 0], 0, 639)
    d2 = _locate(r2, "door", q2)
    assert d2.door is not None and d2.door.closed is False
