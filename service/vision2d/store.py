"""Model files: a directory with manifest.json and .npz arrays; loading never executes code.

A model directory may come from anywhere (copied from another machine, downloaded), so loading
treats it as untrusted input: every size is checked before anything is allocated (the manifest's
length and nesting; each array's header, read with :mod:`numpy.lib.format` without its data,
against the zip directory and the limits below), the manifest is validated field by field
(strict types and bounds), every file's SHA-256 must match the manifest, and every array's
dtype, shape and values are checked before the model is built from them. Anything wrong is a
:class:`~service.vision2d.errors.ModelError` naming the file and the problem. The manifest's
schema and limits are in :mod:`.manifest`, the array checks in :mod:`.npzfiles`; this module
saves (atomically) and loads.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import json
import logging
import os
import platform
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import ValidationError

from .bof import BagOfFeatures
from .detector import MultiViewDetector
from .errors import ModelError
from .features import DESCRIPTOR_SHAPES, ROOTSIFT_LEVELS
from .manifest import (
    _RETRAIN,
    BOF_FILE,
    DETECTOR_FILE,
    FORMAT_NAME,
    FORMAT_VERSION,
    MANIFEST,
    MAX_MODEL_BYTES,
    MODEL_FILES,
    Manifest,
    _parse_manifest,
    _read_manifest,
    _validation_message,
)
from .model import Recognizer
from .npzfiles import _bof_specs, _check_bof, _check_detector, _detector_specs, _load_npz, _sha256

logger = logging.getLogger(__name__)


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


# ---------------------------------------------------------------------------- save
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


def is_model_dir(directory: str | Path) -> bool:
    """True when ``directory`` holds a manifest.json of this model format (not checked further)."""
    mpath = Path(directory) / MANIFEST
    if not mpath.is_file():
        return False
    try:
        doc = _read_manifest(mpath)
    except ModelError:
        return False
    return isinstance(doc, dict) and doc.get("format") == FORMAT_NAME


def check_model_destination(directory: str | Path, *, force: bool = False) -> None:
    """Refuse to write a model where it would destroy anything but a model.

    Accepted: a path that does not exist, an empty folder, or a model folder holding only the
    model's files. With ``force`` anything is replaced.

    Raises:
        FileExistsError: ``directory`` exists and is not (only) a model; the message says what
            is there.
    """
    dest = Path(directory)
    if force or not (dest.exists() or dest.is_symlink()):
        return
    hint = "choose another folder, or pass --force to replace it"
    if not dest.is_dir():
        raise FileExistsError(f"{dest} exists and is not a folder: {hint}")
    entries = sorted(p.name for p in dest.iterdir())
    if not entries:
        return
    if not is_model_dir(dest):
        shown = ", ".join(entries[:3]) + (", …" if len(entries) > 3 else "")
        raise FileExistsError(
            f"{dest} exists and is not a vision2d model (no model {MANIFEST}; it holds "
            f"{shown}): refusing to replace it; {hint}"
        )
    extra = [e for e in entries if e not in MODEL_FILES]
    if extra:
        shown = ", ".join(extra[:3]) + (", …" if len(extra) > 3 else "")
        raise FileExistsError(
            f"{dest} is a model but also holds {shown}, which replacing it would delete; {hint}"
        )


def _remove(path: Path) -> None:
    if path.is_symlink() or not path.is_dir():
        path.unlink(missing_ok=True)
    else:
        shutil.rmtree(path, ignore_errors=True)


def _manifest_doc(model: Recognizer, tmp: Path, storage: str) -> dict[str, Any]:
    """manifest.json of ``model`` whose arrays are in ``tmp``, validated as loading would.

    Raises:
        ModelError: the model exceeds what :func:`load_model` accepts.
    """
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
    try:
        # What is saved must load: the same schema and bounds as load_model's.
        Manifest.model_validate(manifest, strict=True)
    except ValidationError as exc:
        raise ModelError(
            f"this model cannot be saved: it exceeds what loading accepts "
            f"({_validation_message(exc)})"
        ) from exc
    return manifest


def _swap_in(tmp: Path, dest: Path) -> None:
    """Put the complete model ``tmp`` in place of ``dest``: the old one aside, then removed."""
    old: Path | None = None
    if dest.exists() or dest.is_symlink():
        old = dest.parent / f".{dest.name}.old-{os.getpid()}"
        if old.exists() or old.is_symlink():
            _remove(old)
        os.replace(dest, old)
    try:
        os.replace(tmp, dest)
    except BaseException:
        if old is not None:
            os.replace(old, dest)  # put the old model back
        raise
    if old is not None:
        _remove(old)


def save_model(model: Recognizer, directory: str | Path, *, force: bool = False) -> Path:
    """Write a trained model to a directory, atomically.

    Everything goes to a temporary sibling directory first; only once it is complete does it
    take the place of ``directory`` (two renames: the old model aside, the new one in), and the
    old model is removed only after the new one is in place. A reader sees the old model or the
    new one, never half a model; a failure puts the old one back.

    Args:
        model: a fitted :class:`Recognizer`.
        directory: destination (created; an existing model there is replaced).
        force: also replace an existing ``directory`` that is not a model (its files are
            deleted).

    Returns:
        The model directory.

    Raises:
        FileExistsError: ``directory`` exists and is not (only) a model, without ``force``.
        ModelError: the model exceeds what :func:`load_model` accepts (e.g. too many classes).
    """
    dest = Path(directory)
    check_model_destination(dest, force=force)
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{dest.name}.tmp-", dir=dest.parent))
    try:
        # mkdtemp makes it 0700 whatever the umask: the model would stay unreadable to the
        # service's user after `cp -r` or a rename into its folder (deploy/README.md).
        os.chmod(tmp, 0o777 & ~_umask())
        bof_arrays = model.bof.state_arrays()
        det_arrays = model.detector.state_arrays()
        storage = _pack_descriptors(det_arrays)
        _savez(tmp / BOF_FILE, bof_arrays)
        _savez(tmp / DETECTOR_FILE, det_arrays)
        manifest = _manifest_doc(model, tmp, storage)
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
        for name in MODEL_FILES:
            with (tmp / name).open("rb") as fh:
                os.fsync(fh.fileno())
        # Checked again: the folder may have changed while the model was being trained.
        check_model_destination(dest, force=force)
        _swap_in(tmp, dest)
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


def _umask() -> int:
    """This process's umask (from /proc where it is, else set and restored)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


# ---------------------------------------------------------------------------- load
def load_model(directory: str | Path) -> Recognizer:
    """Load a model written by :func:`save_model`, treating its files as untrusted.

    Only JSON and ``numpy.lib.format.read_array(..., allow_pickle=False)`` are used: no code
    runs while loading, and sizes are checked before anything is allocated (see the module).

    Args:
        directory: the model directory.

    Returns:
        The fitted :class:`Recognizer`.

    Raises:
        ModelError: missing, corrupted, truncated, oversized, inconsistent or incompatible
            model (the message names the file and what to do).
    """
    base = Path(directory)
    mpath = base / MANIFEST
    if not base.is_dir():
        raise ModelError(f"model directory {base} does not exist; {_RETRAIN}")
    if not mpath.is_file():
        raise ModelError(f"{mpath} is missing: {base} is not a vision2d model; {_RETRAIN}")
    manifest = _parse_manifest(mpath)
    _dim, dtype = DESCRIPTOR_SHAPES[manifest.descriptor]
    stored = dtype if manifest.descriptor_storage == "native" else "uint8"
    stored_dtype = "|u1" if stored == "uint8" else "<f4"
    bof_arrays = _load_npz(base / BOF_FILE, manifest.files[BOF_FILE], _bof_specs(), MAX_MODEL_BYTES)
    used = sum(a.nbytes for a in bof_arrays.values())
    det_arrays = _load_npz(
        base / DETECTOR_FILE,
        manifest.files[DETECTOR_FILE],
        _detector_specs(len(manifest.classes), stored_dtype),
        MAX_MODEL_BYTES - used,
    )
    _check_bof(bof_arrays, manifest, str(base / BOF_FILE))
    _check_detector(det_arrays, manifest, str(base / DETECTOR_FILE))
    for key, arr in det_arrays.items():
        if key.endswith("_descriptors"):
            if manifest.descriptor_storage == "uint8/255":
                det_arrays[key] = arr.astype(np.float32) / np.float32(ROOTSIFT_LEVELS)
            else:
                det_arrays[key] = arr.astype(dtype, copy=False)
    bof_params = manifest.bof.model_dump(exclude={"vocabulary_words", "training_accuracy"})
    try:
        bof = BagOfFeatures.from_state(
            bof_params, bof_arrays, training_accuracy=manifest.bof.training_accuracy
        )
        detector = MultiViewDetector.from_state(
            manifest.detector.model_dump(exclude_unset=True), det_arrays, manifest.descriptor
        )
    except Exception as exc:
        # Every array and parameter was checked above; this is the last line of defence
        # (e.g. cv2.error from FLANN), so a model file can never crash the caller.
        raise ModelError(
            f"{base}: model arrays are incomplete or inconsistent ({type(exc).__name__}: "
            f"{str(exc).splitlines()[0] if str(exc) else ''}); {_RETRAIN}"
        ) from exc
    detector.feature_config = manifest.feature_config
    model = Recognizer(
        manifest.feature_config,
        bof,
        detector,
        gate=manifest.recognizer.gate,
        max_classes=manifest.recognizer.max_classes,
        metadata=dict(manifest.training),
    )
    logger.info(
        "event=model_loaded dir=%s classes=%d descriptor=%s",
        base,
        len(manifest.classes),
        manifest.descriptor,
    )
    return model
