"""The pixel cap: image sizes read from the header and refused before anything decodes them.

A 48 KB PNG claiming 20000 × 20000 pixels took 2.35 GB and 8 s in cv2.imread; ``detect``,
``train``, ``locate`` and replay (tests/drivers/test_replay_unreadable.py) check it first with
:func:`schemas.images.check_image_pixels`.
"""

from __future__ import annotations

import io
import json
import tracemalloc
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest
from wheelchair_perception.schemas.images import (
    DEFAULT_MAX_IMAGE_PIXELS,
    MAX_PIXELS_ENV,
    ImageHeaderError,
    ImageTooLarge,
    check_image_pixels,
    max_image_pixels,
)
from wheelchair_perception.service import cli2d as cli
from wheelchair_perception.service.cli3d import locate_main
from wheelchair_perception.service.vision2d.datasets import read_image
from wheelchair_perception.service.vision2d.errors import ImageError
from wheelchair_perception.service.vision2d.model import Recognizer
from wheelchair_perception.service.vision2d.store import save_model

from tests.service.vision2d.crafted import huge_png, jpeg_header


@pytest.fixture(scope="module")
def huge(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = huge_png(tmp_path_factory.mktemp("huge") / "huge.png")
    assert path.stat().st_size < 100_000  # small on disk, 400 MP once decoded
    return path


@pytest.fixture
def no_decoding(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """Fail the test if OpenCV is asked to decode anything (the check must come first)."""

    def refuse(*_args: object, **_kwargs: object) -> None:
        raise AssertionError("an image was decoded before its size was checked")

    monkeypatch.setattr(cv2, "imread", refuse)
    monkeypatch.setattr(cv2, "imdecode", refuse)
    yield


def _one_error_line(err: str, prog: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith(f"{prog}:"), err
    assert "Traceback" not in err
    return lines[0]


def test_sizes_of_real_png_and_jpeg_files(tmp_path: Path) -> None:
    color = np.random.default_rng(0).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    depth = np.full((30, 40), 1234, np.uint16)
    cv2.imwrite(str(tmp_path / "c.png"), color)
    cv2.imwrite(str(tmp_path / "d.png"), depth)
    cv2.imwrite(str(tmp_path / "c.jpg"), color)
    progressive = cv2.imencode(".jpg", color, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])[1].tobytes()
    assert check_image_pixels(tmp_path / "c.png") == (64, 48)
    assert check_image_pixels(str(tmp_path / "d.png")) == (40, 30)
    assert check_image_pixels(tmp_path / "c.jpg") == (64, 48)
    assert check_image_pixels(progressive) == (64, 48)
    stream = io.BytesIO(b"xx" + (tmp_path / "c.png").read_bytes())
    stream.seek(2)
    assert check_image_pixels(stream) == (64, 48)
    assert stream.tell() == 2  # the position is restored for the reader that follows


def test_huge_png_is_refused_from_its_header(huge: Path) -> None:
    tracemalloc.start()
    try:
        with pytest.raises(ImageTooLarge, match=r"20000x20000 pixels \(400\.0 MP\)"):
            check_image_pixels(huge)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 1 << 20  # the header only, never the pixels
    assert check_image_pixels(huge, max_pixels=20000 * 20000) == (20000, 20000)


def test_jpeg_headers_and_garbage() -> None:
    assert check_image_pixels(jpeg_header(640, 480)) == (640, 480)
    with pytest.raises(ImageTooLarge, match="30000x30000"):
        check_image_pixels(jpeg_header(30000, 30000))
    with pytest.raises(ImageHeaderError, match="DNL"):
        check_image_pixels(jpeg_header(640, 0))
    with pytest.raises(ImageHeaderError, match="truncated"):
        check_image_pixels(jpeg_header(640, 480)[:-6])
    with pytest.raises(ImageHeaderError, match="not a PNG or JPEG"):
        check_image_pixels(b"GIF89a........")
    with pytest.raises(ImageHeaderError, match="truncated"):
        check_image_pixels(b"\x89PNG\r\n\x1a\n\0\0\0\x0dIHDR")
    with pytest.raises(ImageHeaderError, match="0x5"):
        check_image_pixels(b"\x89PNG\r\n\x1a\n\0\0\0\x0dIHDR" + bytes(4) + b"\0\0\0\x05")


def test_the_cap_is_configurable(monkeypatch: pytest.MonkeyPatch) -> None:
    assert max_image_pixels() == DEFAULT_MAX_IMAGE_PIXELS
    monkeypatch.setenv(MAX_PIXELS_ENV, "1000")
    with pytest.raises(ImageTooLarge, match=MAX_PIXELS_ENV):
        check_image_pixels(jpeg_header(64, 48))
    monkeypatch.setenv(MAX_PIXELS_ENV, "-3")
    with pytest.raises(ImageHeaderError, match=MAX_PIXELS_ENV):
        max_image_pixels()


def test_read_image_refuses_before_decoding(huge: Path, no_decoding: None) -> None:
    with pytest.raises(ImageError, match=r"huge\.png is too large: 20000x20000"):
        read_image(huge)


def test_detect_refuses_a_huge_image(
    model: Recognizer,
    huge: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    no_decoding: None,
) -> None:
    saved = save_model(model, tmp_path / "model")
    assert cli.detect_main(["--model", str(saved), str(huge)]) == 2
    line = _one_error_line(capsys.readouterr().err, "perception detect")
    assert "huge.png is too large: 20000x20000" in line


def test_train_refuses_a_huge_image(
    photos: dict[str, np.ndarray],
    huge: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    data = tmp_path / "data"
    (data / "coins").mkdir(parents=True)
    (data / "poster").mkdir()
    cv2.imwrite(str(data / "coins" / "photo.png"), photos["coins"])
    (data / "poster" / "huge.png").write_bytes(huge.read_bytes())
    assert cli.train_main([str(data), "--out", str(tmp_path / "model")]) == 2
    line = _one_error_line(capsys.readouterr().err, "perception train")
    assert "huge.png is too large" in line
    assert not (tmp_path / "model").exists()


def test_locate_refuses_a_huge_image(
    huge: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], no_decoding: None
) -> None:
    depth = tmp_path / "d.png"
    depth.write_bytes(cv2.imencode(".png", np.full((480, 640), 1000, np.uint16))[1].tobytes())
    k = tmp_path / "K.json"
    k.write_text(
        json.dumps(
            {"fx": 525.0, "fy": 525.0, "cx": 319.5, "cy": 239.5, "width": 640, "height": 480}
        )
    )
    base = ["--depth", str(depth), "--intrinsics", str(k), "--corners", "box:1,1,9,1,9,9,1,9"]
    assert locate_main(["--color", str(huge), *base]) == 2
    line = _one_error_line(capsys.readouterr().err, "perception locate")
    assert "huge.png: too large: 20000x20000" in line
    # A color image of another size is refused from its header too, before decoding.
    small = tmp_path / "small.png"
    small.write_bytes(jpeg_header(320, 240))
    assert locate_main(["--color", str(small), *base]) == 2
    assert "320x240 does not match the intrinsics 640x480" in capsys.readouterr().err
