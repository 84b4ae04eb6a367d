"""Quadrilateral checks used to verify homographies."""

from __future__ import annotations

import numpy as np
from wheelchair_perception.service.vision2d.geometry import (
    corner_error_fraction,
    is_convex_quad,
    points_in_quad,
    quad_iou,
    quad_problem,
    rect_corners,
)

REF = rect_corners(201, 101)
KW = {"min_area_px2": 100.0, "max_area_px2": 1e6, "max_side_ratio": 8.0, "min_angle_deg": 15.0}


def test_plausible_quads_pass_and_bad_ones_say_why() -> None:
    assert quad_problem(REF * 0.5 + 10, REF, **KW) is None
    bowtie = REF[[0, 1, 3, 2]]
    assert not is_convex_quad(bowtie)
    assert quad_problem(bowtie, REF, **KW) == "not_convex"
    assert quad_problem(REF[[1, 0, 3, 2]], REF, **KW) == "mirrored"
    assert quad_problem(REF * 0.01, REF, **KW) == "area"
    sliver = np.array([[0, 0], [200, 0], [200, 2], [0, 2]], np.float64)
    assert quad_problem(sliver, REF, **KW) == "side_ratio"
    skew = np.array([[0, 0], [100, 0], [400, 30], [300, 30]], np.float64)
    assert quad_problem(skew, np.array([[0, 0], [100, 0], [100, 100], [0, 100]]), **KW) in (
        "angle",
        "side_ratio",
    )
    assert quad_problem(np.full((4, 2), np.nan), REF, **KW) == "not_finite"


def test_points_iou_and_corner_error() -> None:
    pts = np.array([[100, 50], [-1, 50], [250, 50]], np.float32)
    np.testing.assert_array_equal(points_in_quad(pts, REF), [True, False, False])
    assert abs(quad_iou(REF, REF) - 1.0) < 1e-6
    assert quad_iou(REF, REF + np.array([400, 0])) == 0.0
    assert 0.3 < quad_iou(REF, REF + np.array([60, 0])) < 0.6
    diag = float(np.hypot(200, 100))
    assert abs(corner_error_fraction(REF + np.array([3, 4]), REF) - 5 / diag) < 1e-9
