"""Multi-view detection: localisation accuracy, no false positives, repeated instances."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from wheelchair_perception.service.vision2d.augment import plane_rotation_homography
from wheelchair_perception.service.vision2d.datasets import (
    make_background,
    negative_scenes,
    render_scene,
)
from wheelchair_perception.service.vision2d.detector import MultiViewDetector
from wheelchair_perception.service.vision2d.errors import DatasetError
from wheelchair_perception.service.vision2d.features import FeatureConfig, extract_features
from wheelchair_perception.service.vision2d.geometry import corner_error_fraction, rect_corners
from wheelchair_perception.service.vision2d.model import Recognizer

from .conftest import FEATURES


def paste(
    frame: np.ndarray, obj: np.ndarray, center: tuple[float, float], width_px: float, yaw: float
) -> tuple[np.ndarray, np.ndarray]:
    """Paste ``obj`` into ``frame`` (scaled to ``width_px``, turned by ``yaw``); returns corners."""
    h, w = obj.shape[:2]
    s = width_px / w
    S = np.array(
        [[s, 0, center[0] - s * (w - 1) / 2], [0, s, center[1] - s * (h - 1) / 2], [0, 0, 1]]
    )
    H = plane_rotation_homography(0.0, yaw, center, 525.0) @ S
    size = (frame.shape[1], frame.shape[0])
    warped = cv2.warpPerspective(obj, H, size)
    mask = cv2.warpPerspective(np.full((h, w), 255, np.uint8), H, size) > 127
    out = frame.copy()
    out[mask] = warped[mask]
    corners = cv2.perspectiveTransform(rect_corners(w, h).reshape(-1, 1, 2).astype(np.float64), H)
    return out, corners.reshape(4, 2)


def test_finds_pasted_object_with_accurate_corners(
    model: Recognizer, photos: dict[str, np.ndarray]
) -> None:
    rng = np.random.default_rng(5)
    for label, pitch, yaw in (("coffee", 20.0, -30.0), ("astronaut", -40.0, 10.0)):
        scene = render_scene(
            photos[label], label, rng, pitch_deg=pitch, yaw_deg=yaw, occlusion_prob=0.0
        )
        timings: dict[str, float] = {}
        dets = model.detect(scene.image, timings=timings)
        assert [d.label for d in dets] == [label]
        assert scene.corners_px is not None
        assert corner_error_fraction(dets[0].corners_px, scene.corners_px) < 0.02
        assert dets[0].corners_px.shape == (4, 2)
        assert dets[0].inliers >= 12 and 0 < dets[0].score < 1
        assert 0 <= dets[0].probability <= 1
        assert set(timings) >= {"features", "quantization", "svm", "matching", "homography"}


def test_background_only_frames_give_nothing(model: Recognizer) -> None:
    for scene in negative_scenes(17, 4):
        assert model.detect(scene.image) == []


def test_repeated_instances_and_several_objects(
    model: Recognizer, photos: dict[str, np.ndarray]
) -> None:
    rng = np.random.default_rng(8)
    frame = make_background(rng)
    frame, c1 = paste(frame, photos["coins"], (160, 240), 250, 20.0)
    frame, c2 = paste(frame, photos["coins"], (480, 240), 250, -25.0)
    dets = model.detect(frame)
    assert sorted(d.label for d in dets) == ["coins", "coins"]
    errs = sorted(min(corner_error_fraction(d.corners_px, c) for d in dets) for c in (c1, c2))
    assert errs[-1] < 0.02
    frame2, _ = paste(make_background(rng), photos["coffee"], (170, 250), 260, 15.0)
    frame2, _ = paste(frame2, photos["astronaut"], (480, 230), 240, -15.0)
    model_all = Recognizer(
        model.feature_config, model.bof, model.detector, gate=0.0, max_classes=None
    )
    assert sorted(d.label for d in model_all.detect(frame2)) == ["astronaut", "coffee"]


def test_detect_features_matches_detect(model: Recognizer, photos: dict[str, np.ndarray]) -> None:
    scene = render_scene(photos["coins"], "coins", np.random.default_rng(3), occlusion_prob=0.0)
    a = model.detect(scene.image)
    b = model.detect_features(model.extract(scene.image))
    assert [d.label for d in a] == [d.label for d in b]
    np.testing.assert_allclose(a[0].corners_px, b[0].corners_px)


def test_binary_descriptor_lsh_path(photos: dict[str, np.ndarray]) -> None:
    cfg = FeatureConfig(descriptor="orb", max_features=800)
    det = MultiViewDetector(feature_config=cfg).fit({"coins": [photos["coins"]]})
    scene = render_scene(
        photos["coins"],
        "coins",
        np.random.default_rng(2),
        pitch_deg=10,
        yaw_deg=10,
        occlusion_prob=0.0,
    )
    dets = det.detect(extract_features(scene.image, cfg))
    assert dets and dets[0].label == "coins"
    assert scene.corners_px is not None
    assert corner_error_fraction(dets[0].corners_px, scene.corners_px) < 0.03


def test_fit_accepts_images_tuples_and_features(photos: dict[str, np.ndarray]) -> None:
    img = photos["astronaut"]
    feats = extract_features(img, FEATURES)
    h, w = img.shape[:2]
    half = np.array([[0, 0], [w / 2, 0], [w / 2, h - 1], [0, h - 1]], np.float32)
    det = MultiViewDetector(feature_config=FEATURES).fit(
        {"a": [img], "b": [feats], "c": [(img, half)]}
    )
    assert list(det.classes_) == ["a", "b", "c"]
    n = {lb: int(det._indexes[lb].view_of.size) for lb in "abc"}
    assert n["a"] == n["b"] > n["c"] > 0  # only keypoints inside the corners are indexed
    with pytest.raises(KeyError):
        det.detect(feats, ["nope"])
    with pytest.raises(ValueError, match="orb"):
        det.detect(extract_features(img, FeatureConfig(descriptor="orb")))


def test_class_without_features_is_a_dataset_error() -> None:
    with pytest.raises(DatasetError, match="'blank'"):
        MultiViewDetector(feature_config=FEATURES).fit(
            {"blank": [np.full((200, 200, 3), 90, np.uint8)]}
        )
    with pytest.raises(DatasetError):
        MultiViewDetector().fit({})
