"""The model manifest (manifest.json): format, limits, strict schema, and its untrusted parsing.

The manifest is read as untrusted input: its length and nesting are checked before parsing, NaN
and overflowing numbers are refused, and every field is validated with strict types and bounds
(:class:`Manifest`). Anything wrong is a :class:`~service.vision2d.errors.ModelError`.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any, Final, Literal

from pydantic import BaseModel, ConfigDict, Field, JsonValue, StringConstraints, ValidationError

from .errors import ModelError
from .features import DESCRIPTOR_SHAPES, Descriptor, FeatureConfig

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


#: Largest enrolled size a model may hold, metres (a room's span).
MAX_ENROLLED_SIZE_M = 20.0


def enrolled_sizes(metadata: Mapping[str, Any]) -> dict[str, tuple[float, float, float]]:
    """The enrolled classes' measured sizes: ``metadata["enrolled"][label]["size_lwh_m"]``.

    Labels enrolled without a measured size are left out.

    Raises:
        ValueError: an entry that is not three finite sizes in (0, MAX_ENROLLED_SIZE_M] metres
            (the message names its label).
    """
    enrolled = metadata.get("enrolled")
    if not isinstance(enrolled, Mapping):
        return {}
    out: dict[str, tuple[float, float, float]] = {}
    for label, record in enrolled.items():
        raw = record.get("size_lwh_m") if isinstance(record, Mapping) else None
        if raw is None:
            continue
        ok = isinstance(raw, list | tuple) and len(raw) == 3
        ok = ok and all(isinstance(v, int | float) and not isinstance(v, bool) for v in raw)
        ok = ok and all(math.isfinite(v) and 0 < v <= MAX_ENROLLED_SIZE_M for v in raw)
        if not ok:
            raise ValueError(
                f"enrolled class {label!r}: size_lwh_m must be 3 sizes in "
                f"(0, {MAX_ENROLLED_SIZE_M:g}] m, got {raw!r}"
            )
        out[str(label)] = (float(raw[0]), float(raw[1]), float(raw[2]))
    return out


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
    try:
        enrolled_sizes(manifest.training)
    except ValueError as exc:
        raise ModelError(f"{mpath}: training: {exc}; {_RETRAIN}") from exc
    return manifest
