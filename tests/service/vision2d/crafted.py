"""Crafted hostile files for the tests: small files that claim huge sizes."""

from __future__ import annotations

import struct
import zlib
from pathlib import Path


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def huge_png(path: Path, width: int = 20000, height: int = 20000) -> Path:
    """A valid 1-bit gray PNG of ``width`` × ``height`` black pixels, ~50 KB at 20000².

    Decoded as BGR it takes width × height × 3 bytes (1.2 GB at 20000², 2.35 GB peak RSS
    measured for cv2.imread); written in 0.3 s and a few MB of memory (rows of zeros are
    compressed 256 at a time).
    """
    comp = zlib.compressobj(9)
    row = b"\0" * ((width + 7) // 8 + 1)  # filter byte + packed bits
    block = row * 256
    parts = [comp.compress(block) for _ in range(height // 256)]
    parts += [comp.compress(row * (height % 256)), comp.flush()]
    ihdr = struct.pack(">IIBBBBB", width, height, 1, 0, 0, 0, 0)
    path.write_bytes(
        b"\x89PNG\r\n\x1a\n"
        + _chunk(b"IHDR", ihdr)
        + _chunk(b"IDAT", b"".join(parts))
        + _chunk(b"IEND", b"")
    )
    return path


def jpeg_header(width: int, height: int) -> bytes:
    """The start of a baseline JPEG (SOI, an APP0 segment, SOF0) claiming ``width`` × ``height``."""
    app0 = b"JFIF\0\x01\x01\0\0\x01\0\x01\0\0"
    sof0 = struct.pack(">BHHB", 8, height, width, 1) + b"\x01\x11\0"
    return (
        b"\xff\xd8"
        + b"\xff\xe0"
        + struct.pack(">H", len(app0) + 2)
        + app0
        + b"\xff\xc0"
        + struct.pack(">H", len(sof0) + 2)
        + sof0
    )
