"""The 16z / 16zT depth codec of ``.oni`` recordings, decoded with numpy (no per-pixel loop).

The stream (OpenNI's ``XnStreamCompressDepth16Z``) starts with a full little-endian u16 value;
then each *lead* byte ``b`` is one of:

- ``b < 0xE0``: two 4-bit differences, high nibble first (nibble ``d`` means ``value += 6 - d``);
  a low nibble 0xD is padding (one pixel only), a low nibble 0xF means "a long code follows";
- ``0xE0 + n`` (``n`` < 31): a run, the last value ``2n`` more times;
- ``0xFF``: a long code follows.

A long code is one byte ``c`` with its top bit set (``value += 192 - c``) or two bytes holding a
new 15-bit value, big-endian. With a table (16zT) the values are indices into a table of u16 that
precedes the stream (its length first).

Which bytes are leads is the only sequential part: a byte is a lead unless one of the two leads
before it is an escape whose long code covers it. Every byte that no escape-looking byte can
cover is a lead outright; the ones that one can (long codes, mostly) are resolved in vectorized
rounds, each settling the bytes whose possible coverers are settled (the real frames of
tests/data/real need 3 to 11 rounds). Chains longer than ``MAX_ROUNDS`` (a crafted stream of
escape-looking bytes) are finished in order by a plain loop over the still unsettled bytes.
The pixel values are then a cumulative sum of the differences, restarted at every absolute
value, expanded by the runs (``np.repeat``), in chunks of ``CHUNK_BYTES`` so that the
temporaries stay small. Timings: ``perception bench frames`` (docs/RESULTS.md).
"""

from __future__ import annotations

import struct

import numpy as np

from .errors import DriverError

#: Bytes decoded at a time (see ``_expand``).
CHUNK_BYTES = 32768
#: Vectorized rounds of lead resolution before the remaining bytes are settled one by one.
MAX_ROUNDS = 24


_BYTE = np.arange(256)
# Bytes that start a long code when they are a lead: 0xFF, and a nibble pair with low nibble 0xF.
_ESCAPE = (_BYTE == 0xFF) | ((_BYTE < 0xE0) & ((_BYTE & 0x0F) == 0x0F))


class OniError(DriverError):
    """An ``.oni`` file that cannot be played: truncated, corrupt or of an unsupported kind."""


def read_16z_table(data: bytes, where: str) -> tuple[np.ndarray, int]:
    """The u16 table in front of a 16zT stream, and the byte offset where the stream starts."""
    if len(data) < 2:
        raise OniError(f"{where}: 16zT frame shorter than its table header")
    (n_table,) = struct.unpack_from("<H", data, 0)
    pos = 2 + 2 * n_table
    if pos + 2 > len(data):
        raise OniError(f"{where}: 16zT table of {n_table} entries runs past the frame")
    return np.frombuffer(data, "<u2", n_table, 2), pos


def _skips(b: np.ndarray) -> np.ndarray:
    """Bytes a lead at each position would cover after itself: 0, 1 (short code) or 2 (long)."""
    esc = _ESCAPE[b]
    long_form = np.zeros(len(b), dtype=bool)
    long_form[:-1] = b[1:] < 0x80
    return esc.astype(np.int8) + (esc & long_form)


def _settle_in_order(lead: np.ndarray, skip: np.ndarray, todo: np.ndarray) -> None:
    # Only for chains longer than MAX_ROUNDS: every earlier byte is settled when its turn comes.
    lead_l = lead.tolist()
    skip_l = skip.tolist()
    for u in todo.tolist():
        covered = (lead_l[u - 1] == 1 and skip_l[u - 1] >= 1) or (
            u >= 2 and lead_l[u - 2] == 1 and skip_l[u - 2] == 2
        )
        lead_l[u] = 0 if covered else 1
    lead[:] = lead_l


def lead_mask(b: np.ndarray, skip: np.ndarray) -> np.ndarray:
    """Which bytes of the token stream ``b`` (after the first value) are lead bytes.

    A byte is a lead unless the lead before it has a long code (``skip`` ≥ 1) or the one two
    bytes before has a two-byte one (``skip`` = 2).

    Args:
        b: (L,) uint8, the stream after its first value.
        skip: ``_skips(b)``.

    Returns:
        (L,) bool.
    """
    n = len(b)
    by1 = np.zeros(n, dtype=bool)
    by1[1:] = skip[:-1] >= 1
    by2 = np.zeros(n, dtype=bool)
    by2[2:] = skip[:-2] == 2
    settled = ~(by1 | by2)  # nothing can cover these: leads
    # The first round over whole arrays (shifted slices): it settles all but a few per cent of
    # the bytes, those whose possible coverers were unsettled themselves.
    ok1 = ~by1
    ok1[1:] |= settled[:-1]
    ok2 = ~by2
    ok2[2:] |= settled[:-2]
    covered = np.zeros(n, dtype=bool)
    covered[1:] = by1[1:] & settled[:-1]
    covered[2:] |= by2[2:] & settled[:-2]
    ready = ok1 & ok2
    lead = (~covered).view(np.int8)  # 1 lead, 0 covered, -1 unsettled
    lead[~ready] = -1
    todo = np.flatnonzero(~ready)
    t1, t2 = by1[todo], by2[todo]
    for _ in range(MAX_ROUNDS):
        if not len(todo):
            break
        s1 = lead[todo - 1]  # todo ≥ 2: bytes 0 and 1 always settle in the first round
        s2 = lead[todo - 2]
        now = (~t1 | (s1 >= 0)) & (~t2 | (s2 >= 0))
        hit = (t1 & (s1 == 1)) | (t2 & (s2 == 1))
        lead[todo[now]] = np.where(hit[now], 0, 1)
        keep = ~now
        todo, t1, t2 = todo[keep], t1[keep], t2[keep]
    if len(todo):
        _settle_in_order(lead, skip, todo)
    return lead.astype(bool)


def _tables() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Lookup tables indexed by ``role * 256 + byte``: the byte's step, slot B's difference and
    the pixel counts of its two slots.

    Roles: 0 a lead byte, 1 the first byte of a long code, 2 its second byte. Slot A is the high
    nibble's difference, a run, or the long code; slot B the low nibble's difference; the step
    is their sum. Differences are kept modulo 2^16, as the values are.
    """
    byte = np.arange(256)
    hi, lo = byte >> 4, byte & 0x0F
    small = byte < 0xE0
    plain_lo = small & (lo != 0x0F) & (lo != 0x0D)
    d_a = np.zeros((3, 256), dtype=np.int64)
    d_b = np.zeros((3, 256), dtype=np.int64)
    counts = np.zeros((3, 256, 2), dtype=np.intp)
    d_a[0] = np.where(small, 6 - hi, 0)
    d_b[0] = np.where(plain_lo, 6 - lo, 0)
    counts[0, :, 0] = np.where(small, 1, np.where(byte < 0xFF, 2 * (byte - 0xE0), 0))
    counts[0, :, 1] = plain_lo
    d_a[1] = np.where(byte >= 0x80, 192 - byte, 0)  # below 0x80: an absolute value, set apart
    counts[1, :, 0] = 1
    step = ((d_a + d_b) & 0xFFFF).astype(np.uint16).ravel()
    return step, (d_b & 0xFFFF).astype(np.uint16).ravel(), counts.reshape(-1, 2)


_STEP, _DB, _COUNTS = _tables()
# Role 1 (a long code's first byte) below 0x80: an absolute value, not a difference.
_ABSOLUTE = np.zeros(3 * 256, dtype=bool)
_ABSOLUTE[256 : 256 + 0x80] = True


def _chunk(b: np.ndarray, role: np.ndarray, v0: int) -> tuple[np.ndarray, np.ndarray, int]:
    """One chunk's sub-token values and pixel counts, and the value it ends on.

    Every byte gives up to two sub-tokens (slot A, slot B); their values are one cumulative sum
    modulo 2^16, restarted at each absolute value, and ``np.repeat`` expands them by their pixel
    counts (a run is slot A with a count of 2n and no difference).

    Args:
        b: the chunk's bytes, plus the byte after it (an absolute code may end there).
        role: (len(b) - 1,) int16, the role of each of the chunk's bytes, times 256.
        v0: the value before the chunk.

    Returns:
        (values, counts, last value): ``np.repeat(values, counts)`` are the chunk's pixels.
    """
    idx = role.astype(np.intp)
    idx += b[:-1]
    counts = np.take(_COUNTS, idx, axis=0)  # np.take: ~20x faster than fancy rows here
    # Wraps modulo 2^32, so modulo 2^16 too, as the values do (uint32 sums run faster).
    s = np.cumsum(np.take(_STEP, idx), dtype=np.uint32)
    is_abs = np.take(_ABSOLUTE, idx)
    at = np.flatnonzero(is_abs)
    # base[k]: the value the k-th absolute code sets, less the sum up to it (k = 0: the start).
    base = np.empty(len(at) + 1, dtype=np.uint32)
    base[0] = v0
    base[1:] = ((b[at].astype(np.uint32) << 8) | b[at + 1]) - s[at]
    values = np.empty((len(idx), 2), dtype=np.uint16)
    if len(at):
        values[:, 1] = np.take(base, np.cumsum(is_abs, dtype=np.intp)) + s
    else:
        values[:, 1] = s + np.uint32(v0)
    values[:, 0] = values[:, 1] - np.take(_DB, idx)
    return values.ravel(), counts.ravel(), int(values[-1, 1])


def _expand(
    b: np.ndarray, skip: np.ndarray, lead: np.ndarray, v0: int, n_pixels: int, out: np.ndarray
) -> int:
    """Decode the stream into ``out`` chunk by chunk; return the pixel count it holds.

    Chunks of ``CHUNK_BYTES`` keep every temporary small: whole-frame temporaries (about 8 MB)
    are handed back to the system and faulted in again on every frame, which doubled the time.
    A chunk too many pixels stops the decoding (the count is then more than ``n_pixels``).
    """
    lead_skip = skip * lead
    role = np.zeros(len(b), dtype=np.int16)
    role[1:] = lead_skip[:-1] >= 1
    role[2:] += (lead_skip[:-2] == 2) * np.int16(2)
    role <<= 8
    padded = np.concatenate((b, np.zeros(1, dtype=np.uint8)))  # an absolute code's last byte
    out[0] = v0
    k, v = 1, v0
    for c0 in range(0, len(b), CHUNK_BYTES):
        c1 = min(c0 + CHUNK_BYTES, len(b))
        values, counts, v = _chunk(padded[c0 : c1 + 1], role[c0:c1], v)
        n = int(counts.sum())
        if k + n > n_pixels:
            return k + n
        out[k : k + n] = np.repeat(values, counts)
        k += n
    return k


def decode_16z(data: bytes, n_pixels: int, *, with_table: bool, where: str = "") -> np.ndarray:
    """Decode one 16z / 16zT compressed depth frame.

    Args:
        data: the payload of one NewData record.
        n_pixels: width * height.
        with_table: 16zT (True) or plain 16z (False).
        where: context for error messages.

    Returns:
        (n_pixels,) uint16.

    Raises:
        OniError: the stream is cut, decodes to another number of pixels, or (16zT) holds an
            index outside its table.
    """
    table, pos = read_16z_table(data, where) if with_table else (None, 0)
    if pos + 2 > len(data):
        raise OniError(f"{where}: 16z frame has no first value")
    (v0,) = struct.unpack_from("<H", data, pos)
    b = np.frombuffer(data, dtype=np.uint8, offset=pos + 2)
    overrun = f"{where}: 16z stream decodes to more than {n_pixels} pixels or ends inside a code"
    if len(b):
        skip = _skips(b)
        lead = lead_mask(b, skip)
        last = len(b) - 1 - int(np.argmax(lead[::-1]))  # byte 0 is always a lead
        if last + int(skip[last]) >= len(b):
            raise OniError(overrun)
        total = _expand(b, skip, lead, v0, n_pixels, out := np.empty(n_pixels, dtype=np.uint16))
    else:
        total = 1
    if total > n_pixels:
        raise OniError(overrun)
    if total != n_pixels:
        raise OniError(f"{where}: 16z stream decodes to {total} pixels, expected {n_pixels}")
    if not len(b):
        out = np.full(1, v0, dtype=np.uint16)
    if table is None:
        return out
    top = int(out.max())
    if top >= len(table):
        raise OniError(f"{where}: 16zT index {top} outside its {len(table)}-entry table")
    return table[out].astype(np.uint16)
