"""The 2D module as the pipeline uses it: features once → BoF probabilities → multi-view checks."""

from __future__ import annotations

import copy
import logging
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from sklearn.model_selection import StratifiedKFold

from .augment import synthesize_views
from .bof import BagOfFeatures, _platt
from .classindex import index_views
from .detector import Detection2D, MultiViewDetector, View
from .errors import DatasetError
from .features import FeatureConfig, Features, extract_features
from .geometry import rect_corners
from .manifest import enrolled_sizes

logger = logging.getLogger(__name__)


def combined_score(probability: float, inliers: int, inlier_scale: float) -> float:
    """Detection score from recognition and geometry (noisy-OR of two pieces of evidence).

    ``score = 1 − (1 − p) · (1 − q)`` with ``p`` the BoF probability of the class and
    ``q = n / (n + n0)`` the geometric confidence of ``n`` homography inliers (``n0 =
    inlier_scale``, 20 by default: 12 inliers → 0.375, 50 → 0.71, 100 → 0.83). Either strong
    piece of evidence gives a high score; a verified detection never scores below ``q``.

    Args:
        probability: BoF probability in [0, 1] (NaN: treated as 0).
        inliers: RANSAC inliers.
        inlier_scale: n0.

    Returns:
        Score in [0, 1).
    """
    p = 0.0 if not np.isfinite(probability) else float(np.clip(probability, 0.0, 1.0))
    q = inliers / (inliers + inlier_scale)
    return float(1.0 - (1.0 - p) * (1.0 - q))


@dataclass
class TrainingImage:
    """One training image.

    Attributes:
        image: BGR image.
        label: class.
        corners_px: (4, 2) object corners (None: the whole image).
        bof: use it to train the recognizer (BoF).
        view: use it as a detector view (only keypoints inside the corners are indexed).
        name: for logs.
        mask: (H, W) bool, True on the object (None: every pixel); keypoints outside it are
            dropped from the image itself (not from its synthetic views, whose background is
            the image's own).
    """

    image: np.ndarray
    label: str
    corners_px: np.ndarray | None = None
    bof: bool = True
    view: bool = True
    name: str = ""
    mask: np.ndarray | None = None


@dataclass
class TrainingSummary:
    """What training did (for the CLI's summary and the model manifest)."""

    classes: list[str]
    images_per_class: dict[str, int]
    views_per_class: dict[str, int]
    features_total: int
    vocabulary_words: int
    training_accuracy: float
    seconds: float
    extra: dict[str, Any] = field(default_factory=dict)


class Recognizer:
    """Recognition + detection for the pipeline: :meth:`detect` an image, get every object.

    One frame: features are extracted ONCE and shared; the BoF gives class probabilities; the
    classes whose probability is at least ``gate``, at most ``max_classes`` of them, most
    probable first (the top one always), are verified by the multi-view detector
    (``gate=0, max_classes=None``: every class; docs/RESULTS.md compares both); each verified
    instance gets :func:`combined_score`.

    Args:
        feature_config: how features are computed (must be the one the models were trained with).
        bof: fitted :class:`BagOfFeatures`.
        detector: fitted :class:`MultiViewDetector`.
        gate: minimum BoF probability for a class to be verified (0: no threshold).
        max_classes: verify at most this many classes, most probable first (None: no limit).
        metadata: free information kept in the model manifest (training data hash, …).
    """

    def __init__(
        self,
        feature_config: FeatureConfig,
        bof: BagOfFeatures,
        detector: MultiViewDetector,
        *,
        gate: float = 0.05,
        max_classes: int | None = 3,
        metadata: dict[str, Any] | None = None,
    ) -> None:
        self.feature_config = feature_config
        #: Features of the live frames only, when they differ from the views' (set by the
        #: pipeline's `frame_features`): None = `feature_config`.
        self.frame_feature_config: FeatureConfig | None = None
        self.bof = bof
        self.detector = detector
        self.gate = gate
        self.max_classes = max_classes
        self.metadata: dict[str, Any] = dict(metadata or {})
        #: Per enrolled class, its measured (length, width, height), metres.
        self.known_sizes = enrolled_sizes(self.metadata)

    @property
    def classes(self) -> list[str]:
        """Class labels, sorted."""
        return [str(c) for c in self.detector.classes_]

    def extract(self, image_bgr: np.ndarray) -> Features:
        """Features of a frame: `frame_feature_config` when set, else the model's."""
        return extract_features(image_bgr, self.frame_feature_config or self.feature_config)

    def tune_frames(self, frame_features: dict[str, Any] | None, checks: int | None) -> None:
        """Frame-side speed options (docs/PERFORMANCE.md, speed2d): FeatureConfig fields for
        the live frames only (the model's views keep theirs: e.g. the first octave at the
        frame's own resolution, `pyramid_scale` 0.5 with `sift_sigma` 1.0) and the FLANN
        checks of the verification (None: the model's).

        Raises:
            ValueError: a field that is not a FeatureConfig field, or the descriptor changed
                (the views' descriptors must match the frames').
        """
        if frame_features:
            cfg = FeatureConfig.model_validate(
                {**self.feature_config.model_dump(), **frame_features}
            )
            if cfg.descriptor != self.feature_config.descriptor:
                raise ValueError(
                    f"frame_features: descriptor {cfg.descriptor!r} differs from the model's "
                    f"{self.feature_config.descriptor!r}"
                )
            self.frame_feature_config = cfg
        else:
            self.frame_feature_config = None
        if checks is not None:
            self.detector.checks = int(checks)

    def classify(self, features: Features) -> dict[str, float]:
        """BoF class probabilities (normalised, sum 1)."""
        return self.bof.predict_proba(features)

    def detect(
        self, image_bgr: np.ndarray, *, timings: dict[str, float] | None = None
    ) -> list[Detection2D]:
        """Every trained object verified in a frame.

        Args:
            image_bgr: (H, W, 3) BGR or (H, W) gray frame.
            timings: when given, per-stage milliseconds are written to it: ``features``,
                ``quantization``, ``svm``, ``matching``, ``homography``, ``total``.

        Returns:
            Detections, best score first (empty when none of the objects is in the frame).
        """
        t0 = time.perf_counter()
        feats = self.extract(image_bgr)
        t_feat = (time.perf_counter() - t0) * 1e3
        dets = self.detect_features(feats, timings=timings)
        if timings is not None:
            timings["features"] = t_feat
            timings["total"] = (time.perf_counter() - t0) * 1e3
        return dets

    def detect_features(
        self, features: Features, *, timings: dict[str, float] | None = None
    ) -> list[Detection2D]:
        """Like :meth:`detect` for a caller that already has the frame's features."""
        t0 = time.perf_counter()
        if len(features):
            words = self.bof.words(features)
            t1 = time.perf_counter()
            counts = np.bincount(words, minlength=self.bof.vocabulary_.shape[0])
            x = self.bof._encode(counts[None, :].astype(np.float64))[0]
            decision = x @ self.bof.coef_.T + self.bof.intercept_
            prob = self.bof._probabilities(decision, normalize=True)
        else:
            t1 = t0
            prob = np.full(len(self.bof.classes_), 1.0 / max(len(self.bof.classes_), 1))
        t2 = time.perf_counter()
        probs = {str(c): float(p) for c, p in zip(self.bof.classes_, prob, strict=True)}
        order = sorted(probs, key=lambda c: -probs[c])
        todo = [c for c in order if probs[c] >= self.gate] or order[:1]
        if self.max_classes is not None:
            todo = todo[: self.max_classes]
        stage: dict[str, float] = {}
        dets = self.detector.detect(features, todo, timings=stage)
        for d in dets:
            d.probability = probs.get(d.label, float("nan"))
            d.known_size_m = self.known_sizes.get(d.label)
            d.score = combined_score(d.probability, d.inliers, self.detector.inlier_scale)
        dets.sort(key=lambda d: -d.score)
        if timings is not None:
            timings["quantization"] = (t1 - t0) * 1e3
            timings["svm"] = (t2 - t1) * 1e3
            timings["matching"] = stage.get("matching", 0.0)
            timings["homography"] = stage.get("homography", 0.0)
            timings["refine"] = stage.get("refine", 0.0)
            timings.setdefault("features", 0.0)
        logger.debug(
            "event=detect n=%d labels=%s verified_classes=%d",
            len(dets),
            ",".join(d.label for d in dets),
            len(todo),
        )
        return dets

    def get_params(self) -> dict[str, Any]:
        """Recognizer-level parameters (gate, max_classes)."""
        return {"gate": self.gate, "max_classes": self.max_classes}


_Variant = tuple[np.ndarray, np.ndarray | None, str, np.ndarray | None]


def _variants(item: TrainingImage, augment: bool, opts: dict[str, Any]) -> list[_Variant]:
    """(image, corners, name, to_source) of a training image, then of its synthetic views."""
    corners = item.corners_px
    variants: list[_Variant] = [(item.image, corners, item.name, None)]
    if augment:
        synth = synthesize_views(item.image, corners, **opts)
        variants += [
            (v.image, v.corners_px, f"{item.name}:{v.name}", v.to_source) for v in synth[1:]
        ]
    return variants


def _check_training_set(
    labels: list[str],
    per_class: dict[str, int],
    views: dict[str, list[View]],
    bof_labels: list[str],
) -> None:
    """Every class has a detector view with features and a BoF image, else DatasetError."""
    missing = [lb for lb in labels if lb not in views]
    if missing:
        raise DatasetError(f"classes without any detector view: {missing}")
    for lb in labels:
        if sum(len(v.features) for v in views[lb]) == 0:
            raise DatasetError(
                f"class {lb!r}: no features in any of its {per_class[lb]} images; use sharper, "
                f"more textured photos"
            )
    if len(set(bof_labels)) < len(labels):
        raise DatasetError("every class needs at least one recognition (BoF) training image")


def _masked(feats: Features, mask: np.ndarray | None) -> Features:
    """The features whose keypoint lies on the mask (all of them without a mask)."""
    if mask is None or len(feats) == 0:
        return feats
    m = np.asarray(mask, bool)
    if m.shape != (feats.image_size[1], feats.image_size[0]):
        raise DatasetError(f"mask of shape {m.shape} does not match its image {feats.image_size}")
    u = np.clip(np.round(feats.xy[:, 0]).astype(np.int64), 0, m.shape[1] - 1)
    v = np.clip(np.round(feats.xy[:, 1]).astype(np.int64), 0, m.shape[0] - 1)
    return feats.select(np.flatnonzero(m[v, u]))


def _extract_all(
    images: Sequence[TrainingImage],
    cfg: FeatureConfig,
    augment: bool,
    opts: dict[str, Any],
    progress: Callable[[int], object] | None,
) -> tuple[list[Features], list[str], dict[str, list[View]], dict[str, int], int]:
    """Features of every image (and synthetic view): BoF features with their labels, detector
    views per class, images per class and the number of features."""
    bof_feats: list[Features] = []
    bof_labels: list[str] = []
    views: dict[str, list[View]] = {}
    per_class: dict[str, int] = {}
    n_features = 0
    for source, item in enumerate(images):
        per_class[item.label] = per_class.get(item.label, 0) + 1
        for img, c, name, to_source in _variants(item, augment and item.view, opts):
            feats = extract_features(img, cfg)
            if to_source is None:
                feats = _masked(feats, item.mask)
            n_features += len(feats)
            if progress is not None:
                progress(1)
            if item.bof:
                bof_feats.append(feats)
                bof_labels.append(item.label)
            if item.view:
                cc = rect_corners(*feats.image_size) if c is None else np.asarray(c, np.float32)
                views.setdefault(item.label, []).append(
                    View(feats, cc, name, source=source, to_source=to_source)
                )
    return bof_feats, bof_labels, views, per_class, n_features


def train_recognizer(
    images: Sequence[TrainingImage],
    *,
    feature_config: FeatureConfig | None = None,
    bof: BagOfFeatures | None = None,
    detector: MultiViewDetector | None = None,
    augment: bool = False,
    augment_options: Mapping[str, Any] | None = None,
    gate: float = 0.05,
    max_classes: int | None = 3,
    progress: Callable[[int], object] | None = None,
    metadata: dict[str, Any] | None = None,
    stage: Callable[[str], object] | None = None,
) -> tuple[Recognizer, TrainingSummary]:
    """Train the whole 2D module from labelled images.

    Every image's features are computed once and used by both the BoF (``bof=True`` images) and
    the detector (``view=True`` images). With ``augment``, each view image is expanded into the
    15° multi-view set of :func:`service.vision2d.augment.synthesize_views` (pitch/yaw ±45°,
    light, blur); when the image also trains the BoF, so do its synthetic views.

    Args:
        images: the training images.
        feature_config: features (default RootSIFT, 1000 keypoints).
        bof: an unfitted BagOfFeatures (default ``BagOfFeatures(2000)``; its descriptor is set).
        detector: an unfitted MultiViewDetector (default parameters).
        augment: synthesise multi-view training data.
        augment_options: keyword arguments for ``synthesize_views``.
        gate: the recognizer's class gate.
        max_classes: the recognizer's limit on verified classes.
        progress: called with 1 after each feature extraction (e.g. ``tqdm.update``).
        metadata: stored with the model.
        stage: called with a stage's name and size as each step after the features starts
            (k-means, the SVMs, the view indexes).

    Returns:
        (the fitted Recognizer, a TrainingSummary).

    Raises:
        DatasetError: no images, a class with no view, or a class with no usable features.
    """
    t0 = time.perf_counter()
    cfg = feature_config or FeatureConfig()
    if not images:
        raise DatasetError("no training images")
    bof_model = bof if bof is not None else BagOfFeatures(2000)
    bof_model.descriptor = cfg.descriptor
    det = detector if detector is not None else MultiViewDetector()
    det.feature_config = cfg
    bof_feats, bof_labels, views, per_class, n_features = _extract_all(
        images, cfg, augment, dict(augment_options or {}), progress
    )
    labels = sorted(per_class)
    _check_training_set(labels, per_class, views, bof_labels)
    bof_model.fit(bof_feats, bof_labels, stage=stage)
    if stage is not None:
        n_views = sum(len(v) for v in views.values())
        stage(f"views: FLANN indexes of {n_views} views in {len(views)} classes")
    det.fit(views)
    model = Recognizer(cfg, bof_model, det, gate=gate, max_classes=max_classes, metadata=metadata)
    summary = TrainingSummary(
        classes=labels,
        images_per_class=per_class,
        views_per_class={lb: len(views[lb]) for lb in labels},
        features_total=n_features,
        vocabulary_words=int(bof_model.vocabulary_.shape[0]),
        training_accuracy=float(bof_model.training_accuracy_),
        seconds=time.perf_counter() - t0,
    )
    logger.info(
        "event=recognizer_trained classes=%d images=%d features=%d words=%d train_acc=%.3f s=%.1f",
        len(labels),
        len(images),
        n_features,
        summary.vocabulary_words,
        summary.training_accuracy,
        summary.seconds,
    )
    return model, summary


def _stored_view_counts(base: Recognizer, skip: str) -> tuple[list[np.ndarray], list[str]]:
    """Word counts of every stored detector view of the base's classes (but ``skip``).

    A model keeps no training histograms, but its detector keeps every view's descriptors
    (those inside the object's corners; for whole-image views, all of them): quantized on the
    vocabulary they give back the BoF's training set, so the SVMs can be refitted without the
    original images.
    """
    counts: list[np.ndarray] = []
    labels: list[str] = []
    for label in base.classes:
        if label == skip:
            continue
        for desc in base.detector._indexes[label].descriptors:
            counts.append(base.bof.word_counts(desc))
            labels.append(label)
    return counts, labels


def _with_new_svm(
    base: BagOfFeatures, label: str, counts: np.ndarray, labels: Sequence[str]
) -> BagOfFeatures:
    """``base``'s SVMs and calibration as they are, plus ``label``'s one-vs-all SVM.

    The new SVM is fitted on every row (``label``'s positive, the rest negative) with the
    base's parameters, its Platt sigmoid on out-of-fold decision values (as in training); a
    ``label`` the base has is replaced. The other classes' rows are copied unchanged, so their
    decision values and probabilities before normalisation are exactly the base's.
    """
    bof = BagOfFeatures.from_state(base.get_params(), base.state_arrays())
    X = bof._encode(np.asarray(counts, np.float64))
    positive = np.array([lb == label for lb in labels])
    # `_ovr` with one class fits the SVM of the rows whose index is 0: here the new class's.
    y = (~positive).astype(np.int64)
    coef, intercept = bof._ovr(X, y, 1)
    decision = X @ coef[0] + intercept[0]
    folds = min(bof.calibration_folds, int(positive.sum()), int((~positive).sum()))
    if folds >= 2:
        skf = StratifiedKFold(folds, shuffle=True, random_state=bof.random_state)
        for train, test in skf.split(X, y):
            c_k, i_k = bof._ovr(X[train], y[train], 1)
            decision[test] = X[test] @ c_k[0] + i_k[0]
    else:
        logger.warning("event=calibration_in_sample label=%s", label)
    a, b = _platt(decision, positive)
    others = [i for i, c in enumerate(bof.classes_) if c != label]
    names = [str(bof.classes_[i]) for i in others] + [label]
    order = np.argsort(names, kind="stable")
    bof.classes_ = np.array(names, dtype=str)[order]
    bof.coef_ = np.vstack([bof.coef_[others], coef])[order]
    bof.intercept_ = np.r_[bof.intercept_[others], intercept][order]
    bof.platt_a_ = np.r_[bof.platt_a_[others], a][order]
    bof.platt_b_ = np.r_[bof.platt_b_[others], b][order]
    y_all = np.searchsorted(bof.classes_, np.array(labels, dtype=str))
    bof.training_accuracy_ = float(np.mean(bof._predict_index(X) == y_all))
    logger.info(
        "event=bof_class_added label=%s images=%d positives=%d train_acc=%.3f",
        label,
        X.shape[0],
        int(positive.sum()),
        bof.training_accuracy_,
    )
    return bof


def _detector_with_class(
    det: MultiViewDetector, label: str, views: list[View]
) -> MultiViewDetector:
    """A copy of ``det`` with ``label``'s index built from its views alone (the others'
    shared)."""
    index = index_views(
        label, views, pool_views=det.pool_views, min_inliers=det.min_inliers, trees=det.trees
    )
    new_det = copy.copy(det)
    new_det._indexes = {**det._indexes, label: index}
    new_det.views_ = {**getattr(det, "views_", {}), label: views}
    new_det.classes_ = np.array(sorted(new_det._indexes), dtype=str)
    return new_det


def _bof_with_class(
    base: Recognizer,
    label: str,
    feats: Sequence[Features],
    labels: Sequence[str],
    refit: Literal["new", "all"],
) -> tuple[BagOfFeatures, Literal["new", "all"]]:
    """The BoF with ``label`` (its images ``feats``) added to the base's, and which SVMs were
    fitted: the new class's alone, or all of them when asked or when the base has fewer than
    two other classes."""
    counts, count_labels = _stored_view_counts(base, label)
    counts += [base.bof.word_counts(f) for f in feats]
    count_labels += list(labels)
    if refit == "new" and len(set(count_labels) - {label}) >= 2:
        return _with_new_svm(base.bof, label, np.stack(counts), count_labels), "new"
    bof = BagOfFeatures.from_state(base.bof.get_params(), base.bof.state_arrays())
    return bof.refit(np.stack(counts), count_labels), "all"


def add_class(
    base: Recognizer,
    images: Sequence[TrainingImage],
    *,
    augment: bool = False,
    augment_options: Mapping[str, Any] | None = None,
    progress: Callable[[int], object] | None = None,
    metadata: dict[str, Any] | None = None,
    refit: Literal["new", "all"] = "new",
) -> tuple[Recognizer, TrainingSummary]:
    """A new model: ``base`` plus one class, without re-clustering the vocabulary.

    The new class's images are quantized on the base's words. With ``refit="new"`` (default)
    only the new class's one-vs-all SVM and its calibration are fitted (negatives: the base's
    stored views, see :func:`_stored_view_counts`) and every other class keeps its SVM and
    calibration exactly; with ``"all"`` every SVM is refitted on them (each class's negatives
    then include the new class, and its gate moves). With fewer than two other classes every
    SVM is refitted (a lone class's SVM never saw a negative). The new class's FLANN index is
    built alone and the other classes' indexes are shared with ``base``, which is left
    unchanged. A label the base already has is replaced (re-enrolment).

    Args:
        base: the trained model.
        images: the new class's images, all with one label.
        augment: synthesise the 15° multi-view set of every view image (as in training).
        augment_options: keyword arguments for ``synthesize_views``.
        progress: called with 1 after each feature extraction.
        metadata: merged into the base's metadata.
        refit: "new" (only the new class's SVM) or "all" (every SVM).

    Returns:
        (the new Recognizer, a TrainingSummary of the new class and the whole model; its
        ``extra["refit"]`` says which SVMs were fitted).

    Raises:
        DatasetError: no images, several labels, or too few features for a view index.
    """
    t0 = time.perf_counter()
    if refit not in ("new", "all"):
        raise ValueError(f"refit={refit!r}: use 'new' or 'all'")
    labels = sorted({im.label for im in images})
    if len(labels) != 1:
        raise DatasetError(f"add_class takes the images of one class, got labels {labels}")
    label = labels[0]
    cfg = base.feature_config
    bof_feats, bof_labels, views, per_class, n_features = _extract_all(
        images, cfg, augment, dict(augment_options or {}), progress
    )
    _check_training_set([label], per_class, views, bof_labels)
    new_det = _detector_with_class(base.detector, label, views[label])
    bof, refit = _bof_with_class(base, label, bof_feats, bof_labels, refit)
    meta = {**base.metadata, **(metadata or {})}
    model = Recognizer(
        cfg, bof, new_det, gate=base.gate, max_classes=base.max_classes, metadata=meta
    )
    summary = TrainingSummary(
        classes=model.classes,
        images_per_class=per_class,
        views_per_class={label: len(views[label])},
        features_total=n_features,
        vocabulary_words=int(bof.vocabulary_.shape[0]),
        training_accuracy=float(bof.training_accuracy_),
        seconds=time.perf_counter() - t0,
        extra={"refit": refit},
    )
    logger.info(
        "event=class_added label=%s classes=%d images=%d features=%d refit=%s train_acc=%.3f "
        "s=%.1f",
        label,
        len(model.classes),
        len(images),
        n_features,
        refit,
        summary.training_accuracy,
        summary.seconds,
    )
    return model, summary


#: Alias used by the pipeline documentation.
Model2D = Recognizer
