"""Image size from a PNG or JPEG header, checked before anything decodes the image.

A PNG of a few hundred kilobytes can claim 20000 × 20000 pixels: decoding it allocates 1.2 GB for
the BGR array alone (2.5 GB measured for ``perception detect``). OpenCV's own guard
(``OPENCV_IO_MAX_IMAGE_PIXELS``) makes ``imread`` return None without saying why, so every reader
of image files (``detect``, ``train``, ``locate``, ``capture replay``) calls
:func:`check_image_pixels` first. Pure Python, no OpenCV: the vision core and the drivers both
use it without importing each other.
"""

from __future__ import annotations

import io
import os
import struct
from pathlib import Path
from typing import BinaryIO

#: Default pixel cap: 50 megapixels (a phone photo has 12–48 MP, the RGB-D camera 0.3 MP).
#: A 50 MP BGR image is 150 MB decoded.
DEFAULT_MAX_IMAGE_PIXELS = 50_000_000
#: Environment variable that overrides the default cap (a positive integer, pixels).
MAX_PIXELS_ENV = "PERCEPTION_MAX_IMAGE_PIXELS"

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# JPEG start-of-frame markers (baseline, extended, progressive, lossless, hierarchical,
# arithmetic); C4 (DHT), C8 (JPG extension) and CC (DAC) share the range but are not frames.
_JPEG_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
# Markers without a length field: TEM and RST0..7.
_JPEG_STANDALONE = frozenset({0x01, *range(0xD0, 0xD8)})
# A JPEG with more segments than this before its frame header is not a photo.
_JPEG_MAX_SEGMENTS = 4096


class ImageHeaderError(ValueError):
    """The data is not a PNG or JPEG whose size can be read from its header."""


class ImageTooLarge(ImageHeaderError):  # noqa: N818 (reads as a sentence at the raise site)
    """The image has more pixels than allowed."""


def max_image_pixels() -> int:
    """The pixel cap: ``$PERCEPTION_MAX_IMAGE_PIXELS`` when set, else the default (50 MP).

    Raises:
        ImageHeaderError: the environment variable is not a positive integer.
    """
    raw = os.environ.get(MAX_PIXELS_ENV)
    if raw is None or not raw.strip():
        return DEFAULT_MAX_IMAGE_PIXELS
    try:
        value = int(raw)
    except ValueError:
        value = 0
    if value <= 0:
        raise ImageHeaderError(f"{MAX_PIXELS_ENV}={raw!r}: expected a positive number of pixels")
    return value


def _read_exact(f: BinaryIO, n: int, what: str) -> bytes:
    data = f.read(n)
    if len(data) != n:
        raise ImageHeaderError(f"truncated {what}")
    return data


def _png_size(f: BinaryIO) -> tuple[int, int]:
    head = _read_exact(f, 16, "PNG header")
    length, kind = struct.unpack(">I4s", head[8:16])
    if kind != b"IHDR" or length != 13:
        raise ImageHeaderError("PNG without an IHDR chunk first: corrupt file")
    width, height = struct.unpack(">II", _read_exact(f, 8, "PNG header"))
    return width, height


def _jpeg_size(f: BinaryIO) -> tuple[int, int]:
    _read_exact(f, 2, "JPEG header")  # SOI, checked by the caller
    for _ in range(_JPEG_MAX_SEGMENTS):
        byte = _read_exact(f, 1, "JPEG header")
        if byte != b"\xff":
            raise ImageHeaderError("JPEG segment without a marker: corrupt file")
        marker = 0xFF
        while marker == 0xFF:  # fill bytes may precede a marker
            marker = _read_exact(f, 1, "JPEG header")[0]
        if marker in _JPEG_STANDALONE:
            continue
        if marker in (0xD9, 0xDA):  # EOI or start of scan before any frame header
            raise ImageHeaderError("JPEG without a frame header before its image data")
        (length,) = struct.unpack(">H", _read_exact(f, 2, "JPEG header"))
        if length < 2:
            raise ImageHeaderError("JPEG segment shorter than its length field: corrupt file")
        if marker in _JPEG_SOF:
            _precision, height, width = struct.unpack(">BHH", _read_exact(f, 5, "JPEG header"))
            if height == 0:
                raise ImageHeaderError("JPEG whose height comes after the image data (DNL)")
            return width, height
        f.seek(length - 2, io.SEEK_CUR)
    raise ImageHeaderError(f"JPEG with more than {_JPEG_MAX_SEGMENTS} segments before its frame")


def read_image_size(f: BinaryIO) -> tuple[int, int]:
    """``(width, height)`` from the header of a PNG or JPEG stream, reading only the header.

    Args:
        f: a binary stream positioned at the start of the file (seekable for JPEG).

    Returns:
        (width, height) in pixels, both ≥ 1.

    Raises:
        ImageHeaderError: not a PNG or JPEG, a truncated or corrupt header, or a zero size.
    """
    magic = f.read(8)
    f.seek(-len(magic), io.SEEK_CUR)
    if magic == _PNG_SIGNATURE:
        width, height = _png_size(f)
    elif magic[:2] == b"\xff\xd8":
        width, height = _jpeg_size(f)
    else:
        raise ImageHeaderError("not a PNG or JPEG file")
    if width == 0 or height == 0:
        raise ImageHeaderError(f"image header says {width}x{height} pixels")
    return width, height


def check_image_pixels(
    source: str | Path | bytes | BinaryIO, *, max_pixels: int | None = None
) -> tuple[int, int]:
    """Read an image's size from its header and refuse more than ``max_pixels`` pixels.

    Call it before decoding: only the header is read (a few bytes for PNG; the segments before
    the frame header for JPEG, skipped by seeking).

    Args:
        source: the image file's path, its bytes, or an open seekable binary stream (read from
            its current position, which is restored).
        max_pixels: the cap (default :func:`max_image_pixels`: 50 MP or the environment's).

    Returns:
        (width, height) in pixels.

    Raises:
        ImageTooLarge: width × height exceeds the cap (the message gives both).
        ImageHeaderError: not a PNG or JPEG, or its header is truncated or corrupt.
        OSError: the file cannot be opened or read.
    """
    cap = max_image_pixels() if max_pixels is None else max_pixels
    if isinstance(source, str | Path):
        with open(source, "rb") as f:
            width, height = read_image_size(f)
    elif isinstance(source, bytes):
        width, height = read_image_size(io.BytesIO(source))
    else:
        start = source.tell()
        try:
            width, height = read_image_size(source)
        finally:
            source.seek(start)
    if width * height > cap:
        raise ImageTooLarge(
            f"{width}x{height} pixels ({width * height / 1e6:.1f} MP) is more than the "
            f"{cap / 1e6:g} MP allowed (set {MAX_PIXELS_ENV} to change the limit)"
        )
    return width, height
