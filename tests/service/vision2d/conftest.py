"""Fixtures of the 2D module tests: small real-photo objects, scenes and one trained model."""

from __future__ import annotations

from collections.abc import Iterator

import cv2
import numpy as np
import pytest
from wheelchair_perception.service.vision2d.bof import BagOfFeatures
from wheelchair_perception.service.vision2d.datasets import benchmark_objects, benchmark_scenes
from wheelchair_perception.service.vision2d.detector import MultiViewDetector
from wheelchair_perception.service.vision2d.features import FeatureConfig
from wheelchair_perception.service.vision2d.model import Recognizer, TrainingImage, train_recognizer

LABELS = ("astronaut", "coffee", "coins")
FEATURES = FeatureConfig(max_features=600)


@pytest.fixture(autouse=True, scope="session")
def _one_thread() -> Iterator[None]:
    cv2.setNumThreads(1)
    yield


@pytest.fixture(scope="session")
def photos() -> dict[str, np.ndarray]:
    """The benchmark's object photos (BGR, longer side 400 px)."""
    return benchmark_objects()


@pytest.fixture(scope="session")
def model(photos: dict[str, np.ndarray]) -> Recognizer:
    """A 3-object recognizer: each object's photo (15° multi-view set) + 2 renders for the BoF."""
    items = [TrainingImage(photos[lb], lb, name=lb) for lb in LABELS]
    items += [
        TrainingImage(s.image, str(s.label), s.corners_px, view=False)
        for s in benchmark_scenes(11, 2, objects=photos, labels=LABELS)
    ]
    rec, _ = train_recognizer(
        items,
        feature_config=FEATURES,
        bof=BagOfFeatures(100),
        detector=MultiViewDetector(),
        augment=True,
    )
    return rec
