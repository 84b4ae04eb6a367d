"""The vectorized 16z / 16zT decoder is bit-exact with the former per-byte decoder.

Frames are encoded the way OpenNI2's recorder does (``oni16z_reference.encode_16z``, which
``test_oni.py`` checks against the recorder's own bytes): the real Kinect frames of
tests/data/real and random frames built to hit every code (small differences, one-byte and
two-byte long codes, runs, padding). Corrupt and random streams must fail the same way.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from wheelchair_perception.drivers import oni16z
from wheelchair_perception.drivers.oni16z import OniError, decode_16z

from tests.drivers.oni16z_reference import decode_16z_loop, encode_16z

REAL = Path(__file__).parents[1] / "data" / "real"


def _both(data: bytes, n: int, with_table: bool) -> tuple[object, object]:
    """Each decoder's result: the array, or the error message."""
    out: list[object] = []
    for fn in (decode_16z_loop, decode_16z):
        try:
            out.append(fn(data, n, with_table=with_table, where="f"))
        except OniError as exc:
            out.append(str(exc))
    return out[0], out[1]


def _same(data: bytes, n: int, with_table: bool) -> object:
    old, new = _both(data, n, with_table)
    if isinstance(old, str) or isinstance(new, str):
        assert old == new
    else:
        assert isinstance(new, np.ndarray) and new.dtype == np.uint16
        np.testing.assert_array_equal(new, old)
    return old


def _random_frame(rng: np.random.Generator, h: int, w: int, top: int = 0x7FFF) -> np.ndarray:
    """Depth with smooth runs, noise, holes and jumps: every kind of 16z code."""
    steps = rng.choice(
        [0, 0, 0, 1, -1, 3, -6, 6, 7, -7, 40, -63, 64, -64, 2000], size=h * w
    ).astype(np.int64)
    d = np.clip(800 + np.cumsum(steps), 0, top)
    holes = rng.random(h * w) < 0.05
    d[holes] = 0
    jumps = rng.random(h * w) < 0.01
    d[jumps] = rng.integers(0, top + 1, size=int(jumps.sum()))
    return d.astype(np.uint16).reshape(h, w)


@pytest.mark.parametrize("folder", sorted(p.name for p in REAL.iterdir() if p.is_dir()))
@pytest.mark.parametrize("with_table", [False, True], ids=["16z", "16zT"])
def test_real_frames_decode_bit_exact(folder: str, with_table: bool) -> None:
    depth = cv2.imread(str(REAL / folder / "depth.png"), cv2.IMREAD_UNCHANGED)
    data = encode_16z(depth, with_table=with_table)
    old = _same(data, depth.size, with_table)
    np.testing.assert_array_equal(np.asarray(old).reshape(depth.shape), depth)


@pytest.mark.parametrize("with_table", [False, True], ids=["16z", "16zT"])
def test_random_frames_decode_bit_exact(with_table: bool) -> None:
    rng = np.random.default_rng(16)
    shapes = [(1, 1), (1, 2), (2, 1), (3, 5), (31, 17), (120, 160)]
    for h, w in shapes * 3:
        depth = _random_frame(rng, h, w)
        data = encode_16z(depth, with_table=with_table)
        np.testing.assert_array_equal(decode_16z(data, h * w, with_table=with_table), depth.ravel())
        _same(data, h * w, with_table)


def test_constant_frames_are_runs() -> None:
    for value, n in [(0, 1), (0, 2), (1234, 61), (1234, 4096), (0x7FFF, 307200)]:
        depth = np.full(n, value, dtype=np.uint16)
        data = encode_16z(depth, with_table=False)
        assert len(data) < 2 + n // 20 + 2  # runs of 30 pixels a byte
        np.testing.assert_array_equal(decode_16z(data, n, with_table=False), depth)
        _same(data, n, False)


def test_chunk_edges_inside_codes(monkeypatch: pytest.MonkeyPatch) -> None:
    """Chunks of a few bytes split long codes and runs: the carried value must hold."""
    rng = np.random.default_rng(7)
    depth = _random_frame(rng, 40, 50)
    data = encode_16z(depth, with_table=False)
    for chunk in (1, 2, 3, 7, 64):
        monkeypatch.setattr(oni16z, "CHUNK_BYTES", chunk)
        np.testing.assert_array_equal(decode_16z(data, depth.size, with_table=False), depth.ravel())


def test_long_escape_chains_settle_in_order(monkeypatch: pytest.MonkeyPatch) -> None:
    """Chains longer than MAX_ROUNDS (crafted streams) finish in the ordered loop, exactly."""
    chain = bytes([0x01, 0x00]) + b"\xff" * 402  # 0xFF leads, each with a short code 0xFF
    n = _both(chain, 10_000, False)[0]
    assert isinstance(n, str) and "decodes to" in n
    pixels = int(n.split("decodes to ")[1].split()[0])
    _same(chain, pixels, False)
    rng = np.random.default_rng(3)
    data = encode_16z(_random_frame(rng, 60, 80), with_table=False)
    monkeypatch.setattr(oni16z, "MAX_ROUNDS", 0)  # everything through the ordered loop
    _same(data, 60 * 80, False)
    _same(chain, pixels, False)


def test_random_and_corrupt_streams_fail_alike() -> None:
    """Random token soup and damaged frames: same pixels or the same error, never a crash."""
    rng = np.random.default_rng(5)
    alphabet = np.array([0x66, 0x5F, 0x0F, 0xFF, 0xE3, 0xE0, 0x7D, 0x8F, 0xC1, 0x00, 0x12, 0xDF])
    for trial in range(300):
        size = int(rng.integers(0, 60))
        if trial % 2:
            body = rng.choice(alphabet, size=size).astype(np.uint8).tobytes()
        else:
            body = rng.integers(0, 256, size=size, dtype=np.uint8).tobytes()
        data = b"\x10\x00" + body
        first = _same(data, 100_000, False)  # too many asked for: the count is in the message
        if isinstance(first, str) and "decodes to " in first and "more than" not in first:
            pixels = int(first.split("decodes to ")[1].split()[0])
            _same(data, pixels, False)
            _same(data, max(pixels - 1, 1), False)
    good = encode_16z(_random_frame(rng, 30, 40), with_table=True)
    for trial in range(100):
        bad = bytearray(good)
        at = int(rng.integers(0, len(bad)))
        if trial % 3 == 0:
            bad = bad[:at]
        else:
            bad[at] = int(rng.integers(0, 256))
        _same(bytes(bad), 30 * 40, True)
    for short in (b"", b"\x01", b"\x05\x00\x01\x00"):
        _same(short, 4, True)
        _same(short[:1], 4, False)


def test_openni2s_encoder_flushes_its_last_nibble_before_its_last_run() -> None:
    """A quirk of OpenNI2's encoder (XnStreamCompressDepth16Z ends with the pending nibble, then
    the pending run of zero pairs), kept by the port: a frame ending in zero pairs and one more
    difference comes back changed. Both decoders read the stream the same way."""
    depth = np.array([100, 100, 100, 103], dtype=np.uint16)
    data = encode_16z(depth, with_table=False)
    assert data[2:] == bytes([0x30 + 0x0D, 0xE1])  # nibble 6 - 3 (value + 3), then the run
    old = _same(data, 4, False)
    np.testing.assert_array_equal(np.asarray(old), [100, 103, 103, 103])
