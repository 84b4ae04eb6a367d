"""Detect, select, then describe (issue 16, point 1), and the detector's FLANN checks default."""

from __future__ import annotations

import copy

import numpy as np
import pytest
from pydantic import ValidationError
from wheelchair_perception.service.vision2d.datasets import negative_scenes, render_scene
from wheelchair_perception.service.vision2d.detector import MultiViewDetector
from wheelchair_perception.service.vision2d.features import (
    FeatureConfig,
    _detector,
    extract_features,
)
from wheelchair_perception.service.vision2d.geometry import corner_error_fraction
from wheelchair_perception.service.vision2d.model import Recognizer


def _grid(**kw: object) -> FeatureConfig:
    return FeatureConfig(
        max_features=200,
        working_width_px=None,
        keypoint_grid=(4, 3),
        **kw,  # type: ignore[arg-type]
    )


@pytest.mark.parametrize("descriptor", ["rootsift", "sift"])
def test_describe_selected_keeps_the_same_keypoints(
    photos: dict[str, np.ndarray], descriptor: str
) -> None:
    img = photos["astronaut"]
    after = extract_features(img, _grid(descriptor=descriptor))
    before = extract_features(img, _grid(descriptor=descriptor, describe_selected=True))
    assert len(after) == 200
    assert before.descriptors.shape == after.descriptors.shape
    assert before.descriptors.dtype == np.float32
    # The same grid selection: every kept keypoint is one of the other path's (same position).
    d = np.linalg.norm(before.xy[:, None, :] - after.xy[None, :, :], axis=2)
    assert float(d.min(axis=1).max()) < 1e-3
    # Descriptors of the same keypoints agree: compute() builds its pyramid from the kept
    # keypoints' lowest octave, so they are close rather than bit-identical.
    nearest = d.argmin(axis=1)
    a = before.descriptors / np.linalg.norm(before.descriptors, axis=1, keepdims=True)
    b = after.descriptors[nearest]
    b = b / np.linalg.norm(b, axis=1, keepdims=True)
    cos = np.sum(a * b, axis=1)
    assert float(np.median(cos)) > 0.99, float(np.median(cos))
    if descriptor == "rootsift":
        np.testing.assert_allclose(np.linalg.norm(before.descriptors, axis=1), 1.0, atol=1e-3)


def test_describe_selected_maps_positions_like_the_one_pass(
    photos: dict[str, np.ndarray],
) -> None:
    img = photos["coffee"]
    kw = {"pyramid_scale": 0.5}
    after = extract_features(img, _grid(**kw))
    before = extract_features(img, _grid(describe_selected=True, **kw))
    assert before.image_size == after.image_size
    d = np.linalg.norm(before.xy[:, None, :] - after.xy[None, :, :], axis=2)
    assert float(d.min(axis=1).max()) < 1e-3
    np.testing.assert_allclose(np.sort(before.sizes), np.sort(after.sizes), rtol=1e-5)


def test_describe_selected_without_a_grid_or_with_binary_is_the_one_pass(
    photos: dict[str, np.ndarray],
) -> None:
    img = photos["coins"]
    plain = FeatureConfig(max_features=150, working_width_px=None)
    a = extract_features(img, plain)
    b = extract_features(img, plain.model_copy(update={"describe_selected": True}))
    np.testing.assert_array_equal(a.xy, b.xy)
    np.testing.assert_array_equal(a.descriptors, b.descriptors)
    orb = _grid(descriptor="orb")
    c = extract_features(img, orb)
    e = extract_features(img, orb.model_copy(update={"describe_selected": True}))
    np.testing.assert_array_equal(c.descriptors, e.descriptors)


def test_describe_selected_on_a_blank_image_is_empty() -> None:
    f = extract_features(np.full((120, 160), 128, np.uint8), _grid(describe_selected=True))
    assert len(f) == 0 and f.descriptors.shape == (0, 128)


def test_describe_selected_defaults_off_and_round_trips() -> None:
    assert FeatureConfig().describe_selected is False
    cfg = _grid(describe_selected=True)
    assert FeatureConfig.model_validate(cfg.model_dump(mode="json")) == cfg
    with pytest.raises(ValidationError):
        FeatureConfig.model_validate({"describe_selected": "sometimes"})


def test_detector_checks_default_is_16_and_explicit_values_stay() -> None:
    assert MultiViewDetector().checks == 16
    assert MultiViewDetector(checks=64).get_params()["checks"] == 64


def test_sift_sigma_reaches_the_detector_and_defaults_to_lowe() -> None:
    assert FeatureConfig().sift_sigma == 1.6
    assert _detector(FeatureConfig()).getSigma() == pytest.approx(1.6)
    assert _detector(FeatureConfig(sift_sigma=0.8)).getSigma() == pytest.approx(0.8)
    for bad in (0.0, -1.0, 9.0):
        with pytest.raises(ValidationError):
            FeatureConfig(sift_sigma=bad)


def test_smaller_sigma_at_a_coarser_level_keeps_the_fine_scales(
    photos: dict[str, np.ndarray],
) -> None:
    img = photos["astronaut"]
    full = extract_features(img, FeatureConfig(working_width_px=None, max_features=2000))
    half = extract_features(
        img, FeatureConfig(working_width_px=None, max_features=2000, pyramid_scale=0.5)
    )
    half_fine = extract_features(
        img,
        FeatureConfig(working_width_px=None, max_features=2000, pyramid_scale=0.5, sift_sigma=0.8),
    )
    # Keypoint diameters in full-resolution pixels: the first octave at native resolution
    # with σ 1.6 starts at twice today's finest scale; σ 0.8 starts where today's does.
    finest = [float(np.percentile(f.sizes, 5)) for f in (full, half, half_fine)]
    assert finest[1] > 1.6 * finest[0], finest
    assert finest[2] < 1.25 * finest[0], finest


#: The frame settings that met issue 16's cost target in `perception bench speed2d --set native`
#: (first octave at native resolution, σ 1.0, 80 % of the budget, checks 8); views keep today's.
FAST_FRAMES = {"pyramid_scale": 0.5, "sift_sigma": 1.0}


def test_fast_frame_settings_recognize_with_todays_views(
    model: Recognizer, photos: dict[str, np.ndarray]
) -> None:
    cfg = model.feature_config.model_copy(
        update={**FAST_FRAMES, "max_features": round(0.8 * model.feature_config.max_features)}
    )
    det = copy.copy(model.detector)
    det.checks = 8
    fast = Recognizer(cfg, model.bof, det, gate=model.gate, max_classes=model.max_classes)
    rng = np.random.default_rng(5)
    for label, pitch, yaw in (("coffee", 20.0, -30.0), ("astronaut", -40.0, 10.0)):
        scene = render_scene(
            photos[label], label, rng, pitch_deg=pitch, yaw_deg=yaw, occlusion_prob=0.0
        )
        dets = fast.detect(scene.image)
        assert [d.label for d in dets] == [label]
        assert scene.corners_px is not None
        # Coarser than full-resolution frames (bench: 0.24 % against 0.09 % mean), still < 2 %.
        assert corner_error_fraction(dets[0].corners_px, scene.corners_px) < 0.02
    for scene in negative_scenes(17, 4):
        assert fast.detect(scene.image) == []
