"""Model files: a directory with manifest.json and .npz arrays; loading never executes code.

A model directory may come from anywhere (copied from another machine, downloaded), so loading
treats it as untrusted input: every size is checked before anything is allocated (the manifest's
length and nesting; each array's header, read with :mod:`numpy.lib.format` without its data,
against the zip directory and the limits below), the manifest is validated field by field
(strict types and bounds), every file's SHA-256 must match the manifest, and every array's
dtype, shape and values are checked before the model is built from them. Anything wrong is a
:class:`~service.vision2d.errors.ModelError` naming the file and the problem.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import hashlib
import json
import logging
import math
import os
import platform
import re
import shutil
import tempfile
import zipfile
from pathlib import Path
from typing import Annotated, Any, Final, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, JsonValue, StringConstraints, ValidationError

from .bof import BagOfFeatures
from .detector import MultiViewDetector
from .errors import ModelError
from .features import (
    DESCRIPTOR_SHAPES,
    ROOTSIFT_LEVELS,
    Descriptor,
    FeatureConfig,
)
from .model import Recognizer

logger = logging.getLogger(__name__)

FORMAT_NAME = "wheelchair-perception/vision2d-model"
FORMAT_VERSION = 1
MANIFEST: Final = "manifest.json"
BOF_FILE: Final = "bof.npz"
DETECTOR_FILE: Final = "detector.npz"
#: Every file of a model directory.
MODEL_FILES = (MANIFEST, BOF_FILE, DETECTOR_FILE)

# Limits on what loading accepts (a 10-class model with 17 views per class is ~15 MB of arrays).
#: Largest manifest.json, bytes.
MAX_MANIFEST_BYTES = 1 << 20
#: Deepest nesting of lists/objects in manifest.json (the format itself uses 3).
MAX_MANIFEST_DEPTH = 16
#: Most classes in one model.
MAX_CLASSES = 4096
#: Longest class label, characters (a folder name).
MAX_LABEL_CHARS = 255
#: Most visual words.
MAX_WORDS = 1 << 20
#: Largest single array, bytes once loaded.
MAX_ARRAY_BYTES = 1 << 30
#: Largest model: every array of both files together, bytes once loaded.
MAX_MODEL_BYTES = 2 << 30
#: Above this many bytes uncompressed, a file must not expand more than
#: MAX_COMPRESSION_RATIO times its size on disk (real models: 1.1-1.6; zeros: ~1000).
RATIO_FREE_BYTES = 16 << 20
MAX_COMPRESSION_RATIO = 32

_RETRAIN = "retrain it with `perception train DATASET --out MODEL`"
_SHA256_HEX = re.compile(r"[0-9a-f]{64}")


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


# ---------------------------------------------------------------------------- manifest schema
_Strict = ConfigDict(extra="forbid", strict=True, frozen=True)
Label = Annotated[str, StringConstraints(min_length=1, max_length=MAX_LABEL_CHARS)]
Sha256 = Annotated[str, StringConstraints(pattern=_SHA256_HEX.pattern)]


class BofEntry(BaseModel):
    """The manifest's ``bof``: BagOfFeatures parameters and two facts about its arrays."""

    model_config = _Strict

    vocab_size: int = Field(ge=2, le=MAX_WORDS)
    descriptor: Descriptor
    kernel: Literal["linear", "hellinger", "chi2"]
    norm: Literal["l1", "l2"]
    svm_c: float = Field(gt=0, le=1e9)
    max_kmeans_samples: int = Field(ge=1, le=1 << 40)
    calibration_folds: int = Field(ge=1, le=1000)
    random_state: int = Field(ge=0, le=2**32 - 1)
    vocabulary_words: int = Field(ge=1, le=MAX_WORDS)
    training_accuracy: float = Field(default=0.0, ge=0, le=1)


class DetectorEntry(BaseModel):
    """The manifest's ``detector``: MultiViewDetector parameters (absent: the default)."""

    model_config = _Strict

    ratio: float = Field(default=0.8, gt=0, le=1)
    strict_ratio: float | None = Field(default=0.7, gt=0, le=1)
    min_inliers: int = Field(default=12, ge=4, le=100_000)
    ransac_reproj_px: float = Field(default=5.0, gt=0, le=1e4)
    trees: int = Field(default=4, ge=1, le=64)
    checks: int = Field(default=64, ge=1, le=1 << 24)
    knn: int = Field(default=8, ge=2, le=256)
    pool_views: bool = True
    duplicate_px: float = Field(default=4.0, ge=0, le=1e6)
    method: Literal["ransac", "magsac", "prosac", "usac", "rho"] = "magsac"
    ransac_iters: int = Field(default=2000, ge=1, le=10_000_000)
    views_to_try: int = Field(default=2, ge=1, le=10_000)
    max_instances: int = Field(default=3, ge=1, le=1000)
    min_area_px2: float = Field(default=400.0, ge=0, le=1e15)
    max_area_factor: float = Field(default=16.0, gt=0, le=1e9)
    max_side_ratio: float = Field(default=8.0, gt=0, le=1e9)
    min_angle_deg: float = Field(default=15.0, ge=0, lt=180)
    min_inlier_spread: float = Field(default=0.02, ge=0, le=1)
    overlap_iou: float = Field(default=0.4, ge=0, le=1)
    inlier_scale: float = Field(default=20.0, gt=0, le=1e9)


class RecognizerEntry(BaseModel):
    """The manifest's ``recognizer``: the class gate."""

    model_config = _Strict

    gate: float = Field(default=0.0, ge=0, le=1)
    max_classes: int | None = Field(default=None, ge=1, le=MAX_CLASSES)


class Manifest(BaseModel):
    """``manifest.json``, validated with strict types and bounds."""

    model_config = _Strict

    format: Literal["wheelchair-perception/vision2d-model"]
    format_version: Literal[1]
    created_utc: str = Field(default="", max_length=64)
    classes: list[Label] = Field(min_length=1, max_length=MAX_CLASSES)
    descriptor: Descriptor
    descriptor_dim: int | None = None
    descriptor_dtype: Literal["float32", "uint8"] | None = None
    descriptor_storage: Literal["native", "uint8", "uint8/255"] = "native"
    feature_config: FeatureConfig
    bof: BofEntry
    detector: DetectorEntry = Field(default_factory=DetectorEntry)
    recognizer: RecognizerEntry = Field(default_factory=RecognizerEntry)
    training: dict[str, JsonValue] = Field(default_factory=dict)
    libraries: dict[str, str] = Field(default_factory=dict)
    files: dict[Literal["bof.npz", "detector.npz"], Sha256]


def _validation_message(exc: ValidationError) -> str:
    """A ValidationError on one line: ``field.path: problem`` for the first few errors."""
    parts = []
    for err in exc.errors()[:3]:
        loc = ".".join(str(x) for x in err["loc"]) or "manifest"
        parts.append(f"{loc}: {err['msg']}")
    more = exc.error_count() - len(parts)
    return "; ".join(parts) + (f" (and {more} more)" if more > 0 else "")


def _json_depth(text: str) -> int:
    """Deepest nesting of ``[``/``{`` in JSON text, strings skipped (no recursion)."""
    depth = deepest = 0
    stripped = re.sub(r'"(?:[^"\\]|\\.)*"', '""', text)
    for ch in re.findall(r"[\[\]{}]", stripped):
        if ch in "[{":
            depth += 1
            deepest = max(deepest, depth)
        else:
            depth -= 1
    return deepest


def _refuse_constant(name: str) -> float:
    raise ValueError(f"{name} is not a number JSON allows")


def _finite_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise ValueError(f"{text[:20]} overflows a float")
    return value


def _read_manifest(mpath: Path) -> Any:
    """The parsed manifest.json, size and nesting checked before parsing.

    Raises:
        ModelError: too large, too deeply nested, not UTF-8 or not JSON (NaN refused).
    """
    try:
        with mpath.open("rb") as fh:
            raw = fh.read(MAX_MANIFEST_BYTES + 1)
    except OSError as exc:
        raise ModelError(f"{mpath} cannot be read ({exc.strerror or exc}); {_RETRAIN}") from exc
    if len(raw) > MAX_MANIFEST_BYTES:
        raise ModelError(
            f"{mpath} is larger than {MAX_MANIFEST_BYTES} bytes: not a model manifest; {_RETRAIN}"
        )
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ModelError(f"{mpath} is not valid JSON (not UTF-8: {exc}); {_RETRAIN}") from exc
    depth = _json_depth(text)
    if depth > MAX_MANIFEST_DEPTH:
        raise ModelError(
            f"{mpath} nests {depth} levels deep (at most {MAX_MANIFEST_DEPTH}): not a model "
            f"manifest; {_RETRAIN}"
        )
    try:
        return json.loads(text, parse_constant=_refuse_constant, parse_float=_finite_float)
    except (ValueError, RecursionError) as exc:
        raise ModelError(f"{mpath} is not valid JSON ({exc}); {_RETRAIN}") from exc


def _parse_manifest(mpath: Path) -> Manifest:
    doc = _read_manifest(mpath)
    if not isinstance(doc, dict) or doc.get("format") != FORMAT_NAME:
        raise ModelError(f"{mpath}: not a {FORMAT_NAME} manifest; {_RETRAIN}")
    version = doc.get("format_version")
    if version != FORMAT_VERSION or isinstance(version, bool):
        raise ModelError(
            f"{mpath}: model format version {version!r}, this build reads version "
            f"{FORMAT_VERSION}; {_RETRAIN}"
        )
    if "files" not in doc:
        # Without the list there is nothing to check the arrays against: refused, never skipped.
        raise ModelError(
            f"{mpath}: no 'files' checksums, so the arrays cannot be verified; {_RETRAIN}"
        )
    try:
        manifest = Manifest.model_validate(doc, strict=True)
    except ValidationError as exc:
        raise ModelError(
            f"{mpath}: invalid entry ({_validation_message(exc)}); {_RETRAIN}"
        ) from exc
    missing = sorted({BOF_FILE, DETECTOR_FILE} - set(manifest.files))
    if missing:
        raise ModelError(f"{mpath}: 'files' lacks the checksum of {missing}; {_RETRAIN}")
    dim, dtype = DESCRIPTOR_SHAPES[manifest.descriptor]
    if (
        manifest.feature_config.descriptor != manifest.descriptor
        or manifest.bof.descriptor != manifest.descriptor
        or manifest.descriptor_dim not in (None, dim)
        or manifest.descriptor_dtype not in (None, dtype)
    ):
        raise ModelError(f"{mpath}: inconsistent descriptor {manifest.descriptor!r}; {_RETRAIN}")
    if len(set(manifest.classes)) != len(manifest.classes):
        raise ModelError(f"{mpath}: a class is listed twice; {_RETRAIN}")
    if manifest.bof.vocabulary_words > manifest.bof.vocab_size:
        raise ModelError(f"{mpath}: bof.vocabulary_words exceeds bof.vocab_size; {_RETRAIN}")
    return manifest


# ---------------------------------------------------------------------------- array files
#: What a stored array may be: (dtype, number of dimensions). "U" = a unicode string array.
_ArraySpec = tuple[str, int]


def _bof_specs() -> dict[str, _ArraySpec]:
    return {
        "vocabulary": ("<f4", 2),
        "classes": ("U", 1),
        "coef": ("<f8", 2),
        "intercept": ("<f8", 1),
        "platt_a": ("<f8", 1),
        "platt_b": ("<f8", 1),
    }


def _detector_specs(n_classes: int, descriptor_dtype: str) -> dict[str, _ArraySpec]:
    specs: dict[str, _ArraySpec] = {"classes": ("U", 1)}
    for ci in range(n_classes):
        specs[f"c{ci}_descriptors"] = (descriptor_dtype, 2)
        specs[f"c{ci}_keypoints"] = ("<f4", 2)
        specs[f"c{ci}_view_of"] = ("<i4", 1)
        specs[f"c{ci}_corners"] = ("<f4", 3)
        specs[f"c{ci}_view_group"] = ("<i4", 1)
        specs[f"c{ci}_view_to_group"] = ("<f8", 3)
    return specs


def _dtype_ok(dtype: np.dtype[Any], want: str) -> bool:
    if want == "U":
        return dtype.kind == "U" and dtype.itemsize <= 4 * MAX_LABEL_CHARS
    return dtype == np.dtype(want)


def _read_header(fh: Any) -> tuple[tuple[int, ...], np.dtype[Any]]:
    """Shape and dtype of a .npy stream, from its header only (the data is not read)."""
    version = np.lib.format.read_magic(fh)
    if version == (1, 0):
        shape, _fortran, dtype = np.lib.format.read_array_header_1_0(fh)
    elif version == (2, 0):
        shape, _fortran, dtype = np.lib.format.read_array_header_2_0(fh)
    else:
        raise ValueError(f".npy format version {version} is not one numpy's savez writes")
    return tuple(int(n) for n in shape), dtype


def _load_npz(
    path: Path, expected_sha: str, specs: dict[str, _ArraySpec], budget: int
) -> dict[str, np.ndarray]:
    """Check a .npz file against its checksum and ``specs``, then load its arrays.

    Nothing is allocated before the sizes are known: the file's size on disk, then for every
    member its .npy header (read without the data) against the uncompressed size in the zip
    directory, the per-array limit, ``budget`` and the compression ratio.

    Args:
        path: the file.
        expected_sha: its SHA-256 from the manifest.
        specs: per array name, (dtype, ndim); exactly these arrays must be present.
        budget: bytes the arrays may take once loaded.

    Raises:
        ModelError: anything that does not match (the message names the file and the array).
    """
    where = f"model file {path}"
    if not path.is_file():
        raise ModelError(f"{where} is missing: the model is incomplete; {_RETRAIN}")
    size_on_disk = path.stat().st_size
    if size_on_disk > budget:
        raise ModelError(f"{where} has {size_on_disk} bytes, over the model limit; {_RETRAIN}")
    if _sha256(path) != expected_sha:
        raise ModelError(f"{where} is corrupted (SHA-256 differs from manifest.json); {_RETRAIN}")
    try:
        with zipfile.ZipFile(path) as zf:
            infos = zf.infolist()
            names = [i.filename for i in infos]
            expected = {f"{k}.npy" for k in specs}
            if len(set(names)) != len(names) or set(names) != expected:
                extra = sorted(set(names) - expected)[:3]
                lacking = sorted(expected - set(names))[:3]
                raise ModelError(
                    f"{where}: unexpected arrays (extra {extra}, missing {lacking}); {_RETRAIN}"
                )
            total = sum(i.file_size for i in infos)
            if total > budget:
                raise ModelError(
                    f"{where}: its arrays would take {total} bytes, more than the "
                    f"{MAX_MODEL_BYTES} a model may; {_RETRAIN}"
                )
            if total > RATIO_FREE_BYTES and total > MAX_COMPRESSION_RATIO * size_on_disk:
                raise ModelError(
                    f"{where} expands {total / max(size_on_disk, 1):.0f} times (at most "
                    f"{MAX_COMPRESSION_RATIO}): not model arrays; {_RETRAIN}"
                )
            for info in infos:
                key = info.filename[: -len(".npy")]
                want_dtype, want_ndim = specs[key]
                if info.flag_bits & 0x1 or info.compress_type not in (
                    zipfile.ZIP_STORED,
                    zipfile.ZIP_DEFLATED,
                ):
                    raise ModelError(f"{where}: {key} is encrypted or oddly compressed; {_RETRAIN}")
                with zf.open(info) as fh:
                    shape, dtype = _read_header(fh)
                    header_bytes = fh.tell()
                if dtype.hasobject:
                    # numpy would need pickle for it: never unpickle a model file.
                    raise ModelError(
                        f"{where}: {key} holds Python objects (refused, loading never "
                        f"unpickles); {_RETRAIN}"
                    )
                if not _dtype_ok(dtype, want_dtype) or len(shape) != want_ndim:
                    raise ModelError(
                        f"{where}: {key} is {dtype.str} with {len(shape)} dimensions, expected "
                        f"{want_dtype} with {want_ndim}; {_RETRAIN}"
                    )
                nbytes = math.prod(shape) * dtype.itemsize
                if nbytes > MAX_ARRAY_BYTES:
                    raise ModelError(
                        f"{where}: {key} claims {shape} ({nbytes} bytes), more than the "
                        f"{MAX_ARRAY_BYTES} an array may; {_RETRAIN}"
                    )
                if header_bytes + nbytes != info.file_size:
                    raise ModelError(
                        f"{where}: {key} claims {shape} ({nbytes} bytes) but holds "
                        f"{info.file_size - header_bytes}; {_RETRAIN}"
                    )
            arrays: dict[str, np.ndarray] = {}
            for info in infos:
                with zf.open(info) as fh:
                    arrays[info.filename[: -len(".npy")]] = np.lib.format.read_array(
                        fh, allow_pickle=False
                    )
            return arrays
    except ModelError:
        raise
    except (OSError, EOFError, ValueError, zipfile.BadZipFile, NotImplementedError) as exc:
        raise ModelError(f"{where} is truncated or unreadable ({exc}); {_RETRAIN}") from exc


def _check(ok: bool, where: str, problem: str) -> None:
    if not ok:
        raise ModelError(f"{where}: {problem}; {_RETRAIN}")


def _finite(a: np.ndarray) -> bool:
    return bool(np.all(np.isfinite(a)))


def _check_bof(bof: dict[str, np.ndarray], manifest: Manifest, where: str) -> None:
    n = len(manifest.classes)
    words = manifest.bof.vocabulary_words
    dim, dtype = DESCRIPTOR_SHAPES[manifest.descriptor]
    word_dim = dim * 8 if dtype == "uint8" else dim
    vocab = bof["vocabulary"]
    _check(
        vocab.shape == (words, word_dim),
        where,
        f"vocabulary shape {vocab.shape} does not match descriptor {manifest.descriptor!r} and "
        f"{words} words",
    )
    _check(_finite(vocab), where, "vocabulary holds NaN or infinity")
    _check(
        [str(c) for c in bof["classes"]] == manifest.classes,
        where,
        "classes in the arrays differ from manifest.json",
    )
    features = 3 * words if manifest.bof.kernel == "chi2" else words
    _check(bof["coef"].shape == (n, features), where, "SVM coefficients have the wrong shape")
    for key in ("intercept", "platt_a", "platt_b"):
        _check(bof[key].shape == (n,), where, f"{key} has shape {bof[key].shape}, expected ({n},)")
    for key in ("coef", "intercept", "platt_a", "platt_b"):
        _check(_finite(bof[key]), where, f"{key} holds NaN or infinity")


def _check_detector(det: dict[str, np.ndarray], manifest: Manifest, where: str) -> None:
    dim, _ = DESCRIPTOR_SHAPES[manifest.descriptor]
    _check(
        [str(c) for c in det["classes"]] == manifest.classes,
        where,
        "classes in the arrays differ from manifest.json",
    )
    for ci, label in enumerate(manifest.classes):
        what = f"class {label!r} (c{ci})"
        desc = det[f"c{ci}_descriptors"]
        xy = det[f"c{ci}_keypoints"]
        view_of = det[f"c{ci}_view_of"]
        corners = det[f"c{ci}_corners"]
        groups = det[f"c{ci}_view_group"]
        to_group = det[f"c{ci}_view_to_group"]
        n_desc, n_views = desc.shape[0], corners.shape[0]
        _check(
            desc.shape[1] == dim,
            where,
            f"{what} has {desc.shape[1]} values per descriptor but the manifest says "
            f"{manifest.descriptor!r} ({dim}); the files come from different models",
        )
        _check(
            n_desc >= manifest.detector.min_inliers,
            where,
            f"{what} has {n_desc} descriptors, fewer than min_inliers",
        )
        _check(desc.dtype == np.uint8 or _finite(desc), where, f"{what}: NaN in descriptors")
        _check(
            xy.shape == (n_desc, 2) and view_of.shape == (n_desc,),
            where,
            f"{what}: keypoints or their view indices disagree with the descriptors",
        )
        _check(_finite(xy), where, f"{what}: keypoints hold NaN or infinity")
        _check(n_views >= 1 and corners.shape == (n_views, 4, 2), where, f"{what}: bad corners")
        _check(_finite(corners), where, f"{what}: corners hold NaN or infinity")
        _check(
            groups.shape == (n_views,) and to_group.shape == (n_views, 3, 3),
            where,
            f"{what}: view arrays disagree on the number of views",
        )
        _check(_finite(to_group), where, f"{what}: view homographies hold NaN or infinity")
        _check(
            bool(view_of.size == 0 or (view_of.min() >= 0 and view_of.max() < n_views)),
            where,
            f"{what}: keypoint view index out of range",
        )
        # Reference frames are numbered 0..G-1 with every one used (the index is built per frame).
        used = np.unique(groups)  # sorted and distinct: 0..G-1 iff it starts at 0, ends at G-1
        _check(
            int(used[0]) == 0 and int(used[-1]) == used.size - 1,
            where,
            f"{what}: view groups are not numbered 0..G-1",
        )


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
        try:
            # What is saved must load: the same schema and bounds as load_model's.
            Manifest.model_validate(manifest, strict=True)
        except ValidationError as exc:
            raise ModelError(
                f"this model cannot be saved: it exceeds what loading accepts "
                f"({_validation_message(exc)})"
            ) from exc
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
        for name in MODEL_FILES:
            with (tmp / name).open("rb") as fh:
                os.fsync(fh.fileno())
        # Checked again: the folder may have changed while the model was being trained.
        check_model_destination(dest, force=force)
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
