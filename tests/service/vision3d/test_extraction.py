"""Extraction: floor and support-plane removal, quad masks, both methods agree."""

from __future__ import annotations

import numpy as np
import pytest
from wheelchair_perception.service.vision3d.errors import BadInputError
from wheelchair_perception.service.vision3d.extraction import extract_object
from wheelchair_perception.service.vision3d.extraction_config import ExtractionConfig
from wheelchair_perception.service.vision3d.geometry import estimate_box
from wheelchair_perception.service.vision3d.planes import fit_floor_plane
from wheelchair_perception.service.vision3d.region import quad_roi
from wheelchair_perception.service.vision3d.transforms import LevelFrame

from tests.service.vision3d.scenes import Box, Scene, box_scene


def test_floor_removed(render) -> None:
    r = render(box_scene(2.0, 20.0), noise=True, seed=1)
    ex = extract_object(r.depth_m, r.intrinsics, r.quad, mount=r.mount)
    assert ex.ok, ex.detail
    height = r.level.floor_y_m - ex.points_level[:, 1]
    cfg = ExtractionConfig()
    assert height.min() > cfg.distance_threshold - 1e-6
    plane = ex.floor_plane_cam
    assert plane is not None  # the optical centre is height_m above it
    assert plane[3] == pytest.approx(r.mount.height_m)
    assert np.all(ex.points_cam @ plane[:3] + plane[3] > 0)
    # Every point belongs to the box (within noise): nothing of the floor around it.
    gt = r.corners_level
    g = ex.points_level[:, [0, 2]]
    assert g[:, 0].min() > gt[:, 0].min() - 0.05 and g[:, 0].max() < gt[:, 0].max() + 0.05


def test_support_plane_removed_when_not_the_object(render) -> None:
    # A 0.3 m box on a 0.7 m table top: the table top goes, the box stays.
    table = Box((0.0, 2.2), (1.4, 0.9, 0.05), 0.0, elevation_m=0.65)
    box = Box((0.05, 2.0), (0.35, 0.25, 0.3), 20.0, elevation_m=0.7)
    r = render(Scene([box, table], object_parts=[0]))
    quad = r.quad.copy()
    quad[:, 1] += np.array([0, 0, 25, 25])  # a loose quad reaching down onto the table top
    ex = extract_object(r.depth_m, r.intrinsics, quad, mount=r.mount)
    assert ex.ok, ex.detail
    assert ex.support_y_m == pytest.approx(r.level.floor_y_m - 0.7, abs=0.02)
    b = estimate_box(ex.points_level, support_y_m=ex.support_level_y_m, level=r.level)
    np.testing.assert_allclose(b.size_lwh_m, (0.35, 0.25, 0.3), atol=0.015)
    # The same desk-like top is kept when the support-plane removal is off (class override).
    ex2 = extract_object(
        r.depth_m,
        r.intrinsics,
        quad,
        mount=r.mount,
        config=ExtractionConfig(remove_support_plane=False),
    )
    assert ex2.n_points > ex.n_points


def test_box_own_top_is_not_a_support(render) -> None:
    r = render(box_scene(1.8, 15.0, size_lwh=(0.6, 0.4, 0.5)))
    ex = extract_object(r.depth_m, r.intrinsics, r.quad, mount=r.mount)
    assert ex.support_y_m is None
    assert (r.level.floor_y_m - ex.points_level[:, 1]).max() == pytest.approx(0.5, abs=0.01)


@pytest.mark.parametrize("yaw", [-35.0, 20.0])
def test_both_methods_agree(render, yaw: float) -> None:
    r = render(box_scene(2.2, yaw), noise=True, seed=2)
    boxes = {}
    for method in ("image", "open3d"):
        ex = extract_object(
            r.depth_m, r.intrinsics, r.quad, mount=r.mount, config=ExtractionConfig(method=method)
        )
        assert ex.ok, (method, ex.detail)
        boxes[method] = estimate_box(ex.points_level, support_y_m=ex.support_level_y_m)
    a, b = boxes["image"], boxes["open3d"]
    np.testing.assert_allclose(a.size_lwh_m, b.size_lwh_m, atol=0.02)
    assert np.linalg.norm(a.center_level - b.center_level) < 0.02
    assert abs(a.distance_m - b.distance_m) < 0.02


def test_polygon_mask_not_bounding_rectangle() -> None:
    roi = quad_roi(np.array([[50, 10], [90, 50], [50, 90], [10, 50]]), 640, 480)
    assert roi.area_px == pytest.approx(0.5 * 80 * 80, rel=0.05)
    clipped = quad_roi(np.array([[-20, -20], [30, -20], [30, 30], [-20, 30]]), 640, 480)
    assert (clipped.u0, clipped.v0) == (0, 0)
    with pytest.raises(BadInputError):
        quad_roi(np.array([[700, 10], [800, 10], [800, 90], [700, 90]]), 640, 480)
    with pytest.raises(BadInputError):
        quad_roi(np.array([[10, 10], [20, 20], [30, 30], [40, 40]]), 640, 480)


def test_floor_fit_without_mount(render) -> None:
    r = render(box_scene(2.5, 0.0))
    plane = fit_floor_plane(r.depth_m, r.intrinsics)
    assert plane is not None
    level = LevelFrame.from_floor_plane(plane)
    np.testing.assert_allclose(level.rotation, r.level.rotation, atol=0.01)
    assert level.floor_y_m == pytest.approx(r.mount.height_m, abs=0.01)
    ex = extract_object(r.depth_m, r.intrinsics, r.quad)  # no mount: the floor fit levels it
    assert ex.ok
    assert ex.level.source == "floor_fit"


def test_class_overrides() -> None:
    cfg = ExtractionConfig()
    assert cfg.for_label("desk").remove_support_plane is False
    assert cfg.for_label("box").remove_support_plane is True
    assert cfg.for_label("unknown") is cfg
    custom = ExtractionConfig(class_overrides={"box": {"eps": 0.08}})
    assert custom.for_label("box").eps == 0.08
