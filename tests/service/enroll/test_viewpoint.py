"""The viewpoint from a homography, on exact geometry: an orbit and a pure pan."""

from __future__ import annotations

import math

import numpy as np
import pytest
from wheelchair_perception.service.enroll.viewpoint import Reference, reference_of, viewpoint_deg

K = np.array([[525.0, 0, 320], [0, 525.0, 240], [0, 0, 1]])
#: A 1 × 0.8 m plane facing the camera 2 m ahead.
CORNERS = np.array([[-0.5, -0.4, 2.0], [0.5, -0.4, 2.0], [0.5, 0.4, 2.0], [-0.5, 0.4, 2.0]])
REF = Reference(np.array([0.0, 0.0, 1.0]), 2.0, np.array([0.0, 0.0, 2.0]), np.eye(3))


def _project(points: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    pc = points @ R.T + t
    px = pc @ K.T
    return px[:, :2] / px[:, 2:3]


def _rot_y(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


@pytest.mark.parametrize("x_m", [-0.8, -0.3, 0.4, 1.0])
def test_an_orbit_gives_the_angle_round_the_object(x_m: float) -> None:
    # The camera moves sideways by x and turns to look at the plane's centre again.
    camera = np.array([x_m, 0.0, 0.0])
    R = _rot_y(math.atan2(x_m, 2.0)).T  # X_t = R (X_0 - C)
    t = -R @ camera
    quad0 = _project(CORNERS, np.eye(3), np.zeros(3))
    quad = _project(CORNERS, R, t)
    vp = viewpoint_deg(quad0, quad, K, REF)
    assert vp is not None
    # Counter-clockwise seen from above is positive: moving right (+x) is clockwise.
    assert vp[0] == pytest.approx(-math.degrees(math.atan2(x_m, 2.0)), abs=0.5)
    assert vp[1] == pytest.approx(0.0, abs=0.5)


def test_a_pure_pan_is_the_same_viewpoint() -> None:
    R = _rot_y(math.radians(8.0))
    quad0 = _project(CORNERS, np.eye(3), np.zeros(3))
    quad = _project(CORNERS, R, np.zeros(3))
    vp = viewpoint_deg(quad0, quad, K, REF)
    assert vp is not None
    assert abs(vp[0]) < 0.5 and abs(vp[1]) < 0.5


def test_rising_camera_is_pitch() -> None:
    camera = np.array([0.0, -0.6, 0.0])  # 0.6 m up (camera +y is down)
    R = np.array([[1, 0, 0], [0, math.cos(a := math.atan2(0.6, 2.0)), -math.sin(a)],
                  [0, math.sin(a), math.cos(a)]]).T  # fmt: skip
    t = -R @ camera
    vp = viewpoint_deg(_project(CORNERS, np.eye(3), np.zeros(3)), _project(CORNERS, R, t), K, REF)
    assert vp is not None
    assert vp[1] == pytest.approx(math.degrees(a), abs=1.0)
    assert abs(vp[0]) < 1.0


def test_reference_needs_points_and_faces_away_from_the_camera() -> None:
    assert reference_of(np.zeros((5, 3)), np.eye(3)) is None
    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(-0.5, 0.5, (200, 2)), np.full(200, 2.0)]
    ref = reference_of(pts, np.eye(3))
    assert ref is not None
    assert ref.normal @ np.array([0, 0, 1.0]) == pytest.approx(1.0, abs=1e-6)
    assert ref.distance_m == pytest.approx(2.0, abs=1e-6)
