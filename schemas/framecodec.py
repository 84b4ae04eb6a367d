"""Frame image codecs for LAN links: RVL and PNG for depth (lossless), JPEG for colour.

RVL (A. D. Wilson, "Fast lossless depth image compression", ISS 2017) codes a depth image as
alternating runs of zeros and of non-zero pixels; each non-zero pixel is its difference from the
previous non-zero pixel, zig-zag mapped to an unsigned number; every number (run lengths and
differences) is a variable-length code of 3-bit groups, low group first, each in a nibble whose
high bit says "more follows". Wilson's coder writes the run lengths in front of each run's
differences; here all run lengths come first, then all differences (same codes, same size), so
that both directions are whole-array numpy operations: no per-run loop.

Payload ``rvl``: u32 number of (zero run, non-zero run) pairs R, u32 number of nibbles N (both
little-endian), then the N nibbles, two a byte, high nibble first (a last odd nibble is followed
by 0). The nibbles decode to 2R run lengths, then one difference per non-zero pixel.

PNG (``cv2.imencode``, 16-bit grey) and JPEG (``cv2.imencode``, BGR) are OpenCV's. Every decoder
checks the size it is about to produce against the frame's shape before it allocates anything
(images: the header's size, :mod:`.images`), and the result after.

OpenCV is imported on first use: ``perception echo`` and the other light clients that import the
schemas never load it.
"""

from __future__ import annotations

import struct
from typing import Any

import numpy as np

from .images import ImageHeaderError, check_image_pixels

RVL_HEAD = struct.Struct("<II")
#: Default JPEG quality of colour frames on LAN links: the lowest at which 2D recognition (the
#: demo model, 20 room-tour frames) found every detection of the raw colour again, still under
#: 8 MB/s at 30 Hz with PNG depth (``perception bench frames``, docs/RESULTS.md).
DEFAULT_JPEG_QUALITY = 90
#: PNG compression level of depth frames (1: fastest; higher levels measured slower, barely
#: smaller: ``perception bench frames``).
DEFAULT_PNG_LEVEL = 1
# Nibbles a value of up to 32 bits can need: 3 bits each.
_MAX_NIBBLES = 11


class CodecError(ValueError):
    """A compressed image that does not decode to the frame's shape."""


def _cv2() -> Any:
    import cv2

    return cv2


def _nibbles_of(values: np.ndarray) -> np.ndarray:
    """RVL's variable-length code of each value: nibbles (3 data bits, bit 3 = more follows).

    Written level by level (every value's first nibble, then the second nibble of those that
    need one, …) into each value's slot: most values need one or two nibbles, so each level is a
    smaller scatter and no per-value expansion is built.
    """
    v = values.astype(np.uint32)
    count = np.ones(len(v), dtype=np.intp)
    level = np.arange(len(v))
    for k in range(1, _MAX_NIBBLES):
        level = level[v[level] >= np.uint32(1 << (3 * k))]
        if not len(level):
            break
        count[level] += 1
    first = np.cumsum(count) - count
    out = np.empty(int(count.sum()), dtype=np.uint8)
    more = (count > 1).astype(np.uint8) << 3
    out[first] = (v & 7).astype(np.uint8) | more
    idx = np.flatnonzero(count > 1)
    for j in range(1, _MAX_NIBBLES):
        if not len(idx):
            break
        c = count[idx]
        more = (c > j + 1).astype(np.uint8) << 3
        out[first[idx] + j] = ((v[idx] >> np.uint32(3 * j)) & 7).astype(np.uint8) | more
        idx = idx[c > j + 1]
    return out


def _values_of(nib: np.ndarray) -> np.ndarray:
    """Inverse of :func:`_nibbles_of`: every complete code's value, uint64.

    Raises:
        CodecError: the nibbles end inside a code, or a code is longer than 32 bits.
    """
    if not len(nib):
        return np.zeros(0, dtype=np.uint64)
    last = np.flatnonzero(nib < 8)
    if not len(last) or last[-1] != len(nib) - 1:
        raise CodecError("the stream ends inside a code")
    starts = np.empty(len(last), dtype=np.intp)
    starts[0] = 0
    starts[1:] = last[:-1] + 1
    lengths = last - starts + 1
    if int(lengths.max()) > _MAX_NIBBLES:
        raise CodecError("a code longer than 32 bits")
    data = nib & 7
    values = data[starts].astype(np.uint64)
    idx = np.flatnonzero(lengths > 1)
    for j in range(1, _MAX_NIBBLES):
        if not len(idx):
            break
        values[idx] |= data[starts[idx] + j].astype(np.uint64) << np.uint64(3 * j)
        idx = idx[lengths[idx] > j + 1]
    return values


def rvl_encode(depth: np.ndarray) -> bytes:
    """Encode a uint16 depth image (0 = no reading) as ``rvl`` (see the module docstring)."""
    flat = np.ascontiguousarray(depth, dtype=np.uint16).ravel()
    on = flat != 0
    edges = np.flatnonzero(np.diff(np.concatenate(([False], on, [False])).view(np.int8)))
    starts, ends = edges[0::2], edges[1::2]
    zeros = starts - np.concatenate(([0], ends[:-1])) if len(starts) else np.zeros(0, np.intp)
    runs = [np.stack((zeros, ends - starts), axis=1).ravel()]
    tail = len(flat) - (int(ends[-1]) if len(ends) else 0)
    if tail or not len(starts):
        runs.append(np.array([tail, 0]))
    lengths = np.concatenate(runs)
    nz = flat[on].astype(np.int32)
    diff = np.diff(nz, prepend=np.int32(0))
    zigzag = ((diff << 1) ^ (diff >> 31)).astype(np.uint32)
    nib = _nibbles_of(np.concatenate((lengths.astype(np.uint64), zigzag.astype(np.uint64))))
    n_nib = len(nib)
    if n_nib % 2:
        nib = np.concatenate((nib, np.zeros(1, dtype=np.uint8)))
    packed = (nib[0::2] << 4) | nib[1::2]
    return RVL_HEAD.pack(len(lengths) // 2, n_nib) + packed.tobytes()


def rvl_decode(data: bytes, shape: tuple[int, int]) -> np.ndarray:
    """Decode an ``rvl`` payload into a (H, W) uint16 image of ``shape``.

    Raises:
        CodecError: the payload is cut, corrupt, or does not hold exactly H*W pixels.
    """
    n = shape[0] * shape[1]
    if len(data) < RVL_HEAD.size:
        raise CodecError(f"{len(data)} bytes, shorter than the {RVL_HEAD.size}-byte header")
    n_pairs, n_nib = RVL_HEAD.unpack_from(data, 0)
    body = np.frombuffer(data, dtype=np.uint8, offset=RVL_HEAD.size)
    if len(body) != (n_nib + 1) // 2:
        raise CodecError(f"header says {n_nib} nibbles, the payload holds {2 * len(body)}")
    # Every pixel is at least one nibble of a run length or a difference: refuse a header that
    # asks for more before allocating anything.
    if n_pairs > n + 1 or n_nib > _MAX_NIBBLES * (n + 2 * n_pairs):
        raise CodecError(f"header claims {n_pairs} runs, {n_nib} nibbles for {n} pixels")
    nib = np.empty(2 * len(body), dtype=np.uint8)
    nib[0::2] = body >> 4
    nib[1::2] = body & 0x0F
    values = _values_of(nib[:n_nib])
    if len(values) < 2 * n_pairs:
        raise CodecError(f"{len(values)} codes, fewer than the {2 * n_pairs} run lengths")
    lengths = values[: 2 * n_pairs]
    if int(lengths.sum()) != n:
        raise CodecError(f"runs cover {int(lengths.sum())} pixels, expected {n}")
    on_count = int(lengths[1::2].sum())
    zz = values[2 * n_pairs :]
    if len(zz) != on_count:
        raise CodecError(f"{len(zz)} differences for {on_count} non-zero pixels")
    if len(zz) and int(zz.max()) > 0x3FFFF:
        raise CodecError("a difference outside the 16-bit range")
    zz32 = zz.astype(np.int64)
    diff = (zz32 >> 1) ^ -(zz32 & 1)
    nz = np.cumsum(diff)
    if len(nz) and (int(nz.min()) < 1 or int(nz.max()) > 0xFFFF):
        raise CodecError("a non-zero pixel decodes outside 1..65535")
    on = np.repeat(np.tile(np.array([False, True]), n_pairs), lengths.astype(np.intp))
    out = np.zeros(n, dtype=np.uint16)
    out[on] = nz
    return out.reshape(shape)


def _check_header(data: bytes, shape: tuple[int, int], kind: str) -> None:
    try:
        w, h = check_image_pixels(data, max_pixels=shape[0] * shape[1])
    except ImageHeaderError as exc:
        raise CodecError(f"{kind} header: {exc}") from None
    if (h, w) != shape:
        raise CodecError(f"{kind} header says {w}x{h}, expected {shape[1]}x{shape[0]}")


def check_png(data: bytes, shape: tuple[int, int]) -> None:
    """Refuse a PNG whose header does not give ``shape`` (H, W) (before any decoding)."""
    if data[:8] != b"\x89PNG\r\n\x1a\n":
        raise CodecError("not a PNG")
    _check_header(data, shape, "PNG")


def check_jpeg(data: bytes, shape: tuple[int, int]) -> None:
    """Refuse a JPEG whose header does not give ``shape`` (H, W) (before any decoding)."""
    if data[:2] != b"\xff\xd8":
        raise CodecError("not a JPEG")
    _check_header(data, shape, "JPEG")


def png_encode(depth: np.ndarray, level: int = DEFAULT_PNG_LEVEL) -> bytes:
    """A uint16 depth image as a 16-bit grey PNG (lossless)."""
    cv2 = _cv2()
    ok, buf = cv2.imencode(
        ".png", np.ascontiguousarray(depth, dtype=np.uint16), [cv2.IMWRITE_PNG_COMPRESSION, level]
    )
    if not ok:
        raise CodecError(f"cv2.imencode failed on a {depth.shape} depth image")
    return bytes(buf)


def png_decode(data: bytes, shape: tuple[int, int]) -> np.ndarray:
    """A 16-bit grey PNG of ``shape`` (H, W) as uint16 (header checked first)."""
    check_png(data, shape)
    cv2 = _cv2()
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise CodecError("PNG data does not decode")
    if img.dtype != np.uint16 or img.shape != shape:
        raise CodecError(f"PNG decodes to {img.shape} {img.dtype}, expected {shape} uint16")
    return img


def jpeg_encode(color: np.ndarray, quality: int = DEFAULT_JPEG_QUALITY) -> bytes:
    """A BGR uint8 image as JPEG (lossy), ``quality`` 1..100."""
    cv2 = _cv2()
    ok, buf = cv2.imencode(
        ".jpg", np.ascontiguousarray(color, dtype=np.uint8), [cv2.IMWRITE_JPEG_QUALITY, quality]
    )
    if not ok:
        raise CodecError(f"cv2.imencode failed on a {color.shape} colour image")
    return bytes(buf)


def jpeg_decode(data: bytes, shape: tuple[int, int, int]) -> np.ndarray:
    """A JPEG of ``shape`` (H, W, 3) as BGR uint8 (header checked first)."""
    check_jpeg(data, shape[:2])
    cv2 = _cv2()
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise CodecError("JPEG data does not decode")
    if img.shape != shape:
        raise CodecError(f"JPEG decodes to {img.shape}, expected {shape}")
    return img
