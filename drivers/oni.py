"""Read OpenNI ``.oni`` recordings in pure Python: records, codecs, a seekable frame index.

Why this exists (see ``drivers/openni2.py``): OpenNI2's own file player drops every frame of a
stream whose recording carries no ``xnCropping`` property, which its recorder only writes for
streams that support cropping, and its seek waits forever on an event the player may never set.
This reader follows the file format instead of the player.

The format, as far as this module uses it (all integers little-endian):

- File header, 24 bytes: ``b"NI10"``, version (u8 major, u8 minor, u16 maintenance, u32 build),
  u64 maximum timestamp, u32 maximum node id. Versions before 1.0.1 use 32-bit positions in
  their records and are refused.
- Records, one after the other: a 28-byte header (``b"NIR\\0"``, u32 type, u32 node id, u32
  size of header + fields, u32 payload size, u64 position of the record this one overrides),
  then the fields, then the payload. Strings are a u32 length (with the terminating NUL) and
  the bytes.
- Types used: NodeAdded (name, u32 node type, fourcc codec, then in newer versions u32 frame
  count, u64 min and max timestamps, u64 seek-table position), Int/Real/General property (name,
  u32 size, value: i64, f64 or bytes), NodeDataBegin, NewData (u64 timestamp in µs, u32 frame
  number, payload = one compressed frame), SeekTable, NodeRemoved, End.
- OpenNI2's recorder renumbers frames from 1 and restarts each stream's clock at 0 on that
  stream's first recorded frame, so depth and color pair by equal recorded time (as OpenNI2's
  own player would deliver them); the offset between the streams' first frames is not kept.
- Codecs: ``NONE`` (raw pixels), ``16zP``/``16z`` and ``16zT`` (delta coding of 16-bit depth, the
  latter over a table of the distinct values that precedes the stream; decoded with numpy in
  ``oni16z.py``, a few ms a 640×480 frame), ``JPEG`` (color).
"""

from __future__ import annotations

import logging
import math
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import cv2
import numpy as np
from wheelchair_perception.schemas.images import ImageHeaderError, check_image_pixels

from .oni16z import OniError, decode_16z

__all__ = ["CODECS", "OniError", "OniFile", "OniFrameRef", "OniStream", "decode_16z", "pair_frames"]

log = logging.getLogger(__name__)

FILE_MAGIC = b"NI10"
RECORD_MAGIC = b"NIR\x00"
FILE_HEADER = struct.Struct("<4sBBHIQI")
RECORD_HEADER = struct.Struct("<4sIIIIQ")
MIN_VERSION = (1, 0, 1)

# Record types.
NODE_ADDED_1_0_0_4 = 0x02
INT_PROPERTY = 0x03
REAL_PROPERTY = 0x04
STRING_PROPERTY = 0x05
GENERAL_PROPERTY = 0x06
NODE_REMOVED = 0x07
NODE_DATA_BEGIN = 0x08
NODE_STATE_READY = 0x09
NEW_DATA = 0x0A
END = 0x0B
NODE_ADDED_1_0_0_5 = 0x0C
NODE_ADDED = 0x0D
SEEK_TABLE = 0x0E
KNOWN_RECORDS = {
    NODE_ADDED_1_0_0_4,
    INT_PROPERTY,
    REAL_PROPERTY,
    STRING_PROPERTY,
    GENERAL_PROPERTY,
    NODE_REMOVED,
    NODE_DATA_BEGIN,
    NODE_STATE_READY,
    NEW_DATA,
    END,
    NODE_ADDED_1_0_0_5,
    NODE_ADDED,
    SEEK_TABLE,
}

NODE_TYPES = {1: "device", 2: "depth", 3: "color", 5: "ir"}
# OpenNI2 pixel formats (``oniPixelFormat``) and what they mean here.
PIXEL_DEPTH_1_MM, PIXEL_DEPTH_100_UM = 100, 101
PIXEL_RGB888, PIXEL_YUV422, PIXEL_GRAY8, PIXEL_GRAY16, PIXEL_JPEG, PIXEL_YUYV = range(200, 206)
# OpenNI 1 pixel formats (``xnPixelFormat``), for recordings that lack ``oniPixelFormat``.
XN_TO_ONI_PIXEL = {1: PIXEL_RGB888, 2: PIXEL_YUV422, 3: PIXEL_GRAY8, 4: PIXEL_GRAY16, 5: PIXEL_JPEG}
CODECS = ("NONE", "16zP", "16z", "16zT", "JPEG")


@dataclass(frozen=True)
class OniFrameRef:
    """Where one recorded frame lives in the file."""

    frame_id: int
    timestamp_us: int
    offset: int
    size: int


@dataclass
class OniStream:
    """One recorded stream (an OpenNI "node"): its format and its frames in file order."""

    node_id: int
    name: str
    kind: str
    codec: str
    properties: dict[str, Any] = field(default_factory=dict)
    frames: list[OniFrameRef] = field(default_factory=list)
    declared_frames: int | None = None

    @property
    def width(self) -> int:
        return int(self._mode()[0])

    @property
    def height(self) -> int:
        return int(self._mode()[1])

    @property
    def fps(self) -> int:
        return int(self._mode()[2])

    @property
    def pixel_format(self) -> int:
        """OpenNI2 pixel format code (100 = depth in mm, 200 = RGB888, …)."""
        if "oniPixelFormat" in self.properties:
            return int(self.properties["oniPixelFormat"])
        if self.kind == "depth":
            return PIXEL_DEPTH_1_MM
        xn = self.properties.get("xnPixelFormat")
        return XN_TO_ONI_PIXEL.get(int(xn), -1) if xn is not None else PIXEL_RGB888

    @property
    def fov_rad(self) -> tuple[float, float] | None:
        """(horizontal, vertical) field of view recorded with the stream, if any."""
        raw = self.properties.get("xnFOV")
        if not isinstance(raw, bytes) or len(raw) != 16:
            return None
        h, v = struct.unpack("<dd", raw)
        return (h, v) if h > 0 and math.isfinite(h) else None

    def _mode(self) -> tuple[int, int, int]:
        raw = self.properties.get("xnMapOutputMode")
        if not isinstance(raw, bytes) or len(raw) != 12:
            raise OniError(f"stream {self.name!r} has no video mode (xnMapOutputMode)")
        w, h, fps = struct.unpack("<III", raw)
        return w, h, fps


def _string(buf: bytes, pos: int, where: str) -> tuple[str, int]:
    if pos + 4 > len(buf):
        raise OniError(f"{where}: string length past the end of the record")
    (n,) = struct.unpack_from("<I", buf, pos)
    end = pos + 4 + n
    if n == 0 or end > len(buf):
        raise OniError(f"{where}: bad string length {n}")
    return buf[pos + 4 : end].rstrip(b"\x00").decode("latin-1"), end


class OniFile:
    """An opened ``.oni`` recording: its streams and a frame index, decoded on demand.

    The whole record chain is walked once when opened (headers only; payloads are skipped), so
    a truncated or corrupt file fails here, naming the byte offset, and never mid-playback.

    Args:
        path: the recording.
    """

    def __init__(self, path: Path | str) -> None:
        self.path = Path(path)
        self.version: tuple[int, int, int, int] = (0, 0, 0, 0)
        self.streams: dict[int, OniStream] = {}
        self._fh: BinaryIO | None = None
        self._size = 0
        try:
            self._fh = open(self.path, "rb")  # noqa: SIM115 - closed by close()
        except OSError as exc:
            raise OniError(f"{self.path}: cannot open ({exc.strerror})") from None
        try:
            self._index()
        except Exception:
            self.close()
            raise

    def close(self) -> None:
        """Close the file (idempotent)."""
        if self._fh is not None:
            self._fh.close()
            self._fh = None

    def __enter__(self) -> OniFile:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def stream(self, kind: str) -> OniStream | None:
        """The first stream of ``kind`` ("depth", "color", "ir") that has frames."""
        for s in self.streams.values():
            if s.kind == kind and s.frames:
                return s
        return None

    def _err(self, msg: str) -> OniError:
        return OniError(f"{self.path}: {msg}")

    def _index(self) -> None:
        fh = self._fh
        assert fh is not None
        fh.seek(0, 2)
        self._size = fh.tell()
        fh.seek(0)
        head = fh.read(FILE_HEADER.size)
        if len(head) < FILE_HEADER.size or head[:4] != FILE_MAGIC:
            raise self._err("not an ONI recording (no 'NI10' header)")
        _, major, minor, maint, build, _max_ts, _max_node = FILE_HEADER.unpack(head)
        self.version = (major, minor, maint, build)
        if (major, minor, maint) < MIN_VERSION:
            raise self._err(
                f"ONI format {major}.{minor}.{maint}.{build} uses 32-bit records; "
                "only 1.0.1 and later (OpenNI 1.5 / OpenNI2 recordings) are supported"
            )
        pos = FILE_HEADER.size
        ended = False
        while pos < self._size:
            fh.seek(pos)
            raw = fh.read(RECORD_HEADER.size)
            if len(raw) < RECORD_HEADER.size:
                raise self._err(f"truncated: record header at byte {pos} is cut off")
            magic, rtype, node, fields_size, payload_size, _undo = RECORD_HEADER.unpack(raw)
            if magic != RECORD_MAGIC:
                raise self._err(f"corrupt: no record magic at byte {pos} (found {magic!r})")
            if rtype not in KNOWN_RECORDS or fields_size < RECORD_HEADER.size:
                raise self._err(
                    f"corrupt: record at byte {pos} has type {rtype:#x}, size {fields_size}"
                )
            end = pos + fields_size + payload_size
            if end > self._size:
                raise self._err(
                    f"truncated: record at byte {pos} needs {end - pos} bytes, "
                    f"the file ends {self._size - pos} bytes after it"
                )
            fields = fh.read(fields_size - RECORD_HEADER.size)
            where = f"{self.path}: record at byte {pos}"
            if rtype == END:
                ended = True
                break
            self._record(rtype, node, fields, pos + fields_size, payload_size, where)
            pos = end
        if not ended:
            raise self._err(
                f"truncated: no End record after {pos} bytes (a recording that was never "
                "stopped, or a cut copy)"
            )
        for s in self.streams.values():
            s.frames.sort(key=lambda f: f.frame_id)

    def _record(
        self, rtype: int, node: int, fields: bytes, payload_at: int, payload_size: int, where: str
    ) -> None:
        if rtype in (NODE_ADDED, NODE_ADDED_1_0_0_5, NODE_ADDED_1_0_0_4):
            name, p = _string(fields, 0, where)
            if p + 8 > len(fields):
                raise OniError(f"{where}: NodeAdded record too short")
            node_type, codec_raw = struct.unpack_from("<I4s", fields, p)
            codec = codec_raw.rstrip(b"\x00").decode("latin-1")
            declared = None
            if rtype != NODE_ADDED_1_0_0_4 and p + 12 <= len(fields):
                (declared,) = struct.unpack_from("<I", fields, p + 8)
            old = self.streams.get(node)
            self.streams[node] = OniStream(
                node_id=node,
                name=name,
                kind=NODE_TYPES.get(node_type, f"type{node_type}"),
                codec=codec,
                properties=old.properties if old else {},
                frames=old.frames if old else [],
                # The recorder writes 0xFFFFFFFF until it is stopped.
                declared_frames=declared if declared != 0xFFFFFFFF else None,
            )
            return
        if rtype in (INT_PROPERTY, REAL_PROPERTY, STRING_PROPERTY, GENERAL_PROPERTY):
            stream = self._node(node, where)
            name, p = _string(fields, 0, where)
            if p + 4 > len(fields):
                raise OniError(f"{where}: property {name!r} has no size")
            (n,) = struct.unpack_from("<I", fields, p)
            value = fields[p + 4 : p + 4 + n]
            if len(value) != n:
                raise OniError(f"{where}: property {name!r} shorter than its size {n}")
            if rtype == INT_PROPERTY and n == 8:
                stream.properties[name] = struct.unpack("<q", value)[0]
            elif rtype == REAL_PROPERTY and n == 8:
                stream.properties[name] = struct.unpack("<d", value)[0]
            else:
                stream.properties[name] = value
            return
        if rtype == NEW_DATA:
            stream = self._node(node, where)
            if len(fields) < 12:
                raise OniError(f"{where}: NewData record too short")
            ts, frame_id = struct.unpack_from("<QI", fields, 0)
            stream.frames.append(OniFrameRef(frame_id, ts, payload_at, payload_size))
            return
        # NodeDataBegin, NodeStateReady, NodeRemoved, SeekTable: the walk already indexes every
        # frame, so the seek table adds nothing.

    def _node(self, node: int, where: str) -> OniStream:
        stream = self.streams.get(node)
        if stream is None:
            raise OniError(f"{where}: refers to node {node}, which no NodeAdded record declared")
        return stream

    def _payload(self, ref: OniFrameRef) -> bytes:
        if self._fh is None:
            raise self._err("the recording is closed")
        self._fh.seek(ref.offset)
        data = self._fh.read(ref.size)
        if len(data) != ref.size:
            raise self._err(f"frame {ref.frame_id} at byte {ref.offset} is cut off")
        return data

    def read_depth(self, stream: OniStream, ref: OniFrameRef) -> np.ndarray:
        """One depth frame, (height, width) uint16 in the recorded unit (see ``pixel_format``)."""
        w, h = stream.width, stream.height
        where = f"{self.path}: {stream.name} frame {ref.frame_id}"
        data = self._payload(ref)
        if stream.pixel_format not in (PIXEL_DEPTH_1_MM, PIXEL_DEPTH_100_UM, PIXEL_GRAY16):
            raise OniError(f"{where}: depth pixel format {stream.pixel_format} is not supported")
        if stream.codec == "NONE":
            if len(data) != w * h * 2:
                raise OniError(f"{where}: {len(data)} bytes, expected {w * h * 2}")
            return np.frombuffer(data, "<u2").reshape(h, w).astype(np.uint16)
        if stream.codec in ("16zT", "16z", "16zP"):
            depth = decode_16z(data, w * h, with_table=stream.codec == "16zT", where=where)
            return depth.reshape(h, w)
        raise OniError(f"{where}: depth codec {stream.codec!r} is not supported ({CODECS})")

    def read_color(self, stream: OniStream, ref: OniFrameRef) -> np.ndarray:
        """One color frame as BGR, (height, width, 3) uint8."""
        w, h = stream.width, stream.height
        where = f"{self.path}: {stream.name} frame {ref.frame_id}"
        data = self._payload(ref)
        fmt = stream.pixel_format
        if stream.codec == "JPEG" or fmt == PIXEL_JPEG:
            # The size from the JPEG header first: a crafted frame must not make the decoder
            # allocate more than the stream's own resolution.
            try:
                jw, jh = check_image_pixels(bytes(data))
            except ImageHeaderError as exc:
                raise OniError(f"{where}: JPEG header: {exc}") from None
            if (jw, jh) != (w, h):
                raise OniError(f"{where}: JPEG header says {jw}x{jh}, expected {w}x{h}")
            img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
            if img is None:
                raise OniError(f"{where}: JPEG data does not decode")
            if img.shape[:2] != (h, w):
                raise OniError(f"{where}: JPEG is {img.shape[1]}x{img.shape[0]}, expected {w}x{h}")
            return img
        if stream.codec != "NONE":
            raise OniError(f"{where}: color codec {stream.codec!r} is not supported ({CODECS})")
        bpp = {PIXEL_RGB888: 3, PIXEL_YUV422: 2, PIXEL_YUYV: 2, PIXEL_GRAY8: 1}.get(fmt)
        if bpp is None:
            raise OniError(f"{where}: color pixel format {fmt} is not supported")
        if len(data) != w * h * bpp:
            raise OniError(f"{where}: {len(data)} bytes, expected {w * h * bpp} ({w}x{h}x{bpp})")
        px = np.frombuffer(data, np.uint8)
        if fmt == PIXEL_RGB888:
            return px.reshape(h, w, 3)[:, :, ::-1].copy()
        if fmt == PIXEL_GRAY8:
            return cv2.cvtColor(px.reshape(h, w), cv2.COLOR_GRAY2BGR)
        code = cv2.COLOR_YUV2BGR_UYVY if fmt == PIXEL_YUV422 else cv2.COLOR_YUV2BGR_YUYV
        return cv2.cvtColor(px.reshape(h, w, 2), code)


def pair_frames(
    depth: list[OniFrameRef], color: list[OniFrameRef], max_skew_us: float
) -> list[tuple[OniFrameRef, OniFrameRef]]:
    """Pair each depth frame with the nearest color frame within ``max_skew_us``.

    Each color frame is used once; pairs come out in depth order. Recordings of a device with
    depth/color sync on have equal stamps; without it, the nearest frame within the skew wins.
    """
    if not depth or not color:
        return []
    c_ts = np.array([c.timestamp_us for c in color], dtype=np.int64)
    order = np.argsort(c_ts, kind="stable")
    c_sorted = c_ts[order]
    used: set[int] = set()
    pairs: list[tuple[OniFrameRef, OniFrameRef]] = []
    for d in sorted(depth, key=lambda f: (f.timestamp_us, f.frame_id)):
        j = int(np.searchsorted(c_sorted, d.timestamp_us))
        best: int | None = None
        for k in (j - 1, j):
            if 0 <= k < len(c_sorted):
                dt = abs(int(c_sorted[k]) - d.timestamp_us)
                ok = dt <= max_skew_us and int(order[k]) not in used
                if ok and (best is None or dt < abs(int(c_sorted[best]) - d.timestamp_us)):
                    best = k
        if best is not None:
            used.add(int(order[best]))
            pairs.append((d, color[int(order[best])]))
    return pairs
