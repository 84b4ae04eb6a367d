"""Sub-pixel refinement of verified homographies: LM, direct alignment, ECC, refusals."""

from __future__ import annotations

import copy

import cv2
import numpy as np
import pytest
from wheelchair_perception.service.vision2d.align import align_direct
from wheelchair_perception.service.vision2d.datasets import render_scene
from wheelchair_perception.service.vision2d.detector import MultiViewDetector, View
from wheelchair_perception.service.vision2d.features import extract_features
from wheelchair_perception.service.vision2d.geometry import corner_error_fraction, rect_corners
from wheelchair_perception.service.vision2d.model import Recognizer
from wheelchair_perception.service.vision2d.refine import (
    RefineConfig,
    StepResult,
    project,
    refine_detection,
    refine_geometric,
    refine_photometric,
)

from .conftest import FEATURES


def _homography(ref: np.ndarray, quad: np.ndarray) -> np.ndarray:
    return np.asarray(
        cv2.getPerspectiveTransform(ref.astype(np.float32), quad.astype(np.float32)), np.float64
    )


@pytest.fixture(scope="module")
def clean(photos: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(photo, a frame it is warped into by a known homography, the true corners)."""
    photo = photos["astronaut"]
    rng = np.random.default_rng(3)
    sc = render_scene(
        photo, "astronaut", rng, pitch_deg=25.0, yaw_deg=-20.0, occlusion_prob=0.0, noise=0.0
    )
    assert sc.corners_px is not None
    return photo, sc.image, sc.corners_px.astype(np.float64)


def _perturbed(truth: np.ndarray, px: float, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return truth + rng.uniform(-px, px, truth.shape)


def test_lm_lowers_the_corner_error_of_a_noisy_fit() -> None:
    rng = np.random.default_rng(1)
    ref = rect_corners(400, 300).astype(np.float64)
    truth = np.array([[102.0, 80.0], [420.0, 95.0], [400.0, 330.0], [90.0, 300.0]])
    H_true = _homography(ref, truth)
    src = rng.uniform([0, 0], [399, 299], (150, 2))
    dst = project(H_true, src) + rng.normal(0.0, 0.5, (150, 2))
    # A start like a RANSAC model fitted on a few of the points: corners off by about 2 px.
    H0 = _homography(ref, _perturbed(truth, 2.0))
    res = refine_geometric(H0, src, dst, ref)
    assert res.accepted and res.reason == ""
    assert res.after < res.before
    before = corner_error_fraction(project(H0, ref), truth)
    after = corner_error_fraction(project(res.homography, ref), truth)
    assert after < 0.5 * before


def test_lm_refuses_a_move_beyond_the_corner_bound() -> None:
    rng = np.random.default_rng(2)
    ref = rect_corners(400, 300).astype(np.float64)
    truth = np.array([[100.0, 80.0], [420.0, 90.0], [400.0, 330.0], [90.0, 300.0]])
    src = rng.uniform([0, 0], [399, 299], (100, 2))
    dst = project(_homography(ref, truth), src)
    H0 = _homography(ref, _perturbed(truth, 6.0))
    res = refine_geometric(H0, src, dst, ref, RefineConfig(max_corner_shift=1e-4))
    assert not res.accepted and res.reason == "corner_shift"
    assert res.homography is H0 or np.array_equal(res.homography, H0)
    few = refine_geometric(H0, src[:4], dst[:4], ref)
    assert not few.accepted and few.reason == "too_few_points"


@pytest.mark.parametrize("method", ["direct", "ecc"])
def test_photometric_step_lowers_the_error_on_a_known_warp(
    clean: tuple[np.ndarray, np.ndarray, np.ndarray], method: str
) -> None:
    photo, frame, truth = clean
    ref = rect_corners(photo.shape[1], photo.shape[0]).astype(np.float64)
    H0 = _homography(ref, _perturbed(truth, 1.5, seed=4))
    cfg = RefineConfig(photometric_budget_ms=1e4)
    step = align_direct if method == "direct" else refine_photometric
    res = step(H0, photo, frame, ref, cfg)
    assert res.accepted, res.reason
    before = corner_error_fraction(project(H0, ref), truth)
    after = corner_error_fraction(project(res.homography, ref), truth)
    assert after < 0.5 * before


@pytest.mark.parametrize("method", ["direct", "ecc"])
def test_photometric_step_refuses_wrong_texture_and_flat_frames(
    clean: tuple[np.ndarray, np.ndarray, np.ndarray],
    photos: dict[str, np.ndarray],
    method: str,
) -> None:
    photo, frame, truth = clean
    ref = rect_corners(photo.shape[1], photo.shape[0]).astype(np.float64)
    H0 = _homography(ref, _perturbed(truth, 1.5, seed=5))
    step = align_direct if method == "direct" else refine_photometric
    cfg = RefineConfig(photometric_budget_ms=1e4)
    # Another object's photo as the reference: the frame does not show it.
    wrong = cv2.resize(photos["coins"], (photo.shape[1], photo.shape[0]))
    res = step(H0, wrong, frame, ref, cfg)
    assert not res.accepted and res.reason
    assert np.array_equal(res.homography, H0)
    flat = np.full_like(frame, 128)
    res = step(H0, photo, flat, ref, cfg)
    assert not res.accepted and res.reason
    assert np.array_equal(res.homography, H0)
    # The quadrilateral entirely outside the frame: nothing to align on.
    away = np.array([[1.0, 0.0, 5000.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]) @ H0
    res = step(away, photo, frame, ref, cfg)
    assert not res.accepted and res.reason
    assert np.array_equal(res.homography, away)


def test_refine_detection_keeps_the_detection_when_nothing_is_accepted(
    clean: tuple[np.ndarray, np.ndarray, np.ndarray], photos: dict[str, np.ndarray]
) -> None:
    photo, frame, _truth = clean
    view = View(extract_features(photo, FEATURES), rect_corners(photo.shape[1], photo.shape[0]))
    det = MultiViewDetector(refine=None).fit({"astronaut": [view]})
    found = det.detect(extract_features(frame, FEATURES))
    assert len(found) == 1
    cfg = RefineConfig(max_corner_shift=0.0)
    flat = np.full_like(frame, 128)
    same = refine_detection(found[0], cfg, reference=photo, frame=flat)
    assert same is found[0]


def test_detector_outputs_stay_valid_with_refinement_on_and_off(
    model: Recognizer, photos: dict[str, np.ndarray]
) -> None:
    on = model.detector
    off = copy.copy(on)
    off.refine = None
    assert on.refine is not None and "refine" not in on.get_params()
    photo = photos["coffee"]
    ref = rect_corners(photo.shape[1], photo.shape[0])
    rng = np.random.default_rng(8)
    for pitch, yaw in ((15.0, -25.0), (-30.0, 10.0)):
        sc = render_scene(photo, "coffee", rng, pitch_deg=pitch, yaw_deg=yaw, occlusion_prob=0.0)
        assert sc.corners_px is not None
        f = extract_features(sc.image, FEATURES)
        timings: dict[str, float] = {}
        a, b = on.detect(f, timings=timings), off.detect(f)
        assert [d.label for d in a] == [d.label for d in b] == ["coffee"]
        assert timings["refine"] >= 0.0
        for d in (a[0], b[0]):
            assert d.corners_px.shape == (4, 2) and np.all(np.isfinite(d.corners_px))
            assert d.homography.shape == (3, 3)
            # The corners are the reference corners through the (refined) homography.
            assert np.allclose(
                project(d.homography, ref.astype(np.float64)), d.corners_px, atol=1e-6
            )
            assert d.inlier_ref_xy.shape == d.inlier_xy.shape
            assert corner_error_fraction(d.corners_px, sc.corners_px) < 0.02
        assert a[0].inliers == b[0].inliers and a[0].score == b[0].score
        assert np.abs(a[0].corners_px - b[0].corners_px).max() < 0.02 * 600


def test_step_result_is_the_input_on_degenerate_input() -> None:
    ref = rect_corners(100, 100).astype(np.float64)
    res = refine_geometric(np.zeros((3, 3)), ref, ref, ref)
    assert isinstance(res, StepResult) and not res.accepted
