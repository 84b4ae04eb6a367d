"""Crafted model files: each gives a ModelError naming the problem, and `detect` exits 2.

The audit's cases: a 1-D array (was IndexError), a header claiming 36 TiB (ArrayMemoryError),
``trees: -1`` (cv2.error), a nested manifest (RecursionError), 1.6 MB of compressed zeros
(1.7 GB allocated), a manifest without ``files`` (checksums skipped). Every file here is small:
the sizes are claimed, never written.
"""

from __future__ import annotations

import io
import json
import shutil
import subprocess
import sys
import tracemalloc
import zipfile
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest
from wheelchair_perception.service import cli2d as cli
from wheelchair_perception.service.vision2d.errors import ModelError
from wheelchair_perception.service.vision2d.manifest import (
    BOF_FILE,
    DETECTOR_FILE,
    MANIFEST,
    MAX_MANIFEST_BYTES,
)
from wheelchair_perception.service.vision2d.model import Recognizer
from wheelchair_perception.service.vision2d.npzfiles import _sha256
from wheelchair_perception.service.vision2d.store import load_model, save_model

from tests.helpers import REPO


@pytest.fixture(scope="module")
def pristine(model: Recognizer, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return save_model(model, tmp_path_factory.mktemp("pristine") / "model")


@pytest.fixture
def saved(pristine: Path, tmp_path: Path) -> Path:
    out = tmp_path / "model"
    shutil.copytree(pristine, out)
    return out


@pytest.fixture(scope="module")
def image(tmp_path_factory: pytest.TempPathFactory, photos: dict[str, np.ndarray]) -> Path:
    path = tmp_path_factory.mktemp("img") / "coins.png"
    cv2.imwrite(str(path), photos["coins"])
    return path


def _manifest(path: Path) -> dict[str, object]:
    doc: dict[str, object] = json.loads((path / MANIFEST).read_text())
    return doc


def _write_manifest(path: Path, doc: dict[str, object]) -> None:
    (path / MANIFEST).write_text(json.dumps(doc))


def _arrays(path: Path, name: str) -> dict[str, np.ndarray]:
    with np.load(path / name) as z:
        return {k: z[k] for k in z.files}


def _rehash(path: Path, name: str) -> None:
    """Make the manifest's checksum agree with a rewritten file (an attacker can, too)."""
    doc = _manifest(path)
    files = dict(doc["files"])  # type: ignore[call-overload]
    files[name] = _sha256(path / name)
    doc["files"] = files
    _write_manifest(path, doc)


def _write_npz(path: Path, name: str, arrays: dict[str, np.ndarray]) -> None:
    np.savez_compressed(path / name, **arrays)  # type: ignore[arg-type]
    _rehash(path, name)


def _write_members(path: Path, name: str, members: dict[str, bytes]) -> None:
    """A .npz written member by member (to put in a header whatever it should claim)."""
    with zipfile.ZipFile(path / name, "w", zipfile.ZIP_DEFLATED) as zf:
        for key, data in members.items():
            zf.writestr(f"{key}.npy", data)
    _rehash(path, name)


def _npy(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array(buf, arr, allow_pickle=False)
    return buf.getvalue()


def _npy_header(shape: tuple[int, ...], descr: str) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        buf, {"descr": descr, "fortran_order": False, "shape": shape}
    )
    return buf.getvalue()


# ---------------------------------------------------------------------------- the crafted cases
def one_d_descriptors(path: Path) -> None:
    arrays = _arrays(path, DETECTOR_FILE)
    arrays["c0_descriptors"] = arrays["c0_descriptors"].ravel()
    _write_npz(path, DETECTOR_FILE, arrays)


def header_claims_36_tib(path: Path) -> None:
    members = {k: _npy(v) for k, v in _arrays(path, BOF_FILE).items()}
    members["vocabulary"] = _npy_header((3 << 40, 3), "<f4")  # 36 TiB claimed, no data
    _write_members(path, BOF_FILE, members)


def header_claims_more_than_it_holds(path: Path) -> None:
    arrays = _arrays(path, BOF_FILE)
    members = {k: _npy(v) for k, v in arrays.items()}
    words, dim = arrays["vocabulary"].shape
    members["vocabulary"] = _npy_header((words * 50, dim), "<f4") + arrays["vocabulary"].tobytes()
    _write_members(path, BOF_FILE, members)


def zip_bomb(path: Path) -> None:
    arrays = _arrays(path, BOF_FILE)
    arrays["coef"] = np.zeros((arrays["coef"].shape[0], 3_000_000))  # 72 MB → ~70 KB on disk
    _write_npz(path, BOF_FILE, arrays)


def trees_minus_one(path: Path) -> None:
    doc = _manifest(path)
    doc["detector"]["trees"] = -1  # type: ignore[index]
    _write_manifest(path, doc)


def nested_manifest(path: Path) -> None:
    text = json.dumps(_manifest(path))
    depth = 100_000
    nested = text[:-1] + ', "training": {"x": ' + "[" * depth + "]" * depth + "}}"
    (path / MANIFEST).write_text(nested)


def manifest_without_files(path: Path) -> None:
    doc = _manifest(path)
    del doc["files"]
    _write_manifest(path, doc)
    data = bytearray((path / BOF_FILE).read_bytes())
    data[len(data) // 2] ^= 0xFF  # would go unnoticed without the checksums
    (path / BOF_FILE).write_bytes(bytes(data))


def files_lacking_one(path: Path) -> None:
    doc = _manifest(path)
    doc["files"] = {BOF_FILE: doc["files"][BOF_FILE]}  # type: ignore[index]
    _write_manifest(path, doc)


def string_for_a_number(path: Path) -> None:
    doc = _manifest(path)
    doc["detector"]["min_inliers"] = "12"  # type: ignore[index]
    _write_manifest(path, doc)


def nan_in_manifest(path: Path) -> None:
    text = json.dumps(_manifest(path))
    (path / MANIFEST).write_text(text.replace('"ratio": 0.8', '"ratio": NaN'))


def unknown_manifest_key(path: Path) -> None:
    doc = _manifest(path)
    doc["bof"]["pickle"] = True  # type: ignore[index]
    _write_manifest(path, doc)


def enrolled_size_not_sizes(path: Path) -> None:
    doc = _manifest(path)
    doc["training"] = {"enrolled": {"coins": {"views": 3, "size_lwh_m": [0.4, 1e9, -1]}}}
    _write_manifest(path, doc)


def huge_manifest(path: Path) -> None:
    doc = _manifest(path)
    doc["training"] = {"pad": "x" * (MAX_MANIFEST_BYTES + 1)}
    _write_manifest(path, doc)


def nan_in_vocabulary(path: Path) -> None:
    arrays = _arrays(path, BOF_FILE)
    arrays["vocabulary"][0, 0] = np.nan
    _write_npz(path, BOF_FILE, arrays)


def view_index_out_of_range(path: Path) -> None:
    arrays = _arrays(path, DETECTOR_FILE)
    arrays["c1_view_of"][0] = 10_000
    _write_npz(path, DETECTOR_FILE, arrays)


def view_groups_with_a_gap(path: Path) -> None:
    arrays = _arrays(path, DETECTOR_FILE)
    arrays["c0_view_group"][:] = 5
    _write_npz(path, DETECTOR_FILE, arrays)


def wrong_dtype(path: Path) -> None:
    arrays = _arrays(path, DETECTOR_FILE)
    arrays["c0_keypoints"] = arrays["c0_keypoints"].astype(np.float64)
    _write_npz(path, DETECTOR_FILE, arrays)


def extra_array(path: Path) -> None:
    arrays = _arrays(path, BOF_FILE)
    arrays["payload"] = np.zeros(3)
    _write_npz(path, BOF_FILE, arrays)


def too_few_descriptors(path: Path) -> None:
    arrays = _arrays(path, DETECTOR_FILE)
    for key in ("c0_descriptors", "c0_keypoints", "c0_view_of"):
        arrays[key] = arrays[key][:3]
    _write_npz(path, DETECTOR_FILE, arrays)


CASES: dict[str, tuple[Callable[[Path], None], str]] = {
    "1-D array": (one_d_descriptors, "c0_descriptors is |u1 with 1 dimensions, expected"),
    "header claims 36 TiB": (header_claims_36_tib, "vocabulary claims"),
    "header claims more than it holds": (header_claims_more_than_it_holds, "but holds"),
    "compressed zeros": (zip_bomb, "expands"),
    "trees -1": (trees_minus_one, "detector.trees"),
    "nested manifest": (nested_manifest, "nests 100002 levels"),
    "manifest without files": (manifest_without_files, "no 'files' checksums"),
    "files lacking one": (files_lacking_one, "lacks the checksum"),
    "string for a number": (string_for_a_number, "detector.min_inliers"),
    "NaN in the manifest": (nan_in_manifest, "not valid JSON (NaN"),
    "unknown manifest key": (unknown_manifest_key, "bof.pickle"),
    "huge manifest": (huge_manifest, "larger than"),
    "enrolled size not sizes": (enrolled_size_not_sizes, "'coins': size_lwh_m must be 3 sizes"),
    "NaN in the vocabulary": (nan_in_vocabulary, "vocabulary holds NaN"),
    "view index out of range": (view_index_out_of_range, "view index out of range"),
    "view groups with a gap": (view_groups_with_a_gap, "view groups"),
    "wrong dtype": (wrong_dtype, "c0_keypoints is <f8"),
    "extra array": (extra_array, "extra ['payload.npy']"),
    "too few descriptors": (too_few_descriptors, "fewer than min_inliers"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_crafted_model_gives_the_model_error(saved: Path, case: str) -> None:
    craft, needle = CASES[case]
    craft(saved)
    tracemalloc.start()
    try:
        with pytest.raises(ModelError) as err:
            load_model(saved)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert needle in str(err.value)
    assert "\n" not in str(err.value)
    # Refused before the claimed sizes are allocated (the whole real model is ~4 MB).
    assert peak < 32 << 20, f"{case}: {peak / 2**20:.0f} MiB allocated"


@pytest.mark.parametrize("case", list(CASES))
def test_detect_with_a_crafted_model_exits_2_with_one_line(
    saved: Path, image: Path, case: str, capsys: pytest.CaptureFixture[str]
) -> None:
    CASES[case][0](saved)
    assert cli.detect_main(["--model", str(saved), str(image)]) == 2
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("perception detect: error: "), err
    assert str(saved) in lines[0]


def test_the_pristine_copy_still_loads(saved: Path) -> None:
    assert load_model(saved).classes == ["astronaut", "coffee", "coins"]


def test_detect_process_exits_2_without_a_traceback(saved: Path, image: Path) -> None:
    header_claims_36_tib(saved)
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "wheelchair_perception.cli",
            "detect",
            "--model",
            str(saved),
            str(image),
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "vocabulary claims" in lines[0], r.stderr
