"""Datasets: Caltech-style folders (and their errors) and the deterministic photo benchmark."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from wheelchair_perception.service.vision2d.datasets import (
    BACKGROUND_SOURCES,
    BENCHMARK_OBJECTS,
    benchmark_scenes,
    dataset_sha256,
    load_caltech,
    negative_scenes,
    read_image,
    write_scenes,
)
from wheelchair_perception.service.vision2d.errors import DatasetError, ImageError


def _image(path: Path, seed: int = 0) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    img = np.random.default_rng(seed).integers(0, 256, (40, 60, 3), dtype=np.uint8)
    cv2.imwrite(str(path), img)


def test_load_caltech_with_corner_files(tmp_path: Path) -> None:
    _image(tmp_path / "b" / "x.png")
    _image(tmp_path / "a" / "y.jpg", 1)
    (tmp_path / "a" / "y.json").write_text(
        json.dumps({"corners_px": [[0, 0], [5, 0], [5, 5], [0, 5]]})
    )
    (tmp_path / "a" / "notes.txt").write_text("ignored")
    samples = load_caltech(tmp_path)
    assert [(s.label, s.path.name) for s in samples] == [("a", "y.jpg"), ("b", "x.png")]
    assert samples[0].corners_px is not None and samples[0].corners_px.shape == (4, 2)
    assert samples[1].corners_px is None and samples[1].image is not None
    h1 = dataset_sha256([s.path for s in samples], tmp_path)
    (tmp_path / "a" / "y.json").write_text(
        json.dumps({"corners_px": [[1, 0], [5, 0], [5, 5], [0, 5]]})
    )
    assert dataset_sha256([s.path for s in samples], tmp_path) != h1


def test_dataset_errors_name_the_problem(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="does not exist"):
        load_caltech(tmp_path / "missing")
    with pytest.raises(DatasetError, match="empty dataset"):
        load_caltech(tmp_path)
    (tmp_path / "cls").mkdir()
    with pytest.raises(DatasetError, match="empty class 'cls'"):
        load_caltech(tmp_path)
    (tmp_path / "cls" / "bad.png").write_bytes(b"not a png at all")
    with pytest.raises(ImageError, match=r"bad\.png"):
        load_caltech(tmp_path)
    (tmp_path / "cls" / "bad.png").unlink()
    _image(tmp_path / "cls" / "ok.png")
    (tmp_path / "cls" / "ok.json").write_text('{"corners_px": [[0, 0]]}')
    with pytest.raises(DatasetError, match=r"ok\.json"):
        load_caltech(tmp_path)
    with pytest.raises(ImageError, match=r"nothing\.png"):
        read_image(tmp_path / "nothing.png")


def test_benchmark_is_deterministic_and_never_uses_objects_as_background(
    photos: dict[str, np.ndarray], tmp_path: Path
) -> None:
    assert len(BENCHMARK_OBJECTS) == 10 == len(set(BENCHMARK_OBJECTS))
    assert not set(BENCHMARK_OBJECTS) & set(BACKGROUND_SOURCES)
    assert "cat" not in BACKGROUND_SOURCES  # skimage's cat is chelsea
    a = list(benchmark_scenes(4, 1, objects=photos, labels=["coins", "hubble_deep_field"]))
    b = list(benchmark_scenes(4, 1, objects=photos, labels=["coins", "hubble_deep_field"]))
    assert [s.label for s in a] == ["coins", "hubble_deep_field"]
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x.image, y.image)
        assert x.corners_px is not None and y.corners_px is not None
        np.testing.assert_array_equal(x.corners_px, y.corners_px)
        assert x.image.shape == (480, 640, 3)
        assert abs(x.pitch_deg) <= 45 and abs(x.yaw_deg) <= 45
    c = next(benchmark_scenes(5, 1, objects=photos, labels=["coins"]))
    assert not np.array_equal(c.image, a[0].image)
    negs = list(negative_scenes(1, 2))
    assert all(n.label is None and n.corners_px is None for n in negs)
    assert write_scenes(a + negs, tmp_path) == 2
    assert len(load_caltech(tmp_path)) == 2
