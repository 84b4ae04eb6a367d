"""``perception bench 2d``: the training pieces its runs share (features cache, views, BoF, SVM)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from wheelchair_perception.service.vision2d.augment import synthesize_views
from wheelchair_perception.service.vision2d.bof import BagOfFeatures
from wheelchair_perception.service.vision2d.datasets import (
    Scene,
)
from wheelchair_perception.service.vision2d.detector import View
from wheelchair_perception.service.vision2d.features import (
    FeatureConfig,
    Features,
    extract_features,
)


class FeatureCache:
    """Features of every benchmark image, computed once per descriptor."""

    def __init__(self, max_features: int) -> None:
        self.max_features = max_features
        self._store: dict[tuple[str, str], Features] = {}

    def config(self, descriptor: str) -> FeatureConfig:
        return FeatureConfig(descriptor=descriptor, max_features=self.max_features)  # type: ignore[arg-type]

    def get(self, key: str, image: np.ndarray, descriptor: str) -> Features:
        k = (descriptor, key)
        if k not in self._store:
            self._store[k] = extract_features(image, self.config(descriptor))
        return self._store[k]


def photo_views(
    photos: dict[str, np.ndarray], cache: FeatureCache, descriptor: str, multi_view: bool
) -> dict[str, list[View]]:
    """Detector views per class: the photo alone (single view) or its 15° synthetic set."""
    out: dict[str, list[View]] = {}
    for label, img in photos.items():
        synth = (
            synthesize_views(img)
            if multi_view
            else synthesize_views(img, betas=(), sigmas_px=())[:1]
        )
        out[label] = [
            View(
                cache.get(f"view:{label}:{v.name}", v.image, descriptor),
                v.corners_px,
                v.name,
                source=0,
                to_source=v.to_source,
            )
            for v in synth
        ]
    return out


def bof_training(
    photos: dict[str, np.ndarray],
    train: Sequence[Scene],
    cache: FeatureCache,
    descriptor: str,
) -> tuple[list[Features], list[str]]:
    """BoF training set: each photo's 16 synthetic views + the training renders in clutter."""
    feats: list[Features] = []
    labels: list[str] = []
    for label, img in photos.items():
        for v in synthesize_views(img):
            feats.append(cache.get(f"view:{label}:{v.name}", v.image, descriptor))
            labels.append(label)
    for i, sc in enumerate(train):
        feats.append(cache.get(f"train:{i}", sc.image, descriptor))
        labels.append(str(sc.label))
    return feats, labels


def refit_svm(
    bof: BagOfFeatures,
    feats: Sequence[Features],
    labels: Sequence[str],
    *,
    kernel: str,
    norm: str,
    svm_c: float,
) -> BagOfFeatures:
    """A copy of a fitted BoF with the same vocabulary and new SVMs (kernel map, norm, C)."""
    params = {**bof.get_params(), "kernel": kernel, "norm": norm, "svm_c": svm_c}
    arrays = bof.state_arrays()
    out = BagOfFeatures.from_state(params, arrays)
    counts = np.stack(
        [np.bincount(out.words(f), minlength=out.vocabulary_.shape[0]) for f in feats]
    ).astype(np.float64)
    y = np.searchsorted(out.classes_, np.array(labels, dtype=str))
    out._fit_svms(out._encode(counts), y)
    return out
