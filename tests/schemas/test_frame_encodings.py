"""Compressed frames (rvl / png depth, jpeg colour): round trips, caps, corrupt payloads."""

from __future__ import annotations

import struct
from pathlib import Path
from typing import Any

import cv2
import msgpack
import numpy as np
import pytest
from wheelchair_perception.schemas import framecodec
from wheelchair_perception.schemas.frames import CameraIntrinsics, RgbdFrame
from wheelchair_perception.schemas.wire import WireError, decode, encode

from tests.service.vision2d.crafted import jpeg_header

REAL = Path(__file__).parents[1] / "data" / "real"


def _frame(depth: np.ndarray, color: np.ndarray | None = None) -> RgbdFrame:
    h, w = depth.shape
    if color is None:
        color = np.random.default_rng(1).integers(0, 255, (h, w, 3), dtype=np.uint8)
    return RgbdFrame.from_arrays(
        color, depth, CameraIntrinsics.kinect_v1(w, h), seq=4, stamp_ns=1_000
    )


def _depths() -> list[np.ndarray]:
    rng = np.random.default_rng(9)
    walk = np.clip(1500 + np.cumsum(rng.integers(-40, 41, 48 * 64)), 1, 65535)
    holes = walk.copy()
    holes[rng.random(walk.size) < 0.3] = 0
    edge = np.zeros((48, 64), np.uint16)
    edge[:, 32:] = 65535
    edge[0, 0] = 1
    return [
        np.zeros((48, 64), np.uint16),  # no reading at all
        np.full((48, 64), 65535, np.uint16),  # no zero at all, the largest value
        walk.astype(np.uint16).reshape(48, 64),
        holes.astype(np.uint16).reshape(48, 64),
        edge,  # zeros first, a jump of 65534, non-zero last
        np.array([[0]], np.uint16),
        np.array([[7]], np.uint16),
        rng.integers(0, 65536, (17, 13)).astype(np.uint16),  # noise: long codes everywhere
    ]


def _real(name: str) -> tuple[np.ndarray, np.ndarray]:
    folder = REAL / name
    depth = cv2.imread(str(folder / "depth.png"), cv2.IMREAD_UNCHANGED)
    color = cv2.imread(str(folder / "color.png"), cv2.IMREAD_COLOR)
    return depth, color


@pytest.mark.parametrize("encoding", ["rvl", "png"])
def test_depth_codecs_are_lossless(encoding: str) -> None:
    names = sorted(p.name for p in REAL.iterdir() if p.is_dir())
    depths = _depths() + [_real(n)[0] for n in names]
    for depth in depths:
        frame = _frame(depth).encoded(encoding)  # type: ignore[arg-type]
        assert frame.depth_encoding == encoding and frame.compressed
        back = decode(encode(frame), RgbdFrame)
        assert back.depth_encoding == encoding
        got = back.depth_array()
        assert got.dtype == np.uint16 and got.shape == depth.shape
        np.testing.assert_array_equal(got, depth)
        assert not got.flags.writeable
        assert back.depth_array() is got  # decoded once, cached
        assert back == decode(encode(frame), RgbdFrame)  # the cache is not part of equality


def test_rvl_is_smaller_than_raw_on_real_frames() -> None:
    for name in ("objects_on_floor", "people_corridor"):
        depth, _ = _real(name)
        assert len(framecodec.rvl_encode(depth)) < depth.nbytes / 3


def test_jpeg_colour_round_trip_and_quality() -> None:
    depth, color = _real("objects_on_floor")
    sizes = []
    for quality in (50, 80, 95):
        frame = _frame(depth, color).encoded("rvl", "jpeg", jpeg_quality=quality)
        back = decode(encode(frame), RgbdFrame)
        assert back.color_encoding == "jpeg"
        got = back.color_array()
        assert got.shape == color.shape and got.dtype == np.uint8
        mse = float(np.mean((got.astype(np.float64) - color) ** 2))
        assert 10 * np.log10(255.0**2 / mse) > 30.0  # a real photo at quality ≥ 50
        sizes.append(len(back.color))
    assert sizes == sorted(sizes) and sizes[-1] < color.nbytes / 4


def test_decoded_and_encoded_convert_back_to_raw() -> None:
    depth, color = _real("laptop_and_box")
    raw = _frame(depth, color)
    assert raw.encoded() is raw and raw.decoded() is raw and not raw.compressed
    lan = raw.encoded("rvl", "jpeg")
    plain = lan.decoded()
    assert (plain.depth_encoding, plain.color_encoding) == ("raw", "bgr8")
    assert plain.depth == raw.depth and len(plain.color) == color.nbytes
    np.testing.assert_array_equal(plain.color_array(), lan.color_array())


def test_raw_payloads_are_unchanged_and_version_1_decodes() -> None:
    frame = _frame(_depths()[3])
    raw = msgpack.unpackb(encode(frame))
    assert "depth_encoding" not in raw  # a raw frame's payload is what it was
    raw["version"] = 1
    back = decode(msgpack.packb(raw, use_bin_type=True), RgbdFrame)
    assert back.depth_encoding == "raw" and back.depth == frame.depth


def _payload(frame: RgbdFrame, **changes: Any) -> bytes:
    raw = msgpack.unpackb(encode(frame))
    raw.update(changes)
    return msgpack.packb(raw, use_bin_type=True)


def test_headers_claiming_another_size_are_refused_before_decoding(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    def no_decode(*_a: Any, **_k: Any) -> None:
        raise AssertionError("imdecode called on a crafted image")

    monkeypatch.setattr(cv2, "imdecode", no_decode)
    frame = _frame(_depths()[2])
    huge_jpeg = jpeg_header(20000, 20000) + b"\0" * 64
    with pytest.raises(WireError, match=r"color: JPEG header: 20000x20000 pixels") as exc:
        decode(_payload(frame, color=huge_jpeg, color_encoding="jpeg"), RgbdFrame)
    assert exc.value.field == "color"
    with pytest.raises(WireError, match=r"color: JPEG header says 32x24, expected 64x48"):
        decode(_payload(frame, color=jpeg_header(32, 24), color_encoding="jpeg"), RgbdFrame)
    png = framecodec.png_encode(np.zeros((24, 32), np.uint16))
    with pytest.raises(WireError, match=r"depth: PNG header says 32x24, expected 64x48"):
        decode(_payload(frame, depth=png, depth_encoding="png"), RgbdFrame)
    with pytest.raises(WireError, match=r"depth: not a PNG"):
        decode(_payload(frame, depth=b"GIF89a" + b"\0" * 40, depth_encoding="png"), RgbdFrame)
    with pytest.raises(WireError, match=r"depth_encoding"):
        decode(_payload(frame, depth_encoding="lz4"), RgbdFrame)


def test_corrupt_compressed_images_are_wire_errors_naming_the_field() -> None:
    depth, color = _real("objects_on_floor")
    lan = _frame(depth, color).encoded("rvl", "jpeg")
    cases = [
        ("depth", "rvl", lan.depth[:-40]),
        ("depth", "rvl", lan.depth[:8] + bytes(len(lan.depth) - 8)),
        ("depth", "rvl", struct.pack("<II", 10**9, 10**9) + lan.depth[8:]),
        ("depth", "png", framecodec.png_encode(depth)[:-100]),
        ("color", "jpeg", lan.color[:400]),
    ]
    for field, encoding, data in cases:
        frame = decode(_payload(lan, **{field: data, f"{field}_encoding": encoding}), RgbdFrame)
        read = frame.depth_array if field == "depth" else frame.color_array
        with pytest.raises(WireError) as exc:
            read()
        assert exc.value.field == field and exc.value.schema == "RgbdFrame"


def test_fuzzed_rvl_payloads_decode_or_fail_cleanly() -> None:
    rng = np.random.default_rng(21)
    depth = _depths()[3]
    good = framecodec.rvl_encode(depth)
    for trial in range(400):
        bad = bytearray(good)
        if trial % 4 == 0:
            bad = bad[: int(rng.integers(0, len(bad)))]
        else:
            for _ in range(int(rng.integers(1, 4))):
                bad[int(rng.integers(0, len(bad)))] = int(rng.integers(0, 256))
        try:
            out = framecodec.rvl_decode(bytes(bad), depth.shape)
        except framecodec.CodecError:
            continue
        assert out.shape == depth.shape and out.dtype == np.uint16
