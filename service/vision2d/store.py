"""Model files: a directory with manifest.json and .npz arrays; loading never executes code."""

from __future__ import annotations

import contextlib
import datetime as dt
import hashlib
import json
import logging
import os
import platform
import shutil
import tempfile
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import ValidationError

from service.vision2d.bof import BagOfFeatures
from service.vision2d.detector import MultiViewDetector
from service.vision2d.errors import ModelError
from service.vision2d.features import DESCRIPTOR_SHAPES, ROOTSIFT_LEVELS, FeatureConfig
from service.vision2d.model import Recognizer

logger = logging.getLogger(__name__)

FORMAT_NAME = "wheelchair-perception/vision2d-model"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
BOF_FILE = "bof.npz"
DETECTOR_FILE = "detector.npz"

_RETRAIN = "retrain it with `perception train DATASET --out MODEL`"


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _library_versions() -> dict[str, str]:
    import cv2
    import sklearn

    versions = {
        "python": platform.python_version(),
        "numpy": np.__version__,
        "opencv": str(getattr(cv2, "__version__", "unknown")),
        "scikit-learn": sklearn.__version__,
    }
    with contextlib.suppress(ImportError):
        import skimage

        versions["scikit-image"] = str(getattr(skimage, "__version__", "unknown"))
    return versions


def _on_grid(a: np.ndarray, scale: float) -> bool:
    s = a * np.float32(scale)
    return bool(a.size == 0 or (s.min() >= 0 and s.max() <= 255 and np.all(s == np.round(s))))


def _pack_descriptors(arrays: dict[str, np.ndarray]) -> str:
    """Store float descriptors as uint8 when that is lossless (4× smaller); returns how.

    ``"uint8"``: integer-valued SIFT; ``"uint8/255"``: RootSIFT on its 1/255 grid
    (:func:`service.vision2d.features.quantize_rootsift`); ``"native"``: as they are.
    """
    keys = [k for k in arrays if k.endswith("_descriptors")]
    floats = [arrays[k] for k in keys if arrays[k].dtype == np.float32]
    if not floats:
        return "native"
    for storage, scale in (("uint8", 1.0), ("uint8/255", float(ROOTSIFT_LEVELS))):
        if all(_on_grid(a, scale) for a in floats):
            for k in keys:
                arrays[k] = np.round(arrays[k] * np.float32(scale)).astype(np.uint8)
            return storage
    return "native"


def _savez(path: Path, arrays: dict[str, np.ndarray]) -> None:
    for key, arr in arrays.items():
        if arr.dtype == object:
            raise TypeError(f"{key}: object arrays cannot be stored without pickle")
    payload: dict[str, Any] = dict(arrays)
    np.savez_compressed(path, **payload)


def save_model(model: Recognizer, directory: str | Path) -> Path:
    """Write a trained model to a directory, atomically.

    Everything goes to a temporary sibling directory first, which then replaces ``directory``
    by rename: a reader sees the old model or the new one, never half a model.

    Args:
        model: a fitted :class:`Recognizer`.
        directory: destination (created; an existing model there is replaced).

    Returns:
        The model directory.
    """
    dest = Path(directory)
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{dest.name}.tmp-", dir=dest.parent))
    try:
        bof_arrays = model.bof.state_arrays()
        det_arrays = model.detector.state_arrays()
        storage = _pack_descriptors(det_arrays)
        _savez(tmp / BOF_FILE, bof_arrays)
        _savez(tmp / DETECTOR_FILE, det_arrays)
        dim, dtype = DESCRIPTOR_SHAPES[model.feature_config.descriptor]
        manifest: dict[str, Any] = {
            "format": FORMAT_NAME,
            "format_version": FORMAT_VERSION,
            "created_utc": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
            "classes": model.classes,
            "descriptor": model.feature_config.descriptor,
            "descriptor_dim": dim,
            "descriptor_dtype": dtype,
            "descriptor_storage": storage,
            "feature_config": model.feature_config.model_dump(mode="json"),
            "bof": {
                **model.bof.get_params(),
                "vocabulary_words": int(model.bof.vocabulary_.shape[0]),
                "training_accuracy": float(model.bof.training_accuracy_),
            },
            "detector": model.detector.get_params(),
            "recognizer": model.get_params(),
            "training": model.metadata,
            "libraries": _library_versions(),
            "files": {name: _sha256(tmp / name) for name in (BOF_FILE, DETECTOR_FILE)},
        }
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
        for name in (BOF_FILE, DETECTOR_FILE, MANIFEST):
            with (tmp / name).open("rb") as fh:
                os.fsync(fh.fileno())
        old: Path | None = None
        if dest.exists():
            old = dest.parent / f".{dest.name}.old-{os.getpid()}"
            if old.exists():
                shutil.rmtree(old)
            os.replace(dest, old)
        os.replace(tmp, dest)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    logger.info(
        "event=model_saved dir=%s classes=%d descriptor=%s",
        dest,
        len(model.classes),
        model.feature_config.descriptor,
    )
    return dest


def _load_npz(path: Path, expected_sha: str | None) -> dict[str, np.ndarray]:
    if not path.is_file():
        raise ModelError(f"model file {path} is missing: the model is incomplete; {_RETRAIN}")
    if expected_sha is not None and _sha256(path) != expected_sha:
        raise ModelError(
            f"model file {path} is corrupted (SHA-256 differs from manifest.json); {_RETRAIN}"
        )
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: np.asarray(z[k]) for k in z.files}
    except ValueError as exc:
        # numpy refuses object arrays without pickle: never unpickle a model file.
        raise ModelError(
            f"model file {path} holds Python objects (refused, loading never unpickles): {exc}; "
            f"{_RETRAIN}"
        ) from exc
    except (OSError, EOFError, zipfile.BadZipFile, KeyError) as exc:
        raise ModelError(
            f"model file {path} is truncated or unreadable ({exc}); {_RETRAIN}"
        ) from exc


def load_model(directory: str | Path) -> Recognizer:
    """Load a model written by :func:`save_model`.

    Only JSON and ``np.load(..., allow_pickle=False)`` are used: no code runs while loading.

    Args:
        directory: the model directory.

    Returns:
        The fitted :class:`Recognizer`.

    Raises:
        ModelError: missing, corrupted, truncated or incompatible model (the message names the
            file and what to do).
    """
    base = Path(directory)
    mpath = base / MANIFEST
    if not base.is_dir():
        raise ModelError(f"model directory {base} does not exist; {_RETRAIN}")
    if not mpath.is_file():
        raise ModelError(f"{mpath} is missing: {base} is not a vision2d model; {_RETRAIN}")
    try:
        manifest = json.loads(mpath.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ModelError(f"{mpath} is not valid JSON ({exc}); {_RETRAIN}") from exc
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT_NAME:
        raise ModelError(f"{mpath}: not a {FORMAT_NAME} manifest; {_RETRAIN}")
    version = manifest.get("format_version")
    if version != FORMAT_VERSION:
        raise ModelError(
            f"{mpath}: model format version {version!r}, this build reads version "
            f"{FORMAT_VERSION}; {_RETRAIN}"
        )
    try:
        descriptor = str(manifest["descriptor"])
        feature_config = FeatureConfig(**manifest["feature_config"])
        bof_params = dict(manifest["bof"])
        det_params = dict(manifest["detector"])
        rec_params = dict(manifest.get("recognizer", {}))
        files = dict(manifest.get("files", {}))
        storage = str(manifest.get("descriptor_storage", "native"))
        classes = [str(c) for c in manifest["classes"]]
    except (KeyError, TypeError, ValueError, ValidationError) as exc:
        raise ModelError(f"{mpath}: missing or invalid entry ({exc}); {_RETRAIN}") from exc
    if descriptor not in DESCRIPTOR_SHAPES or feature_config.descriptor != descriptor:
        raise ModelError(f"{mpath}: inconsistent descriptor {descriptor!r}; {_RETRAIN}")
    bof_arrays = _load_npz(base / BOF_FILE, files.get(BOF_FILE))
    det_arrays = _load_npz(base / DETECTOR_FILE, files.get(DETECTOR_FILE))
    dim, dtype = DESCRIPTOR_SHAPES[descriptor]
    for key, arr in det_arrays.items():
        if key.endswith("_descriptors") and arr.size and arr.shape[1] != dim:
            raise ModelError(
                f"{base / DETECTOR_FILE}: {key} has {arr.shape[1]} values per descriptor but the "
                f"manifest says {descriptor!r} ({dim}); the files come from different models; "
                f"{_RETRAIN}"
            )
        if key.endswith("_descriptors"):
            if storage == "uint8/255" and arr.dtype == np.uint8:
                det_arrays[key] = arr.astype(np.float32) / np.float32(ROOTSIFT_LEVELS)
            else:
                det_arrays[key] = arr.astype(dtype, copy=False)
    word_dim = dim * 8 if dtype == "uint8" else dim
    vocab = bof_arrays.get("vocabulary")
    if vocab is None or vocab.ndim != 2 or vocab.shape[1] != word_dim:
        raise ModelError(
            f"{base / BOF_FILE}: vocabulary shape {getattr(vocab, 'shape', None)} does not match "
            f"descriptor {descriptor!r}; {_RETRAIN}"
        )
    bof_accuracy = float(bof_params.pop("training_accuracy", 0.0))
    bof_params.pop("vocabulary_words", None)
    try:
        bof = BagOfFeatures.from_state(bof_params, bof_arrays, training_accuracy=bof_accuracy)
        detector = MultiViewDetector.from_state(det_params, det_arrays, descriptor)
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        raise ModelError(
            f"{base}: model arrays are incomplete or inconsistent ({exc}); {_RETRAIN}"
        ) from exc
    if [str(c) for c in bof.classes_] != classes or [str(c) for c in detector.classes_] != classes:
        raise ModelError(f"{base}: classes in the arrays differ from {mpath}; {_RETRAIN}")
    n_words = bof.vocabulary_.shape[0]
    if bof.coef_.shape[0] != len(classes) or bof.coef_.shape[1] not in (n_words, 3 * n_words):
        raise ModelError(f"{base / BOF_FILE}: SVM coefficients have the wrong shape; {_RETRAIN}")
    detector.feature_config = feature_config
    model = Recognizer(
        feature_config,
        bof,
        detector,
        gate=float(rec_params.get("gate", 0.0)),
        max_classes=rec_params.get("max_classes"),
        metadata=dict(manifest.get("training", {})),
    )
    logger.info(
        "event=model_loaded dir=%s classes=%d descriptor=%s", base, len(classes), descriptor
    )
    return model
