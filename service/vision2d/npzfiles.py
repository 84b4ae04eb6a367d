"""Untrusted model arrays (.npz): checksum, sizes and headers checked before anything loads.

Nothing is allocated before the sizes are known, no array is ever unpickled, and every array's
dtype, shape and values are checked against the manifest before the model is built from them.
"""

from __future__ import annotations

import hashlib
import math
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from .errors import ModelError
from .features import DESCRIPTOR_SHAPES
from .manifest import (
    _RETRAIN,
    MAX_ARRAY_BYTES,
    MAX_COMPRESSION_RATIO,
    MAX_LABEL_CHARS,
    MAX_MODEL_BYTES,
    RATIO_FREE_BYTES,
    Manifest,
)


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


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
            _check_directory(where, infos, specs, budget, size_on_disk)
            for info in infos:
                _check_member(where, zf, info, specs)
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


def _check_directory(
    where: str,
    infos: list[zipfile.ZipInfo],
    specs: dict[str, _ArraySpec],
    budget: int,
    size_on_disk: int,
) -> None:
    """The zip directory: exactly the expected arrays, within ``budget`` and the ratio."""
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


def _check_member(
    where: str, zf: zipfile.ZipFile, info: zipfile.ZipInfo, specs: dict[str, _ArraySpec]
) -> None:
    """One member's .npy header (its data unread) against its spec, the limit and its size."""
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
            f"{where}: {key} holds Python objects (refused, loading never unpickles); {_RETRAIN}"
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
