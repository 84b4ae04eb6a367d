"""Adding a class to a trained model: vocabulary kept, the new class's SVM fitted (the others'
kept, or every one refitted), one new index."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from wheelchair_perception.service.vision2d.bof import BagOfFeatures
from wheelchair_perception.service.vision2d.datasets import benchmark_scenes
from wheelchair_perception.service.vision2d.errors import DatasetError
from wheelchair_perception.service.vision2d.model import (
    Recognizer,
    TrainingImage,
    add_class,
    train_recognizer,
)
from wheelchair_perception.service.vision2d.store import load_model, save_model

from .conftest import FEATURES


@pytest.fixture(scope="module")
def base(photos: dict[str, np.ndarray]) -> Recognizer:
    items = [TrainingImage(photos[lb], lb, name=lb) for lb in ("astronaut", "coffee")]
    rec, _ = train_recognizer(items, feature_config=FEATURES, bof=BagOfFeatures(100), augment=True)
    return rec


def test_add_class_keeps_the_vocabulary_and_the_other_indexes(
    base: Recognizer, photos: dict[str, np.ndarray], tmp_path: Path
) -> None:
    vocab = base.bof.vocabulary_.copy()
    coef = base.bof.coef_.copy()
    # Every SVM refitted: the base's two are complements of each other (never trained against
    # anything else), so the new class's images score high as either; refitted, they do not.
    model, summary = add_class(
        base, [TrainingImage(photos["coins"], "coins")], augment=True, refit="all"
    )
    assert model.classes == ["astronaut", "coffee", "coins"]
    assert summary.views_per_class["coins"] > 1
    np.testing.assert_array_equal(model.bof.vocabulary_, vocab)
    for label in ("astronaut", "coffee"):
        assert model.detector._indexes[label] is base.detector._indexes[label]
    # The base is left as it was.
    assert base.classes == ["astronaut", "coffee"]
    np.testing.assert_array_equal(base.bof.coef_, coef)
    # Every class is found in scenes it never saw, with the refitted SVMs.
    scenes = list(benchmark_scenes(21, 3, objects=photos, labels=("astronaut", "coffee", "coins")))
    found = [s.label in {d.label for d in model.detect(s.image)} for s in scenes]
    assert sum(found) >= len(scenes) - 1
    # It saves and loads like any model, and detects the same.
    loaded = load_model(save_model(model, tmp_path / "m"))
    assert loaded.classes == model.classes
    s = scenes[0]
    a = [(d.label, d.inliers) for d in model.detect(s.image)]
    b = [(d.label, d.inliers) for d in loaded.detect(s.image)]
    assert a == b


def _rows(bof: BagOfFeatures, label: str) -> list[np.ndarray]:
    i = list(bof.classes_).index(label)
    return [bof.coef_[i], np.array([bof.intercept_[i], bof.platt_a_[i], bof.platt_b_[i]])]


def test_add_class_keeps_the_other_classes_svms_exactly(
    base: Recognizer, photos: dict[str, np.ndarray]
) -> None:
    items = [TrainingImage(photos["coins"], "coins")]
    model, summary = add_class(base, items, augment=True)
    assert summary.extra["refit"] == "new"
    assert list(model.bof.classes_) == ["astronaut", "coffee", "coins"]
    for label in ("astronaut", "coffee"):
        for new, old in zip(_rows(model.bof, label), _rows(base.bof, label), strict=True):
            np.testing.assert_array_equal(new, old)
    # The other classes' calibrated outputs (before normalising over the classes) are the
    # base's on any image.
    labels = ("astronaut", "coffee", "coins")
    scenes = list(benchmark_scenes(21, 3, objects=photos, labels=labels))
    for s in scenes:
        feats = base.extract(s.image)
        p_base = base.bof.predict_proba(feats, normalize=False)
        p_new = model.bof.predict_proba(feats, normalize=False)
        assert {c: p_new[c] for c in p_base} == p_base
    # The new class is found in scenes it never saw (measured: 2 of its 3 and 7 of the 9
    # scenes; refitting every SVM, 3 and 8: this tiny base's SVMs, never trained against a
    # third class, also fire on it and take its share of the normalised probability).
    found = [s.label in {d.label for d in model.detect(s.image)} for s in scenes]
    assert sum(f for f, s in zip(found, scenes, strict=True) if s.label == "coins") >= 2
    assert sum(found) >= len(scenes) - 2
    # Refitting every SVM moves the others' (their negatives now include the new class).
    refit, summary_all = add_class(base, items, augment=True, refit="all")
    assert summary_all.extra["refit"] == "all"
    assert not np.array_equal(_rows(refit.bof, "astronaut")[0], _rows(base.bof, "astronaut")[0])
    with pytest.raises(ValueError, match="refit"):
        add_class(base, items, refit="some")  # type: ignore[arg-type]


def test_add_class_to_a_one_class_base_refits_every_svm(photos: dict[str, np.ndarray]) -> None:
    one, _ = train_recognizer(
        [TrainingImage(photos["astronaut"], "astronaut")],
        feature_config=FEATURES,
        bof=BagOfFeatures(50),
        augment=True,
    )
    model, summary = add_class(one, [TrainingImage(photos["coins"], "coins")], augment=True)
    # The lone class's SVM never saw a negative: it is refitted against the new class.
    assert summary.extra["refit"] == "all"
    assert model.classes == ["astronaut", "coins"]
    assert np.any(model.bof.coef_[0] != 0)


def test_add_class_replaces_an_existing_label(
    base: Recognizer, photos: dict[str, np.ndarray]
) -> None:
    model, _ = add_class(base, [TrainingImage(photos["coins"], "coffee")])
    assert model.classes == ["astronaut", "coffee"]
    assert model.detector._indexes["coffee"] is not base.detector._indexes["coffee"]


def test_add_class_refuses_mixed_labels_and_textureless_images(
    base: Recognizer, photos: dict[str, np.ndarray]
) -> None:
    with pytest.raises(DatasetError, match="one class"):
        add_class(base, [TrainingImage(photos["coins"], "a"), TrainingImage(photos["coins"], "b")])
    flat = np.full((200, 200, 3), 128, np.uint8)
    with pytest.raises(DatasetError):
        add_class(base, [TrainingImage(flat, "flat")])


def test_mask_drops_the_background_keypoints(photos: dict[str, np.ndarray]) -> None:
    img = photos["coins"]
    mask = np.zeros(img.shape[:2], bool)
    mask[:, : img.shape[1] // 2] = True
    _, full = train_recognizer([TrainingImage(img, "c")], feature_config=FEATURES)
    _, half = train_recognizer([TrainingImage(img, "c", mask=mask)], feature_config=FEATURES)
    assert 0 < half.features_total < 0.8 * full.features_total
    with pytest.raises(DatasetError, match="mask of shape"):
        train_recognizer([TrainingImage(img, "c", mask=mask[:10])], feature_config=FEATURES)


def test_refit_checks_its_input(base: Recognizer) -> None:
    bof = BagOfFeatures.from_state(base.bof.get_params(), base.bof.state_arrays())
    k = bof.vocabulary_.shape[0]
    with pytest.raises(DatasetError, match="expected"):
        bof.refit(np.zeros((2, k + 1)), ["a", "b"])
    with pytest.raises(DatasetError, match="labels"):
        bof.refit(np.ones((2, k)), ["a"])
    bof.refit(np.eye(k)[:4] + 1, ["a", "a", "b", "b"])
    assert list(bof.classes_) == ["a", "b"]
    np.testing.assert_array_equal(bof.vocabulary_, base.bof.vocabulary_)
