"""Model files: round trip, corruption, truncation, versions, and never unpickling."""

from __future__ import annotations

import json
import os
import stat
import zipfile
from pathlib import Path

import numpy as np
import pytest
from wheelchair_perception.service.vision2d.bof import BagOfFeatures
from wheelchair_perception.service.vision2d.datasets import render_scene
from wheelchair_perception.service.vision2d.errors import ModelError
from wheelchair_perception.service.vision2d.features import FeatureConfig
from wheelchair_perception.service.vision2d.manifest import (
    BOF_FILE,
    DETECTOR_FILE,
    FORMAT_VERSION,
    MANIFEST,
)
from wheelchair_perception.service.vision2d.model import Recognizer, TrainingImage, train_recognizer
from wheelchair_perception.service.vision2d.npzfiles import _sha256
from wheelchair_perception.service.vision2d.store import load_model, save_model


@pytest.fixture
def saved(model: Recognizer, tmp_path: Path) -> Path:
    return save_model(model, tmp_path / "model")


def _rewrite_manifest(path: Path, **changes: object) -> None:
    doc = json.loads((path / MANIFEST).read_text())
    doc.update(changes)
    (path / MANIFEST).write_text(json.dumps(doc))


def test_round_trip_gives_identical_detections(
    model: Recognizer, saved: Path, photos: dict[str, np.ndarray]
) -> None:
    loaded = load_model(saved)
    assert loaded.classes == model.classes
    assert loaded.feature_config == model.feature_config
    rng = np.random.default_rng(31)
    for label in ("coffee", "coins"):
        scene = render_scene(photos[label], label, rng, occlusion_prob=0.0)
        a, b = model.detect(scene.image), loaded.detect(scene.image)
        assert [d.label for d in a] == [d.label for d in b] == [label]
        for x, y in zip(a, b, strict=True):
            np.testing.assert_array_equal(x.corners_px, y.corners_px)
            assert x.inliers == y.inliers and x.score == y.score
    manifest = json.loads((saved / MANIFEST).read_text())
    assert manifest["format_version"] == FORMAT_VERSION
    assert manifest["descriptor"] == model.feature_config.descriptor
    assert manifest["classes"] == model.classes
    assert {"numpy", "opencv", "scikit-learn"} <= set(manifest["libraries"])
    assert manifest["detector"]["min_inliers"] == 12
    assert manifest["descriptor_storage"] == "uint8/255"  # RootSIFT on its 1/255 grid


def test_sift_model_stored_as_bytes_round_trips(
    photos: dict[str, np.ndarray], tmp_path: Path
) -> None:
    cfg = FeatureConfig(descriptor="sift", max_features=400)
    items = [TrainingImage(photos[lb], lb) for lb in ("astronaut", "coins")]
    rec, _ = train_recognizer(items, feature_config=cfg, bof=BagOfFeatures(40), augment=False)
    out = save_model(rec, tmp_path / "sift")
    assert json.loads((out / MANIFEST).read_text())["descriptor_storage"] == "uint8"
    loaded = load_model(out)
    scene = render_scene(
        photos["coins"],
        "coins",
        np.random.default_rng(4),
        pitch_deg=10,
        yaw_deg=-10,
        occlusion_prob=0.0,
    )
    a, b = rec.detect(scene.image), loaded.detect(scene.image)
    assert [d.label for d in a] == [d.label for d in b] == ["coins"]
    np.testing.assert_array_equal(a[0].corners_px, b[0].corners_px)


def test_save_replaces_atomically(model: Recognizer, saved: Path) -> None:
    save_model(model, saved)
    assert sorted(p.name for p in saved.iterdir()) == sorted([MANIFEST, BOF_FILE, DETECTOR_FILE])
    assert [p.name for p in saved.parent.iterdir()] == ["model"]  # no temporary leftovers


@pytest.mark.parametrize("umask", [0o022, 0o027])
def test_a_saved_model_folder_follows_the_umask(
    model: Recognizer, tmp_path: Path, umask: int
) -> None:
    """Readable by whom the umask allows, like any folder (the temporary folder it is made in
    is 0700): a model copied or renamed into the service's folder stays readable to it."""
    old = os.umask(umask)
    try:
        out = save_model(model, tmp_path / "m")
    finally:
        os.umask(old)
    assert stat.S_IMODE(out.stat().st_mode) == 0o777 & ~umask
    for f in out.iterdir():
        assert stat.S_IMODE(f.stat().st_mode) == 0o666 & ~umask


def test_missing_model_or_file(saved: Path, tmp_path: Path) -> None:
    with pytest.raises(ModelError, match="does not exist"):
        load_model(tmp_path / "nope")
    (saved / DETECTOR_FILE).unlink()
    with pytest.raises(ModelError, match=DETECTOR_FILE):
        load_model(saved)
    (saved / MANIFEST).unlink()
    with pytest.raises(ModelError, match=MANIFEST):
        load_model(saved)


def test_corrupted_and_truncated_files(saved: Path) -> None:
    data = bytearray((saved / BOF_FILE).read_bytes())
    data[len(data) // 2] ^= 0xFF
    (saved / BOF_FILE).write_bytes(bytes(data))
    with pytest.raises(ModelError, match=f"{BOF_FILE}.*corrupted"):
        load_model(saved)
    # Truncated, with a manifest that agrees (so the archive reader itself must refuse it).
    (saved / BOF_FILE).write_bytes(bytes(data[: len(data) // 3]))
    files = json.loads((saved / MANIFEST).read_text())["files"]
    files[BOF_FILE] = _sha256(saved / BOF_FILE)
    _rewrite_manifest(saved, files=files)
    with pytest.raises(ModelError, match=f"{BOF_FILE}.*truncated"):
        load_model(saved)
    (saved / MANIFEST).write_text("{ not json")
    with pytest.raises(ModelError, match="not valid JSON"):
        load_model(saved)


def test_other_version_or_descriptor(saved: Path) -> None:
    _rewrite_manifest(saved, format_version=FORMAT_VERSION + 1)
    with pytest.raises(ModelError, match="version"):
        load_model(saved)
    doc = json.loads((saved / MANIFEST).read_text())
    doc["format_version"] = FORMAT_VERSION
    doc["descriptor"] = "orb"
    doc["feature_config"]["descriptor"] = "orb"
    (saved / MANIFEST).write_text(json.dumps(doc))
    with pytest.raises(ModelError, match="orb"):
        load_model(saved)


def test_object_arrays_are_refused_never_unpickled(saved: Path) -> None:
    with np.load(saved / BOF_FILE) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["classes"] = np.array([object(), "x"], dtype=object)
    np.savez(saved / BOF_FILE, allow_pickle=True, **arrays)
    with zipfile.ZipFile(saved / BOF_FILE) as zf:
        assert "classes.npy" in zf.namelist()
    files = json.loads((saved / MANIFEST).read_text())["files"]
    files[BOF_FILE] = _sha256(saved / BOF_FILE)
    _rewrite_manifest(saved, files=files)
    with pytest.raises(ModelError, match="refused"):
        load_model(saved)
