"""Bag of Features recognition: visual vocabulary, word histograms, calibrated one-vs-all SVMs."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from typing import Any, Literal

import numpy as np
from scipy.optimize import minimize
from sklearn.cluster import MiniBatchKMeans
from sklearn.kernel_approximation import AdditiveChi2Sampler
from sklearn.model_selection import StratifiedKFold
from sklearn.svm import LinearSVC
from threadpoolctl import threadpool_limits

from .errors import DatasetError, NotFittedError
from .features import DESCRIPTOR_SHAPES, Features

logger = logging.getLogger(__name__)

Kernel = Literal["linear", "hellinger", "chi2"]
Norm = Literal["l1", "l2"]


def descriptors_as_float(descriptors: np.ndarray) -> np.ndarray:
    """Descriptors as float32 vectors for k-means and Euclidean assignment.

    Binary descriptors (uint8, packed bits) are unpacked to 0/1 per bit, so the squared
    Euclidean distance between two unpacked vectors equals their Hamming distance.

    Args:
        descriptors: (N, D) float32, or (N, B) uint8 packed bits.

    Returns:
        (N, D) or (N, 8B) float32.
    """
    if descriptors.dtype == np.uint8:
        return np.unpackbits(descriptors, axis=1).astype(np.float32)
    return np.asarray(descriptors, dtype=np.float32)


def assign_words(
    descriptors: np.ndarray, vocabulary: np.ndarray, vocab_sqnorm: np.ndarray | None = None
) -> np.ndarray:
    """Nearest visual word of every descriptor, by one matrix product.

    ``argmin_j ‖a − b_j‖² = argmin_j (‖b_j‖² − 2 a·b_j)``: ‖a‖² is the same for every word and drops
    out, so the assignment is a GEMM plus an argmin (≈ 3 ms for 1000 × 2000 SIFT on one core),
    much faster than ``KMeans.predict``.

    Args:
        descriptors: (N, D) float32 (already unpacked for binary descriptors).
        vocabulary: (K, D) float32 cluster centres.
        vocab_sqnorm: (K,) squared norms of the centres, precomputed; computed when None.

    Returns:
        (N,) int64 word index per descriptor.
    """
    if descriptors.shape[0] == 0:
        return np.zeros(0, np.int64)
    if vocab_sqnorm is None:
        vocab_sqnorm = np.einsum("kd,kd->k", vocabulary, vocabulary)
    scores = descriptors @ vocabulary.T
    scores *= -2.0
    scores += vocab_sqnorm[None, :]
    return np.argmin(scores, axis=1)


def _platt(decision: np.ndarray, positive: np.ndarray) -> tuple[float, float]:
    """Platt scaling: fit ``P(y=1 | f) = 1 / (1 + exp(A f + B))`` by regularised likelihood.

    Uses Platt's (1999) smoothed targets ``(N+ + 1)/(N+ + 2)`` and ``1/(N- + 2)``.

    Args:
        decision: (N,) SVM decision values (ideally out-of-fold).
        positive: (N,) bool, True where the sample belongs to the class.

    Returns:
        (A, B); A is negative for a useful classifier.
    """
    n_pos = float(positive.sum())
    n_neg = float(positive.size - n_pos)
    target = np.where(positive, (n_pos + 1.0) / (n_pos + 2.0), 1.0 / (n_neg + 2.0))
    f = decision.astype(np.float64)

    def nll(params: np.ndarray) -> tuple[float, np.ndarray]:
        a, b = params
        z = a * f + b
        # log(1 + exp(z)) computed stably; p = sigmoid(-z).
        log1pexp = np.logaddexp(0.0, z)
        loss = float(np.sum(target * log1pexp + (1.0 - target) * (log1pexp - z)))
        p = 1.0 / (1.0 + np.exp(z))
        g = target - p  # d loss / d z
        return loss, np.array([np.sum(g * f), np.sum(g)])

    prior = np.log((n_neg + 1.0) / (n_pos + 1.0))
    res = minimize(nll, np.array([-1.0, prior]), jac=True, method="L-BFGS-B")
    a, b = (float(v) for v in res.x)
    return a, b


class BagOfFeatures:
    """Bag of Features classifier (thesis §4.2): vocabulary → histograms → one-vs-all SVMs.

    scikit-learn conventions: ``__init__`` only stores parameters, ``fit`` validates and returns
    ``self``, learned state ends in ``_``. Everything learned is a plain numpy array, so the model
    is saved and restored without pickle (:mod:`service.vision2d.store`).

    Args:
        vocab_size: requested number of visual words K (reduced when there are fewer descriptors).
        descriptor: descriptor the features are computed with (checked at fit time).
        kernel: explicit feature map before the linear SVM: ``"hellinger"`` (sqrt of the L1
            histogram), ``"chi2"`` (scikit-learn's additive χ² sampler, 2 steps) or ``"linear"``.
        norm: histogram normalisation for the ``"linear"`` kernel (the others use L1).
        svm_c: SVM penalty C.
        max_kmeans_samples: descriptors sampled for k-means (all when fewer).
        calibration_folds: folds for out-of-fold decision values used by Platt scaling.
        random_state: seed of the descriptor sampling, k-means and the CV split.
    """

    def __init__(
        self,
        vocab_size: int = 2000,
        *,
        descriptor: str = "sift",
        kernel: Kernel = "hellinger",
        norm: Norm = "l1",
        svm_c: float = 3.0,
        max_kmeans_samples: int = 150_000,
        calibration_folds: int = 3,
        random_state: int = 0,
    ) -> None:
        self.vocab_size = vocab_size
        self.descriptor = descriptor
        self.kernel = kernel
        self.norm = norm
        self.svm_c = svm_c
        self.max_kmeans_samples = max_kmeans_samples
        self.calibration_folds = calibration_folds
        self.random_state = random_state

    # ------------------------------------------------------------------ parameters
    def get_params(self) -> dict[str, Any]:
        """Constructor parameters, as a JSON-compatible dict."""
        return {
            "vocab_size": self.vocab_size,
            "descriptor": self.descriptor,
            "kernel": self.kernel,
            "norm": self.norm,
            "svm_c": self.svm_c,
            "max_kmeans_samples": self.max_kmeans_samples,
            "calibration_folds": self.calibration_folds,
            "random_state": self.random_state,
        }

    def _validate_params(self) -> None:
        if not isinstance(self.vocab_size, int) or self.vocab_size < 2:
            raise ValueError(f"vocab_size={self.vocab_size!r}: use an integer ≥ 2")
        if self.descriptor not in DESCRIPTOR_SHAPES:
            raise ValueError(
                f"descriptor={self.descriptor!r}: use one of {list(DESCRIPTOR_SHAPES)}"
            )
        if self.kernel not in ("linear", "hellinger", "chi2"):
            raise ValueError(f"kernel={self.kernel!r}: use linear, hellinger or chi2")
        if self.norm not in ("l1", "l2"):
            raise ValueError(f"norm={self.norm!r}: use l1 or l2")
        if not self.svm_c > 0:
            raise ValueError(f"svm_c={self.svm_c!r}: use a positive number")

    # ------------------------------------------------------------------ encoding
    def _check_fitted(self) -> None:
        if not hasattr(self, "vocabulary_"):
            raise NotFittedError("BagOfFeatures is not fitted: call fit() or load a model first")

    @staticmethod
    def _descriptors_of(features: Features | np.ndarray) -> np.ndarray:
        return features.descriptors if isinstance(features, Features) else np.asarray(features)

    def words(self, features: Features | np.ndarray) -> np.ndarray:
        """Visual word index of every descriptor.

        Args:
            features: the image's features, or its (N, D) descriptors.

        Returns:
            (N,) int64 word indices in [0, K).
        """
        self._check_fitted()
        desc = descriptors_as_float(self._descriptors_of(features))
        if desc.shape[0] and desc.shape[1] != self.vocabulary_.shape[1]:
            raise ValueError(
                f"descriptor length {desc.shape[1]} does not match the vocabulary "
                f"({self.vocabulary_.shape[1]}); was the model trained with another descriptor?"
            )
        return assign_words(desc, self.vocabulary_, self._vocab_sqnorm)

    def histogram(self, features: Features | np.ndarray) -> np.ndarray:
        """Word-count histogram of one image, mapped to the SVM's feature space.

        Args:
            features: the image's features, or its (N, D) descriptors.

        Returns:
            (F,) float64 encoded histogram (F = K, or 3K for the χ² map).
        """
        counts = np.bincount(self.words(features), minlength=self.vocabulary_.shape[0])
        return self._encode(counts[None, :].astype(np.float64))[0]

    def _encode(self, counts: np.ndarray) -> np.ndarray:
        """(M, K) word counts → (M, F) SVM inputs."""
        if self.kernel == "linear" and self.norm == "l2":
            nrm = np.linalg.norm(counts, axis=1, keepdims=True)
            return counts / np.maximum(nrm, 1e-12)
        h = counts / np.maximum(counts.sum(axis=1, keepdims=True), 1e-12)
        if self.kernel == "hellinger":
            return np.sqrt(h)
        if self.kernel == "chi2":
            return np.asarray(AdditiveChi2Sampler(sample_steps=2).fit_transform(h))
        return h

    # ------------------------------------------------------------------ fit
    def fit(
        self,
        features_per_image: Sequence[Features | np.ndarray],
        labels: Sequence[str],
        *,
        stage: Callable[[str], object] | None = None,
    ) -> BagOfFeatures:
        """Learn the vocabulary, the SVMs and their calibration.

        Args:
            features_per_image: one :class:`Features` (or (N, D) descriptor array) per image.
            labels: class name of each image.
            stage: called with a stage's name and size as each long step starts (k-means,
                the SVMs and their calibration).

        Returns:
            self.

        Raises:
            DatasetError: no images, mismatched lengths, or no descriptors at all.
            ValueError: invalid constructor parameters.
        """
        self._validate_params()
        t0 = time.perf_counter()
        labels = [str(x) for x in labels]
        if len(features_per_image) == 0:
            raise DatasetError("no training images")
        if len(features_per_image) != len(labels):
            raise DatasetError(
                f"{len(features_per_image)} feature sets but {len(labels)} labels: "
                "give one label per image"
            )
        descs = [self._descriptors_of(f) for f in features_per_image]
        dim, dtype = DESCRIPTOR_SHAPES[self.descriptor]
        for d in descs:
            if d.shape[0] and (d.shape[1] != dim or d.dtype != np.dtype(dtype)):
                raise DatasetError(
                    f"descriptors of shape {d.shape} {d.dtype} do not match descriptor="
                    f"{self.descriptor!r} ({dim} {dtype})"
                )
        n_total = int(sum(d.shape[0] for d in descs))
        if n_total < 2:
            raise DatasetError(
                "the training images gave no descriptors: nothing to build words from"
            )
        say = stage or (lambda _msg: None)
        say(f"vocabulary: k-means of {n_total} descriptors into {self.vocab_size} words")
        k = self._fit_vocabulary(descs, n_total)
        t_vocab = time.perf_counter() - t0

        self.classes_ = np.array(sorted(set(labels)), dtype=str)
        y = np.searchsorted(self.classes_, np.array(labels, dtype=str))
        counts = np.stack([np.bincount(self.words(d), minlength=k) for d in descs]).astype(
            np.float64
        )
        X = self._encode(counts)
        say(f"svm: {len(self.classes_)} one-vs-all SVMs + calibration, {len(descs)} images")
        self._fit_svms(X, y)
        self.n_features_in_ = int(X.shape[1])
        self.training_accuracy_ = float(np.mean(self._predict_index(X) == y))
        logger.info(
            "event=bof_fit images=%d classes=%d descriptors=%d words=%d kernel=%s "
            "train_acc=%.3f vocab_s=%.2f total_s=%.2f",
            len(descs),
            len(self.classes_),
            n_total,
            k,
            self.kernel,
            self.training_accuracy_,
            t_vocab,
            time.perf_counter() - t0,
        )
        return self

    def word_counts(self, features: Features | np.ndarray) -> np.ndarray:
        """Word-count histogram of one image on the fitted vocabulary (not encoded).

        Returns:
            (K,) float64 counts.
        """
        return np.bincount(self.words(features), minlength=self.vocabulary_.shape[0]).astype(
            np.float64
        )

    def refit(self, counts: np.ndarray, labels: Sequence[str]) -> BagOfFeatures:
        """Refit the SVMs and their calibration on word counts, keeping the vocabulary.

        What adding a class to a trained model needs: the images of every class quantized on
        the existing words (no k-means), then every one-vs-all SVM and its Platt sigmoid
        fitted again, since each class's negatives now include the new class.

        Args:
            counts: (M, K) word counts, one row per image.
            labels: (M,) class of each row.

        Returns:
            self.

        Raises:
            DatasetError: no rows, or rows and labels that disagree with each other or with
                the vocabulary.
        """
        self._check_fitted()
        t0 = time.perf_counter()
        counts = np.asarray(counts, np.float64)
        labels = [str(x) for x in labels]
        k = self.vocabulary_.shape[0]
        if counts.ndim != 2 or counts.shape[0] == 0 or counts.shape[1] != k:
            raise DatasetError(
                f"word counts of shape {counts.shape}: expected (images, {k}) for this vocabulary"
            )
        if counts.shape[0] != len(labels):
            raise DatasetError(f"{counts.shape[0]} histograms but {len(labels)} labels")
        self.classes_ = np.array(sorted(set(labels)), dtype=str)
        y = np.searchsorted(self.classes_, np.array(labels, dtype=str))
        X = self._encode(counts)
        self._fit_svms(X, y)
        self.n_features_in_ = int(X.shape[1])
        self.training_accuracy_ = float(np.mean(self._predict_index(X) == y))
        logger.info(
            "event=bof_refit images=%d classes=%d words=%d train_acc=%.3f s=%.2f",
            counts.shape[0],
            len(self.classes_),
            k,
            self.training_accuracy_,
            time.perf_counter() - t0,
        )
        return self

    def _fit_vocabulary(self, descs: list[np.ndarray], n_total: int) -> int:
        """k-means words from (a sample of) all descriptors; returns the number of words."""
        rng = np.random.default_rng(self.random_state)
        stacked = np.concatenate([d for d in descs if d.shape[0]], axis=0)
        if n_total > self.max_kmeans_samples:
            stacked = stacked[rng.choice(n_total, self.max_kmeans_samples, replace=False)]
        sample = descriptors_as_float(stacked)
        k = min(self.vocab_size, max(2, sample.shape[0] // 4))
        if k < self.vocab_size:
            logger.warning(
                "event=vocab_reduced requested=%d used=%d descriptors=%d",
                self.vocab_size,
                k,
                sample.shape[0],
            )
        km = MiniBatchKMeans(
            n_clusters=k,
            batch_size=max(2048, 3 * k),
            n_init=1,
            init_size=min(sample.shape[0], max(3 * k, 300)),
            max_iter=50,
            max_no_improvement=5,
            random_state=self.random_state,
        )
        with threadpool_limits(limits=2):
            km.fit(sample)
        self.vocabulary_ = km.cluster_centers_.astype(np.float32)
        self._vocab_sqnorm = np.einsum("kd,kd->k", self.vocabulary_, self.vocabulary_)
        return k

    def _ovr(self, X: np.ndarray, y: np.ndarray, n_classes: int) -> tuple[np.ndarray, np.ndarray]:
        coef = np.zeros((n_classes, X.shape[1]))
        intercept = np.zeros(n_classes)
        for c in range(n_classes):
            target = (y == c).astype(int)
            if target.min() == target.max():
                intercept[c] = 1.0 if target[0] else -1.0
                continue
            svm = LinearSVC(C=self.svm_c, class_weight="balanced", max_iter=20000, dual="auto")
            svm.fit(X, target)
            coef[c] = svm.coef_[0]
            intercept[c] = svm.intercept_[0]
        return coef, intercept

    def _fit_svms(self, X: np.ndarray, y: np.ndarray) -> None:
        n_classes = len(self.classes_)
        coef, intercept = self._ovr(X, y, n_classes)
        # Out-of-fold decision values for Platt scaling (in-sample ones are overconfident).
        decision = X @ coef.T + intercept
        min_count = int(np.bincount(y, minlength=n_classes).min())
        folds = min(self.calibration_folds, min_count)
        if n_classes > 1 and folds >= 2:
            skf = StratifiedKFold(folds, shuffle=True, random_state=self.random_state)
            for train, test in skf.split(X, y):
                c_k, i_k = self._ovr(X[train], y[train], n_classes)
                decision[test] = X[test] @ c_k.T + i_k
        else:
            logger.warning("event=calibration_in_sample min_images_per_class=%d", min_count)
        a = np.zeros(n_classes)
        b = np.zeros(n_classes)
        for c in range(n_classes):
            if n_classes > 1:
                a[c], b[c] = _platt(decision[:, c], y == c)
        self.coef_ = coef
        self.intercept_ = intercept
        self.platt_a_ = a
        self.platt_b_ = b

    # ------------------------------------------------------------------ predict
    def decision_function(self, features: Features | np.ndarray) -> np.ndarray:
        """Raw one-vs-all SVM outputs ``w·x + b``.

        Returns:
            (C,) float64, one per class in ``classes_`` order.
        """
        self._check_fitted()
        return np.asarray(self.histogram(features) @ self.coef_.T + self.intercept_)

    def _probabilities(self, decision: np.ndarray, normalize: bool) -> np.ndarray:
        z = np.clip(self.platt_a_ * decision + self.platt_b_, -500, 500)
        p = 1.0 / (1.0 + np.exp(z))
        if normalize:
            p = p / max(float(p.sum()), 1e-300)
        return np.asarray(p)

    def predict_proba(
        self, features: Features | np.ndarray, *, normalize: bool = True
    ) -> dict[str, float]:
        """Calibrated class probabilities of one image.

        Each class's SVM output goes through its Platt sigmoid; with ``normalize`` the C values are
        divided by their sum (scikit-learn's one-vs-rest calibration), otherwise each is the
        independent probability that the class is in the image.

        Args:
            features: the image's features, or its (N, D) descriptors.
            normalize: divide by the sum so the values add up to 1.

        Returns:
            ``{label: probability}`` for every class.
        """
        p = self._probabilities(self.decision_function(features), normalize)
        return {str(c): float(v) for c, v in zip(self.classes_, p, strict=True)}

    def _predict_index(self, X: np.ndarray) -> np.ndarray:
        z = np.clip(self.platt_a_ * (X @ self.coef_.T + self.intercept_) + self.platt_b_, -500, 500)
        return np.asarray(np.argmin(z, axis=1))  # the largest sigmoid(−z)

    def predict(self, features: Features | np.ndarray) -> str:
        """The most probable class.

        One-against-all as in the thesis, but the winner is the largest *calibrated* output
        (each SVM through its Platt sigmoid), so it always agrees with :meth:`predict_proba`;
        raw SVM outputs of separately trained classifiers are not on one scale.
        """
        self._check_fitted()
        p = self._probabilities(self.decision_function(features), normalize=False)
        return str(self.classes_[int(np.argmax(p))])

    # ------------------------------------------------------------------ state
    def state_arrays(self) -> dict[str, np.ndarray]:
        """Everything learned, as plain arrays (no objects) for :mod:`service.vision2d.store`."""
        self._check_fitted()
        return {
            "vocabulary": self.vocabulary_,
            "classes": self.classes_.astype(str),
            "coef": self.coef_,
            "intercept": self.intercept_,
            "platt_a": self.platt_a_,
            "platt_b": self.platt_b_,
        }

    @classmethod
    def from_state(
        cls, params: dict[str, Any], arrays: dict[str, np.ndarray], training_accuracy: float = 0.0
    ) -> BagOfFeatures:
        """Rebuild a fitted model from :meth:`get_params` and :meth:`state_arrays`."""
        model = cls(**params)
        model.vocabulary_ = np.asarray(arrays["vocabulary"], np.float32)
        model._vocab_sqnorm = np.einsum("kd,kd->k", model.vocabulary_, model.vocabulary_)
        model.classes_ = np.asarray(arrays["classes"]).astype(str)
        model.coef_ = np.asarray(arrays["coef"], np.float64)
        model.intercept_ = np.asarray(arrays["intercept"], np.float64)
        model.platt_a_ = np.asarray(arrays["platt_a"], np.float64)
        model.platt_b_ = np.asarray(arrays["platt_b"], np.float64)
        model.n_features_in_ = int(model.coef_.shape[1])
        model.training_accuracy_ = training_accuracy
        return model
