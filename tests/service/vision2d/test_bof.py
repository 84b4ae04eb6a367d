"""Bag of Features: vocabulary, matmul assignment, calibrated one-vs-all SVMs on real photos."""

from __future__ import annotations

import numpy as np
import pytest
from wheelchair_perception.service.vision2d.augment import synthesize_views
from wheelchair_perception.service.vision2d.bof import (
    BagOfFeatures,
    assign_words,
    descriptors_as_float,
)
from wheelchair_perception.service.vision2d.datasets import benchmark_scenes
from wheelchair_perception.service.vision2d.errors import DatasetError, NotFittedError
from wheelchair_perception.service.vision2d.features import (
    FeatureConfig,
    Features,
    extract_features,
)

from .conftest import LABELS


def _training(
    photos: dict[str, np.ndarray], cfg: FeatureConfig
) -> tuple[list[Features], list[str]]:
    feats, labels = [], []
    for lb in LABELS:
        for v in synthesize_views(photos[lb], step_deg=45.0):
            feats.append(extract_features(v.image, cfg))
            labels.append(lb)
    for s in benchmark_scenes(21, 2, objects=photos, labels=LABELS):
        feats.append(extract_features(s.image, cfg))
        labels.append(str(s.label))
    return feats, labels


@pytest.fixture(scope="module")
def sift_set(photos: dict[str, np.ndarray]) -> tuple[list[Features], list[str]]:
    return _training(photos, FeatureConfig(max_features=400))


def test_assignment_is_nearest_word() -> None:
    rng = np.random.default_rng(1)
    vocab = rng.normal(size=(50, 16)).astype(np.float32)
    desc = rng.normal(size=(200, 16)).astype(np.float32)
    brute = np.argmin(((desc[:, None, :] - vocab[None]) ** 2).sum(-1), axis=1)
    np.testing.assert_array_equal(assign_words(desc, vocab), brute)


def test_binary_descriptors_unpack_to_hamming() -> None:
    rng = np.random.default_rng(2)
    a, b = rng.integers(0, 256, (2, 1, 32), dtype=np.uint8)
    fa, fb = descriptors_as_float(a), descriptors_as_float(b)
    assert fa.shape == (1, 256)
    hamming = int(np.unpackbits(np.bitwise_xor(a, b)).sum())
    assert float(((fa - fb) ** 2).sum()) == hamming


def test_fit_predict_beats_chance(
    sift_set: tuple[list[Features], list[str]], photos: dict[str, np.ndarray]
) -> None:
    feats, labels = sift_set
    bof = BagOfFeatures(100, random_state=0)
    assert bof.fit(feats, labels) is bof
    assert bof.vocabulary_.shape == (100, 128)
    assert list(bof.classes_) == sorted(LABELS)
    test = list(benchmark_scenes(99, 4, objects=photos, labels=LABELS))
    cfg = FeatureConfig(max_features=400)
    hits = 0
    for s in test:
        f = extract_features(s.image, cfg)
        proba = bof.predict_proba(f)
        assert set(proba) == set(LABELS)
        assert abs(sum(proba.values()) - 1.0) < 1e-9
        assert max(proba, key=proba.__getitem__) == bof.predict(f)
        hits += bof.predict(f) == s.label
    # Chance is 1/3; the instance-level task is easy for a BoF even on clutter.
    assert hits / len(test) >= 0.75


def test_state_round_trip_gives_same_probabilities(
    sift_set: tuple[list[Features], list[str]],
) -> None:
    feats, labels = sift_set
    bof = BagOfFeatures(60, kernel="chi2").fit(feats, labels)
    again = BagOfFeatures.from_state(bof.get_params(), bof.state_arrays())
    for f in feats[:5]:
        assert bof.predict_proba(f) == again.predict_proba(f)
    assert all(a.dtype != object for a in bof.state_arrays().values())


def test_orb_works(photos: dict[str, np.ndarray]) -> None:
    cfg = FeatureConfig(descriptor="orb", max_features=300)
    feats, labels = _training(photos, cfg)
    bof = BagOfFeatures(80, descriptor="orb").fit(feats, labels)
    assert bof.vocabulary_.shape == (80, 256)
    assert bof.training_accuracy_ > 0.6
    assert bof.predict(feats[0]) in LABELS


def test_not_fitted_and_bad_input() -> None:
    bof = BagOfFeatures(10)
    with pytest.raises(NotFittedError):
        bof.predict(np.zeros((3, 128), np.float32))
    with pytest.raises(DatasetError):
        bof.fit([], [])
    with pytest.raises(DatasetError):
        bof.fit([np.zeros((5, 128), np.float32)], ["a", "b"])
    with pytest.raises(DatasetError, match="no descriptors"):
        bof.fit([np.zeros((0, 128), np.float32)] * 2, ["a", "b"])
    with pytest.raises(DatasetError, match="do not match"):
        bof.fit([np.zeros((5, 32), np.uint8)] * 2, ["a", "b"])
    with pytest.raises(ValueError, match="vocab_size"):
        BagOfFeatures(1).fit([np.ones((5, 128), np.float32)] * 2, ["a", "b"])


def test_vocabulary_shrinks_with_few_descriptors() -> None:
    rng = np.random.default_rng(3)
    feats = [rng.random((20, 128)).astype(np.float32) * 255 for _ in range(4)]
    bof = BagOfFeatures(1000).fit(feats, ["a", "a", "b", "b"])
    assert bof.vocabulary_.shape[0] == 20
    assert bof.predict(feats[0]) in ("a", "b")
