"""The cheaper-feature options (issue 16, point 1): pyramid level, SIFT layers, grid budget."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from pydantic import ValidationError
from wheelchair_perception.service.vision2d.features import (
    FeatureConfig,
    _detector,
    extract_features,
    grid_select,
)


def test_defaults_are_todays_behaviour() -> None:
    cfg = FeatureConfig()
    assert cfg.pyramid_scale == 1.0
    assert cfg.sift_octave_layers == 3
    assert cfg.keypoint_grid is None
    assert _detector(cfg).getNOctaveLayers() == 3
    assert _detector(FeatureConfig(sift_octave_layers=2)).getNOctaveLayers() == 2


def test_old_manifests_load_and_new_fields_round_trip() -> None:
    old = {"descriptor": "rootsift", "max_features": 800, "working_width_px": 640}
    assert FeatureConfig.model_validate(old) == FeatureConfig(max_features=800)
    cfg = FeatureConfig(pyramid_scale=0.5, keypoint_grid=(8, 6), sift_octave_layers=2)
    assert FeatureConfig.model_validate(cfg.model_dump(mode="json")) == cfg
    for bad in ({"pyramid_scale": 0.0}, {"pyramid_scale": 1.5}, {"sift_octave_layers": 0}):
        with pytest.raises(ValidationError):
            FeatureConfig.model_validate(bad)


def test_pyramid_scale_maps_keypoints_to_full_resolution(photos: dict[str, np.ndarray]) -> None:
    small = photos["astronaut"]
    big = cv2.resize(small, None, fx=2.0, fy=2.0, interpolation=cv2.INTER_CUBIC)
    f_small = extract_features(small, FeatureConfig(working_width_px=None, max_features=200))
    f_half = extract_features(
        big, FeatureConfig(working_width_px=None, pyramid_scale=0.5, max_features=200)
    )
    assert f_half.image_size == (big.shape[1], big.shape[0])
    d = np.linalg.norm(f_half.xy[:, None, :] - (2 * f_small.xy[None, :, :] + 0.5), axis=2)
    assert np.median(d.min(axis=1)) < 1.5
    assert np.median(f_half.sizes) > 1.5 * np.median(f_small.sizes)


def test_pyramid_scale_composes_with_the_working_width(photos: dict[str, np.ndarray]) -> None:
    small = photos["coffee"]
    big = cv2.resize(small, None, fx=4.0, fy=4.0, interpolation=cv2.INTER_CUBIC)
    w = small.shape[1]
    # Working width 2w, then half of it: detection at the small photo's own size.
    f = extract_features(
        big, FeatureConfig(working_width_px=2 * w, pyramid_scale=0.5, max_features=200)
    )
    f_small = extract_features(small, FeatureConfig(working_width_px=None, max_features=200))
    d = np.linalg.norm(f.xy[:, None, :] - (4 * f_small.xy[None, :, :] + 1.5), axis=2)
    assert np.median(d.min(axis=1)) < 3.0


def test_grid_select_fills_every_cell_then_the_strongest() -> None:
    rng = np.random.default_rng(0)
    # 900 strong keypoints in the top-left cell of a 2 × 2 grid over 100 × 100 px, 10 weak ones
    # in each other cell.
    crowd = rng.uniform(0, 49, (900, 2))
    others = np.concatenate(
        [rng.uniform(0, 49, (10, 2)) + off for off in ([50, 0], [0, 50], [50, 50])]
    )
    xy = np.concatenate([crowd, others]).astype(np.float32)
    response = np.concatenate([rng.uniform(1.0, 2.0, 900), rng.uniform(0.0, 0.5, 30)])
    keep = grid_select(xy, response, 100, (2, 2), (100, 100))
    assert keep.size == 100 and np.unique(keep).size == 100
    assert set(range(900, 930)) <= set(keep.tolist())  # every sparse cell kept whole
    crowd_kept = sorted(i for i in keep.tolist() if i < 900)
    strongest = np.argsort(-response[:900])[:70]
    assert crowd_kept == sorted(strongest.tolist())  # the spare budget went to the strongest
    assert np.all(np.diff(response[keep]) <= 0)  # strongest first
    # Fewer candidates than the budget: all of them, strongest first.
    few = grid_select(xy[:5], response[:5], 100, (2, 2), (100, 100))
    assert sorted(few.tolist()) == list(range(5))


def test_grid_budget_spreads_keypoints_over_the_image(photos: dict[str, np.ndarray]) -> None:
    photo = cv2.cvtColor(photos["astronaut"], cv2.COLOR_BGR2GRAY)
    w = photo.shape[1]
    # Left half at full contrast, right half at a quarter: the plain budget goes to the left.
    faint = (128 + (photo.astype(np.float32) - 128) * 0.25).astype(np.uint8)
    img = np.hstack([photo[:, : w // 2], faint[:, w // 2 :]])
    plain = extract_features(img, FeatureConfig(max_features=300, working_width_px=None))
    grid = extract_features(
        img,
        FeatureConfig(
            max_features=300, working_width_px=None, keypoint_grid=(4, 4), grid_oversample=8.0
        ),
    )
    assert len(plain) == 300 and len(grid) == 300
    right_plain = float(np.mean(plain.xy[:, 0] >= w // 2))
    right_grid = float(np.mean(grid.xy[:, 0] >= w // 2))
    assert right_grid > right_plain + 0.15, (right_plain, right_grid)
