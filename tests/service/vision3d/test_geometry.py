"""Geometry: Cramer's hidden corner, yaw convention, box size / centre / distance on fixtures."""

from __future__ import annotations

import math

import numpy as np
import pytest
from wheelchair_perception.service.vision3d.extraction import extract_object
from wheelchair_perception.service.vision3d.geometry import (
    GeometryConfig,
    estimate_box,
    hidden_corner_cramer,
    rect_footprint,
    thesis_footprint,
)
from wheelchair_perception.service.vision3d.transforms import wrap_yaw_deg

from tests.service.vision3d.scenes import box_scene


def yaw_error(a: float, b: float, mod: float = 180.0) -> float:
    d = (a - b) % mod
    return min(d, mod - d)


def test_hidden_corner_by_cramer_on_exact_l() -> None:
    # A 0.8 x 0.5 rectangle turned 30°: visible corners A (left), B (near), C (right).
    t = math.radians(30)
    e1, e2 = np.array([math.cos(t), math.sin(t)]), np.array([-math.sin(t), math.cos(t)])
    b = np.array([0.1, 2.0])
    a = b + 0.5 * e2
    c = b + 0.8 * e1
    d = hidden_corner_cramer(a, b, c)
    assert d is not None
    np.testing.assert_allclose(d, a + c - b, atol=1e-12)
    # Collinear visible corners: no solution.
    assert hidden_corner_cramer(a, (a + c) / 2, c) is None


def test_thesis_footprint_on_exact_l_shape() -> None:
    # Points on the two visible faces only (an L seen from the origin: B is the nearest corner),
    # 0.6 m high: the hidden corner is recovered.
    t = math.radians(-40)
    e1, e2 = np.array([math.cos(t), math.sin(t)]), np.array([-math.sin(t), math.cos(t)])
    b = np.array([0.0, 2.0])
    s = np.linspace(0, 1, 200)[:, None]
    face1 = b - s * 1.0 * e1  # to the left, receding
    face2 = b + s * 0.4 * e2
    g = np.vstack([face1, face2])
    pts = []
    for y in np.linspace(0.4, 1.0, 21):
        pts.append(np.column_stack([g[:, 0], np.full(len(g), y), g[:, 1]]))
    p = np.vstack(pts)
    fp = thesis_footprint(p)
    assert fp.hidden_xz is not None
    np.testing.assert_allclose(fp.hidden_xz, b - 1.0 * e1 + 0.4 * e2, atol=1e-9)
    assert fp.length_m == pytest.approx(1.0, abs=1e-9)
    assert fp.width_m == pytest.approx(0.4, abs=1e-9)
    assert yaw_error(fp.yaw_deg, -40.0) < 1e-6
    rect = rect_footprint(g)
    assert rect.length_m == pytest.approx(1.0, abs=0.01)
    assert yaw_error(rect.yaw_deg, -40.0) < 0.2


def test_wrap_yaw() -> None:
    assert wrap_yaw_deg(90.0) == 90.0
    assert wrap_yaw_deg(-90.0) == 90.0
    assert wrap_yaw_deg(100.0) == -80.0
    assert wrap_yaw_deg(-170.0) == 10.0


@pytest.mark.parametrize("yaw", [30.0, -30.0])
def test_yaw_sign_convention(render, yaw: float) -> None:
    # +30 = the length axis turned counter-clockwise seen from above: its right end recedes.
    r = render(box_scene(2.0, yaw, size_lwh=(0.9, 0.4, 0.5)))
    ex = extract_object(r.depth_m, r.intrinsics, r.quad, mount=r.mount)
    assert ex.ok, ex.detail
    box = estimate_box(ex.points_level, support_y_m=ex.support_level_y_m, level=r.level)
    assert yaw_error(box.yaw_deg, yaw) < 1.0
    assert box.base_yaw_deg is not None
    # In the base frame the camera's right axis is -y: base yaw = yaw - 90, wrapped.
    assert yaw_error(box.base_yaw_deg, wrap_yaw_deg(yaw - 90.0)) < 1.0


@pytest.mark.parametrize(
    ("distance", "yaw", "noise"),
    [(1.8, 25.0, False), (2.5, -50.0, False), (2.2, 10.0, True), (3.0, 60.0, True)],
)
def test_box_on_floor(render, distance: float, yaw: float, noise: bool) -> None:
    size = (0.8, 0.5, 0.6)
    r = render(box_scene(distance, yaw, size_lwh=size), noise=noise, seed=3)
    ex = extract_object(r.depth_m, r.intrinsics, r.quad, mount=r.mount)
    assert ex.ok, ex.detail
    box = estimate_box(ex.points_level, support_y_m=ex.support_level_y_m, level=r.level)
    tol = 0.02 if noise else 0.012
    np.testing.assert_allclose(box.size_lwh_m, size, atol=tol)
    assert yaw_error(box.yaw_deg, yaw) < 2.0
    gt_centre = r.corners_level.mean(axis=0)
    assert np.linalg.norm(box.center_level - gt_centre) < tol
    gt_dist = float(np.linalg.norm(r.corners_level, axis=1).min())
    assert abs(box.distance_m - gt_dist) < 0.01 + 0.01 * gt_dist
    # Camera-frame copies agree with the level frame.
    assert box.corners_cam is not None
    np.testing.assert_allclose(np.linalg.norm(box.corners_cam, axis=1).min(), box.distance_m)
    # Corner order: bottom 4 counter-clockwise seen from above (x → z), then the top 4.
    c = box.corners_level
    g = c[:4][:, [0, 2]] - c[:4][:, [0, 2]].mean(axis=0)
    area = 0.5 * np.sum(g[:, 0] * np.roll(g[:, 1], -1) - np.roll(g[:, 0], -1) * g[:, 1])
    assert area > 0
    assert np.all(c[4:, 1] < c[:4, 1])


def test_geometry_rejects_too_few_points() -> None:
    from wheelchair_perception.service.vision3d.errors import GeometryError

    with pytest.raises(GeometryError):
        estimate_box(np.zeros((5, 3)), config=GeometryConfig())


def _face(x: tuple[float, float], z: tuple[float, float], floor_y: float = 1.0) -> np.ndarray:
    """Points of a vertical face 1.2 m high standing on the floor (level frame, y down)."""
    rng = np.random.default_rng(0)
    n = 3000
    t = rng.random(n)
    xs = x[0] + t * (x[1] - x[0])
    zs = z[0] + t * (z[1] - z[0])
    ys = floor_y - 1.2 * rng.random(n)
    return np.c_[xs, ys, zs + rng.normal(0.0, 0.002, n)]


def test_a_known_size_completes_a_box_seen_from_its_front() -> None:
    """The front face of a 0.8 × 0.4 × 1.2 m cabinet 2 m ahead shows no depth: with the
    instance's size known, the box reaches 0.4 m behind the face, away from the camera."""
    front = _face((-0.4, 0.4), (2.0, 2.0))
    alone = estimate_box(front, support_y_m=1.0, config=GeometryConfig(class_priors={}))
    assert alone.size_lwh_m[1] < 0.03
    box = estimate_box(front, support_y_m=1.0, known_size_m=(0.8, 0.4, 1.2))
    assert box.footprint.method.endswith("+known")
    np.testing.assert_allclose(box.size_lwh_m, [0.8, 0.4, 1.2], atol=0.01)
    assert box.center_level[2] == pytest.approx(2.2, abs=0.01)  # behind the face, not before


def test_a_known_size_from_the_side_takes_the_length_as_depth() -> None:
    """Seen from its side, the visible face is the known width long: the unseen depth is the
    known length (the box turns a quarter)."""
    side = _face((-0.2, 0.2), (2.0, 2.0))
    box = estimate_box(side, support_y_m=1.0, known_size_m=(0.8, 0.4, 1.2))
    np.testing.assert_allclose(box.size_lwh_m, [0.8, 0.4, 1.2], atol=0.01)
    assert box.center_level[2] == pytest.approx(2.4, abs=0.01)
    assert abs(abs(box.yaw_deg) - 90.0) < 2.0  # the length axis points away from the camera


def test_a_box_seen_wider_than_its_known_size_is_kept_as_measured() -> None:
    """Both faces of an L seen, 0.45 m deep: the measurement stands (the known size only ever
    adds what the camera could not see)."""
    pts = np.r_[_face((-0.4, 0.4), (2.0, 2.0)), _face((0.4, 0.4), (2.0, 2.45))]
    measured = estimate_box(pts, support_y_m=1.0, config=GeometryConfig(class_priors={}))
    box = estimate_box(pts, support_y_m=1.0, known_size_m=(0.8, 0.4, 1.2))
    assert not box.footprint.method.endswith("+known")
    np.testing.assert_allclose(box.size_lwh_m, measured.size_lwh_m)
    assert box.size_lwh_m[1] == pytest.approx(0.45, abs=0.02)
