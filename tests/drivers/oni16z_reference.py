"""The 16z codec as plain per-byte loops: the test oracle of ``drivers/oni16z.py``.

``decode_16z_loop`` is the project's former decoder, unchanged (it was ``drivers/oni.py``'s
``decode_16z`` until the vectorized one replaced it). ``encode_16z`` follows OpenNI2's
``XnStreamCompressDepth16Z`` / ``XnStreamCompressDepth16ZWithEmbTable``
(Source/Drivers/OniFile/Formats/XnStreamCompression.cpp) step by step, so that tests can encode
any frame the way OpenNI2's recorder does; a test checks that it reproduces the recorder's bytes.
Like OpenNI2's, it writes a last pending nibble before a last pending run of zero pairs, so a
frame that ends that way decodes with its last pixels changed (test_oni16z.py shows it).
"""

from __future__ import annotations

import struct

import numpy as np
from wheelchair_perception.drivers.oni16z import OniError, read_16z_table


def decode_16z_loop(data: bytes, n_pixels: int, *, with_table: bool, where: str = "") -> np.ndarray:
    """The former per-byte decoder (about 0.22 s a 640×480 frame)."""
    table, pos = read_16z_table(data, where) if with_table else (None, 0)
    if pos + 2 > len(data):
        raise OniError(f"{where}: 16z frame has no first value")
    out = [0] * n_pixels
    (v,) = struct.unpack_from("<H", data, pos)
    out[0] = v
    k = 1
    pos += 2
    end = len(data)
    try:
        while pos < end:
            b = data[pos]
            pos += 1
            if b < 0xE0:
                v = (v + 6 - (b >> 4)) & 0xFFFF
                out[k] = v
                k += 1
                lo = b & 0x0F
                if lo == 0x0D:
                    continue
                if lo != 0x0F:
                    v = (v + 6 - lo) & 0xFFFF
                    out[k] = v
                    k += 1
                    continue
            elif b != 0xFF:
                n = 2 * (b - 0xE0)
                out[k : k + n] = [v] * n
                k += n
                if k > n_pixels:
                    raise IndexError
                continue
            # A long code (after 0xFF, or after a high nibble whose low nibble was 0xF).
            c = data[pos]
            pos += 1
            if c & 0x80:
                v = (v + 192 - c) & 0xFFFF
            else:
                v = (c << 8) | data[pos]
                pos += 1
            out[k] = v
            k += 1
    except IndexError:
        raise OniError(
            f"{where}: 16z stream decodes to more than {n_pixels} pixels or ends inside a code"
        ) from None
    if k != n_pixels:
        raise OniError(f"{where}: 16z stream decodes to {k} pixels, expected {n_pixels}")
    values = np.asarray(out, dtype=np.uint16)
    if table is None:
        return values
    if int(values.max()) >= len(table):
        raise OniError(
            f"{where}: 16zT index {int(values.max())} outside its {len(table)}-entry table"
        )
    return table[values].astype(np.uint16)


def _encode_values(values: list[int]) -> bytearray:
    """XnStreamCompressDepth16Z's loop over already-mapped values (after the first one)."""
    out = bytearray()
    last = values[0]
    stage, char, zeros = 0, 0, 0
    for cur in values[1:]:
        diff = last - cur  # XnInt16 in C: the values here stay below 0x8000
        if abs(diff) <= 6:
            diff += 6
            if stage == 0:
                char = (diff << 4) & 0xFF
                stage = 1
            else:
                char = (char + diff) & 0xFF
                if char == 0x66:
                    zeros += 1
                    if zeros == 15:
                        out.append(0xEF)
                        zeros = 0
                else:
                    if zeros:
                        out.append(0xE0 + zeros)
                        zeros = 0
                    out.append(char)
                stage = 0
        else:
            if zeros:
                out.append(0xE0 + zeros)
                zeros = 0
            if stage == 0:
                char = 0xFF
            else:
                char = (char + 0x0F) & 0xFF
                stage = 0
            out.append(char)
            if abs(diff) <= 63:
                out.append((diff + 192) & 0xFF)
            else:
                out += bytes(((cur >> 8) & 0xFF, cur & 0xFF))
        last = cur
    if stage:
        out.append((char + 0x0D) & 0xFF)
    if zeros:
        out.append(0xE0 + zeros)
    return out


def encode_16z(depth: np.ndarray, *, with_table: bool) -> bytes:
    """Encode a depth frame as OpenNI2's recorder does (16zT: ``with_table``).

    Args:
        depth: uint16 values, any shape (row-major); below 0x8000 for plain 16z, as in OpenNI2.

    Returns:
        The NewData payload.
    """
    flat = [int(v) for v in np.asarray(depth, dtype=np.uint16).ravel()]
    head = b""
    if with_table:
        distinct = sorted(set(flat))
        index = {v: i for i, v in enumerate(distinct)}
        head = struct.pack(f"<H{len(distinct)}H", len(distinct), *distinct)
        flat = [index[v] for v in flat]
    elif max(flat) >= 0x8000:
        raise ValueError("plain 16z holds values below 0x8000 only")
    return head + struct.pack("<H", flat[0]) + bytes(_encode_values(flat))
