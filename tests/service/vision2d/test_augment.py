"""Synthetic views: exact plane homographies, transformed corners, light and blur."""

from __future__ import annotations

import cv2
import numpy as np
from wheelchair_perception.service.vision2d.augment import (
    apply_blur,
    apply_illumination,
    count_views,
    plane_rotation_homography,
    rotation_matrix,
    synthesize_views,
    view_angles,
)
from wheelchair_perception.service.vision2d.geometry import rect_corners


def test_identity_at_zero_angles() -> None:
    np.testing.assert_allclose(plane_rotation_homography(0, 0, (100, 80), 500), np.eye(3))


def test_homography_equals_pinhole_projection_of_the_turned_card() -> None:
    cx, cy, f = 200.0, 150.0, 600.0
    pitch, yaw = 30.0, -20.0
    H = plane_rotation_homography(pitch, yaw, (cx, cy), f)
    R = rotation_matrix(pitch, yaw)
    uv = np.array([[0, 0], [399, 0], [399, 299], [0, 299], [123, 45]], np.float64)
    # Card point (X, Y, 0) with one unit per photo pixel, centre on the optical axis at Z = f.
    P = np.column_stack([uv[:, 0] - cx, uv[:, 1] - cy, np.zeros(len(uv))]) @ R.T + [0, 0, f]
    expected = np.column_stack([f * P[:, 0] / P[:, 2] + cx, f * P[:, 1] / P[:, 2] + cy])
    got = cv2.perspectiveTransform(uv.reshape(-1, 1, 2), H).reshape(-1, 2)
    np.testing.assert_allclose(got, expected, atol=1e-9)
    # Yaw foreshortens the width, pitch the height; the near side looks longer.
    w = cv2.perspectiveTransform(
        uv[:4].reshape(-1, 1, 2), plane_rotation_homography(0, 40, (cx, cy), f)
    )
    w = w.reshape(4, 2)
    assert (w[1, 0] - w[0, 0]) < 399 * np.cos(np.radians(30))


def test_view_angles_of_the_15_degree_model() -> None:
    axes = view_angles(15, 45)
    assert axes[0] == (0.0, 0.0) and len(axes) == 13 and len(set(axes)) == 13
    assert len(view_angles(15, 45, grid=True)) == 49


def test_synthetic_views_carry_their_corners(photos: dict[str, np.ndarray]) -> None:
    img = photos["coins"]
    views = synthesize_views(img, betas=(-0.5,), sigmas_px=(2.0,))
    assert len(views) == 13 + 2 == count_views(betas=(-0.5,), sigmas_px=(2.0,))
    assert count_views() == 13 + 2 + 2
    src = rect_corners(img.shape[1], img.shape[0])
    for v in views:
        assert v.corners_px.shape == (4, 2)
        back = cv2.perspectiveTransform(
            v.corners_px.reshape(-1, 1, 2).astype(np.float64), v.to_source
        ).reshape(4, 2)
        np.testing.assert_allclose(back, src, atol=1e-3)
        h, w = v.image.shape[:2]
        assert np.all(v.corners_px >= 0) and np.all(v.corners_px <= [w, h])
    tilted = next(v for v in views if v.yaw_deg == 45.0)
    # Warped image content agrees with the corners: inside the quad is the photo, outside black.
    assert tilted.image[
        int(tilted.corners_px[:, 1].mean()), int(tilted.corners_px[:, 0].mean())
    ].any()
    assert not tilted.image[0, 0].any()


def test_illumination_and_blur() -> None:
    ramp = np.tile(np.arange(256, dtype=np.uint8), (4, 1))
    bright, dark = apply_illumination(ramp, 0.5), apply_illumination(ramp, -0.5)
    assert np.all(bright >= ramp) and np.all(dark <= ramp)
    assert bright[0, 128] > 150 and dark[0, 128] < 100
    np.testing.assert_array_equal(apply_illumination(ramp, 0.0), ramp)
    noise = np.random.default_rng(0).integers(0, 256, (64, 64), dtype=np.uint8)
    assert apply_blur(noise, 3.0).std() < 0.5 * noise.std()
    np.testing.assert_array_equal(apply_blur(noise, 0.0), noise)
