"""Feature extraction: every descriptor, full-resolution coordinates, gray conversion, caching."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from wheelchair_perception.service.vision2d.errors import ImageError
from wheelchair_perception.service.vision2d.features import (
    DESCRIPTOR_SHAPES,
    FeatureConfig,
    Features,
    _detector,
    extract_features,
    root_sift,
    to_gray,
)


@pytest.mark.parametrize("descriptor", ["sift", "rootsift", "orb", "akaze"])
def test_each_descriptor_shapes(photos: dict[str, np.ndarray], descriptor: str) -> None:
    cfg = FeatureConfig(descriptor=descriptor, max_features=300)  # type: ignore[arg-type]
    f = extract_features(photos["astronaut"], cfg)
    dim, dtype = DESCRIPTOR_SHAPES[descriptor]
    assert 50 <= len(f) <= 300
    assert f.descriptors.shape == (len(f), dim) and f.descriptors.dtype == np.dtype(dtype)
    assert f.xy.shape == (len(f), 2) and f.xy.dtype == np.float32
    assert f.sizes.shape == f.angles.shape == (len(f),)
    h, w = photos["astronaut"].shape[:2]
    assert f.image_size == (w, h)
    assert np.all((f.xy >= -1) & (f.xy <= [w, h]))
    assert f.descriptor == descriptor
    assert f.is_binary == (dtype == "uint8")


def test_rootsift_is_sqrt_of_l1_normalised_sift(photos: dict[str, np.ndarray]) -> None:
    sift = extract_features(photos["coffee"], FeatureConfig(descriptor="sift"))
    rs = extract_features(photos["coffee"], FeatureConfig(descriptor="rootsift"))
    np.testing.assert_allclose(rs.descriptors, root_sift(sift.descriptors), atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(rs.descriptors, axis=1), 1.0, atol=1e-3)
    assert rs.descriptors.min() >= 0


def test_working_width_maps_keypoints_to_full_resolution(photos: dict[str, np.ndarray]) -> None:
    small = photos["astronaut"]
    big = cv2.resize(small, None, fx=2.0, fy=2.0, interpolation=cv2.INTER_CUBIC)
    f_small = extract_features(small, FeatureConfig(working_width_px=None, max_features=200))
    f_big = extract_features(big, FeatureConfig(working_width_px=small.shape[1], max_features=200))
    assert f_big.image_size == (big.shape[1], big.shape[0])
    # Same detections at the working size, positions scaled back by 2 (pixel-centre convention).
    d = np.linalg.norm(f_big.xy[:, None, :] - (2 * f_small.xy[None, :, :] + 0.5), axis=2)
    assert np.median(d.min(axis=1)) < 1.5
    assert np.median(f_big.sizes) > 1.5 * np.median(f_small.sizes)


def test_gray_conversion_accepts_common_layouts() -> None:
    rng = np.random.default_rng(0)
    bgr = rng.integers(0, 256, (40, 50, 3), dtype=np.uint8)
    assert to_gray(bgr).shape == (40, 50)
    assert to_gray(np.dstack([bgr, np.full((40, 50), 255, np.uint8)])).dtype == np.uint8
    assert to_gray(bgr[:, :, 0].astype(np.float32) / 255.0).max() <= 255
    assert to_gray(bgr[:, :, 0].astype(np.uint16) * 256).max() == bgr[:, :, 0].max()
    with pytest.raises(ImageError):
        to_gray(np.zeros((3, 3, 7), np.uint8))
    with pytest.raises(ImageError):
        to_gray(np.zeros((0, 3), np.uint8))


def test_blank_image_gives_empty_typed_features() -> None:
    f = extract_features(np.full((120, 160), 128, np.uint8), FeatureConfig(descriptor="orb"))
    assert isinstance(f, Features) and len(f) == 0
    assert f.descriptors.shape == (0, 32) and f.descriptors.dtype == np.uint8


def test_detector_created_once_per_config() -> None:
    cfg = FeatureConfig(max_features=123)
    assert _detector(cfg) is _detector(FeatureConfig(max_features=123))
    assert _detector(cfg) is not _detector(FeatureConfig(max_features=124))
