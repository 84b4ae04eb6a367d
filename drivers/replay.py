"""Replay recorded RGB-D sequences: TUM RGB-D folders, this project's recordings, ROS bags
(ROS 1 ``.bag``, rosbag2 folders, ``.mcap`` and ``.db3`` files)."""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from wheelchair_perception.plumbing import ros2msgs
from wheelchair_perception.schemas.frames import CameraIntrinsics, CameraMount, RgbdFrame
from wheelchair_perception.schemas.images import ImageHeaderError, check_image_pixels

from .base import RgbdSource
from .errors import DeviceNotFound, DriverError, EndOfStream

log = logging.getLogger(__name__)

# TUM RGB-D's Freiburg 1 camera, used when a TUM folder carries no intrinsics.json; its depth
# PNGs are scaled by 5000 per metre.
TUM_FR1 = CameraIntrinsics(
    fx=517.3, fy=516.5, cx=318.6, cy=255.3, width=640, height=480, depth_scale=5000.0
)
MAX_ASSOCIATION_DT_S = 0.02


@dataclass(frozen=True)
class RecordedPair:
    """One associated color/depth pair of a recording."""

    stamp_s: float
    color_path: Path
    depth_path: Path


def read_tum_list(path: Path) -> list[tuple[float, str]]:
    """Parse a TUM ``rgb.txt``/``depth.txt``: ``timestamp filename`` lines, ``#`` comments."""
    out: list[tuple[float, str]] = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) < 2:
            raise DriverError(f"{path}:{n}: expected 'timestamp filename', got {line!r}")
        try:
            out.append((float(parts[0]), parts[1]))
        except ValueError:
            raise DriverError(f"{path}:{n}: bad timestamp {parts[0]!r}") from None
    return out


def associate(
    rgb: list[tuple[float, str]],
    depth: list[tuple[float, str]],
    max_dt_s: float = MAX_ASSOCIATION_DT_S,
) -> list[tuple[float, str, str]]:
    """Pair each color image with the nearest unused depth image within ``max_dt_s``.

    Greedy by smallest time difference, as TUM's ``associate.py`` does.
    """
    if not rgb or not depth:
        return []
    d_stamps = np.array([t for t, _ in depth])
    candidates: list[tuple[float, int, int]] = []
    for i, (t, _) in enumerate(rgb):
        j = int(np.searchsorted(d_stamps, t))
        for k in (j - 1, j, j + 1):
            if 0 <= k < len(depth) and abs(d_stamps[k] - t) <= max_dt_s:
                candidates.append((abs(d_stamps[k] - t), i, k))
    candidates.sort()
    used_r: set[int] = set()
    used_d: set[int] = set()
    pairs: list[tuple[float, str, str]] = []
    for _, i, k in candidates:
        if i in used_r or k in used_d:
            continue
        used_r.add(i)
        used_d.add(k)
        pairs.append((rgb[i][0], rgb[i][1], depth[k][1]))
    pairs.sort()
    return pairs


def load_intrinsics(path: Path) -> CameraIntrinsics:
    """Read ``intrinsics.json`` (``fx, fy, cx, cy, width, height, depth_scale``)."""
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise DriverError(f"{path}: cannot read intrinsics ({exc})") from None
    want = {"fx", "fy", "cx", "cy", "width", "height", "depth_scale"}
    if not isinstance(data, dict) or set(data) != want:
        got = sorted(data) if isinstance(data, dict) else type(data).__name__
        raise DriverError(f"{path}: expected keys {sorted(want)}, got {got}")
    return CameraIntrinsics(**data)


#: The most memory --preload may use (decoded color + depth).
PRELOAD_MAX_BYTES = 4 * 2**30
#: Unreadable pairs in a row after which the replay stops (fewer when the recording is shorter:
#: a recording none of whose pairs can be read stops after one pass).
MAX_CONSECUTIVE_UNREADABLE = 100
#: At most one log line per this many seconds about skipped pairs (the rest are counted).
SKIP_LOG_INTERVAL_S = 10.0


class UnreadableRecording(EndOfStream):
    """The replay stopped: too many image pairs in a row could not be read.

    An :class:`EndOfStream` (the publisher stops reading, instead of retrying the same pair
    forever), but a failure: ``ReplaySource.failure`` keeps the reason and ``perception capture
    replay`` exits with status 2.
    """


class ReplaySource(RgbdSource):
    """Frames from a recording on disk: a TUM RGB-D folder or a ROS 1/2 bag.

    Args:
        path: a folder with ``rgb.txt`` and ``depth.txt`` (TUM layout, as written by
            ``perception capture synthetic --record`` and ``perception record``), or a bag.
        realtime: sleep to reproduce the recorded timing (scaled by ``speed``); otherwise
            as fast as possible.
        loop: start again at the end instead of raising EndOfStream.
        robot: robot id put in the frames.
        preload: decode every image of a TUM folder when connecting and replay from memory
            (at most ``PRELOAD_MAX_BYTES``); a DriverError names the size when it is larger.
        max_consecutive_unreadable: stop (:class:`UnreadableRecording`) after this many
            unreadable pairs in a row, or after every pair of a shorter recording.
        depth_scale: depth units per metre of the published frames: a TUM folder's depth (at
            its ``intrinsics.json`` scale, TUM's 5000 without one) is converted to it, so that
            replayed frames carry millimetres as the cameras deliver them; None keeps the
            recording's scale. Bags are read into millimetres.

    An unreadable pair (missing, corrupt or oversized image, 8-bit depth, sizes that differ) is
    skipped and counted in ``skipped``, with one log line per ``SKIP_LOG_INTERVAL_S``.
    """

    def __init__(
        self,
        path: Path | str,
        *,
        realtime: bool = True,
        speed: float = 1.0,
        loop: bool = False,
        robot: str = "jiaolong",
        preload: bool = False,
        depth_scale: float | None = 1000.0,
        max_consecutive_unreadable: int = MAX_CONSECUTIVE_UNREADABLE,
    ) -> None:
        if max_consecutive_unreadable < 1:
            raise ValueError("max_consecutive_unreadable must be at least 1")
        self.path = Path(path)
        self.preload = preload
        self.depth_scale = depth_scale
        self._file_scale = 0.0  # the TUM folder's depth scale (known once connected)
        self.max_consecutive_unreadable = max_consecutive_unreadable
        #: Unreadable pairs skipped so far (every pass counts).
        self.skipped = 0
        #: Bag messages that could not be decoded, by message type (skipped when opening).
        self.bad_messages: dict[str, int] = {}
        #: Why the replay stopped early, when it did (None otherwise).
        self.failure: str | None = None
        self._consecutive_bad = 0
        self._skip_logged_s = -float("inf")
        self._skip_suppressed = 0
        self._cache: list[tuple[np.ndarray, np.ndarray]] | None = None
        self.realtime = realtime
        self.speed = speed
        self.loop = loop
        self.robot = robot
        self.intrinsics: CameraIntrinsics | None = None
        self.mount: CameraMount | None = None
        self._pairs: list[RecordedPair] = []
        self._bag: _BagFrames | None = None
        self._i = 0
        self._seq = 0
        self._t0_wall = 0.0
        self._t0_rec = 0.0
        self._rate_hz: float | None = None

    @property
    def rate_hz(self) -> float | None:
        """The recorded frame rate (known once connected)."""
        return self._rate_hz

    def __len__(self) -> int:
        return len(self._pairs) if self._bag is None else len(self._bag)

    def connect(self) -> None:
        if not self.path.exists():
            raise DeviceNotFound(f"recording {self.path} does not exist")
        if self.path.is_dir() and (self.path / "rgb.txt").exists():
            self._open_tum()
        elif self.path.suffix in BAG_SUFFIXES or (self.path / "metadata.yaml").exists():
            self._bag = _BagFrames(self.path)
            self.mount = self._bag.mount
            self.bad_messages = dict(self._bag.bad)
        else:
            raise DeviceNotFound(
                f"{self.path}: not a TUM folder (rgb.txt + depth.txt) nor a ROS bag "
                "(.bag, .mcap, .db3 or a rosbag2 folder with metadata.yaml)"
            )
        if self.preload:
            self._preload()
        self._i = 0
        self._t0_wall = time.monotonic()
        log.info("event=replay_open path=%s frames=%d", self.path, len(self))

    def _preload(self) -> None:
        if not self._pairs:
            raise DriverError(f"{self.path}: --preload works on TUM folders, not bags")
        t = time.monotonic()
        cache: list[tuple[np.ndarray, np.ndarray]] = []
        pairs: list[RecordedPair] = []
        need = 0
        for pair in self._pairs:
            loaded = self._try_pair(pair)
            if loaded is None:
                continue
            if not cache:
                # The first readable pair sizes them all (every pair has the intrinsics' size).
                need = len(self._pairs) * (loaded[0].nbytes + loaded[1].nbytes)
                if need > PRELOAD_MAX_BYTES:
                    raise DriverError(
                        f"{self.path}: preloading {len(self._pairs)} frames needs "
                        f"{need / 2**30:.1f} GiB, more than {PRELOAD_MAX_BYTES / 2**30:.0f} GiB"
                    )
            cache.append(loaded)
            pairs.append(pair)
        # Only the readable pairs are replayed: the skipped ones were counted once, here.
        self._pairs = pairs
        self._cache = cache
        log.info(
            "event=replay_preloaded frames=%d skipped=%d mib=%.0f s=%.1f",
            len(self._cache),
            self.skipped,
            need / 2**20,
            time.monotonic() - t,
        )

    def _open_tum(self) -> None:
        rgb = read_tum_list(self.path / "rgb.txt")
        depth_txt = self.path / "depth.txt"
        if not depth_txt.exists():
            raise DeviceNotFound(f"{self.path}: no depth.txt")
        pairs = associate(rgb, read_tum_list(depth_txt))
        if not pairs:
            raise DriverError(f"{self.path}: no color/depth pair within {MAX_ASSOCIATION_DT_S}s")
        self._pairs = [RecordedPair(t, self.path / c, self.path / d) for t, c, d in pairs]
        k_path = self.path / "intrinsics.json"
        self.intrinsics = load_intrinsics(k_path) if k_path.exists() else TUM_FR1
        self._file_scale = self.intrinsics.depth_scale
        if self.depth_scale is not None:
            self.intrinsics = self.intrinsics.model_copy(update={"depth_scale": self.depth_scale})
        m_path = self.path / "mount.json"
        if m_path.exists():
            self.mount = CameraMount(**json.loads(m_path.read_text()))
        self._t0_rec = self._pairs[0].stamp_s
        span = self._pairs[-1].stamp_s - self._pairs[0].stamp_s
        if len(self._pairs) > 1 and span > 0:
            self._rate_hz = (len(self._pairs) - 1) / span

    def disconnect(self) -> None:
        self._cache = None
        self._pairs = []
        self._bag = None

    def _pace(self, stamp_s: float) -> None:
        if not self.realtime:
            return
        due = self._t0_wall + (stamp_s - self._t0_rec) / self.speed
        delay = due - time.monotonic()
        if delay > 0:
            time.sleep(delay)

    def read(self) -> RgbdFrame:
        n = len(self)
        if n == 0:
            if self.failure is not None:
                raise UnreadableRecording(self.failure)
            raise DriverError("replay source is not connected")
        while True:
            if self._i >= n:
                if not self.loop:
                    raise EndOfStream(
                        f"end of {self.path} after {n} pairs ({self.skipped} unreadable skipped)"
                    )
                self._i = 0
                self._t0_wall = time.monotonic()
            if self._bag is not None:
                stamp_s, color, depth, bag_intr = self._bag.frame(self._i)
                intr: CameraIntrinsics | None = bag_intr
                self._t0_rec = self._t0_rec or stamp_s
                break
            pair = self._pairs[self._i]
            stamp_s = pair.stamp_s
            intr = self.intrinsics
            if self._cache:
                color, depth = self._cache[self._i]
                break
            loaded = self._try_pair(pair)
            if loaded is not None:
                color, depth = loaded
                break
            # Skip it: retrying the same pair would never deliver a frame.
            self._i += 1
        assert intr is not None
        self._i += 1
        self._pace(stamp_s)
        frame = RgbdFrame.from_arrays(
            color,
            depth,
            intr,
            seq=self._seq,
            stamp_ns=time.time_ns(),
            robot=self.robot,
            mount=self.mount,
        )
        self._seq += 1
        return frame

    def _try_pair(self, pair: RecordedPair) -> tuple[np.ndarray, np.ndarray] | None:
        """Load a pair; on failure count it, log (rate-limited) and return None.

        Raises:
            UnreadableRecording: ``max_consecutive_unreadable`` failures in a row, or every pair
                of a shorter recording.
        """
        try:
            loaded = self._load_pair(pair)
        except DriverError as exc:
            self._skip(str(exc))
            return None
        self._consecutive_bad = 0
        return loaded

    def _skip(self, reason: str) -> None:
        self.skipped += 1
        self._consecutive_bad += 1
        now = time.monotonic()
        if now - self._skip_logged_s >= SKIP_LOG_INTERVAL_S:
            log.warning(
                "event=replay_pair_skipped error=%r skipped=%d suppressed=%d",
                reason,
                self.skipped,
                self._skip_suppressed,
            )
            self._skip_logged_s = now
            self._skip_suppressed = 0
        else:
            self._skip_suppressed += 1
        limit = min(self.max_consecutive_unreadable, max(len(self._pairs), 1))
        if self._consecutive_bad >= limit:
            whole = limit == len(self._pairs)
            what = (
                f"none of its {limit} image pairs is readable"
                if whole
                else f"{self._consecutive_bad} image pairs in a row are unreadable"
            )
            self.failure = f"{self.path}: {what} (last: {reason})"
            log.error("event=replay_unreadable reason=%r skipped=%d", self.failure, self.skipped)
            raise UnreadableRecording(self.failure)

    def _load_pair(self, pair: RecordedPair) -> tuple[np.ndarray, np.ndarray]:
        for path in (pair.color_path, pair.depth_path):
            try:
                # The header before decoding: a small PNG can claim a size that exhausts memory.
                check_image_pixels(path)
            except (ImageHeaderError, OSError) as exc:
                raise DriverError(f"{path}: unreadable image ({exc})") from None
        color = cv2.imread(str(pair.color_path), cv2.IMREAD_COLOR)
        if color is None:
            raise DriverError(f"{pair.color_path}: unreadable color image")
        depth = cv2.imread(str(pair.depth_path), cv2.IMREAD_UNCHANGED)
        if depth is None:
            raise DriverError(f"{pair.depth_path}: unreadable depth image")
        if depth.dtype != np.uint16 or depth.ndim != 2:
            raise DriverError(f"{pair.depth_path}: depth must be a 16-bit single-channel PNG")
        if color.shape[:2] != depth.shape:
            raise DriverError(f"{pair.color_path}: color {color.shape[:2]} != depth {depth.shape}")
        return color, _rescale_depth(depth, self._file_scale, self.depth_scale)


def _rescale_depth(depth: np.ndarray, from_scale: float, to_scale: float | None) -> np.ndarray:
    """uint16 depth at ``from_scale`` units per metre → at ``to_scale`` (rounded; 0 stays no
    reading, and so does a value out of the uint16 range or rounded to 0)."""
    if to_scale is None or from_scale == to_scale:
        return depth
    units = depth.astype(np.float32) * np.float32(to_scale / from_scale) + np.float32(0.5)
    units[(depth == 0) | (units >= 65535.5)] = 0.0
    return units.astype(np.uint16)


#: rosbag2 storage files read directly (no metadata.yaml beside them).
BAG_SUFFIXES = (".bag", ".mcap", ".db3")


class _BagFrames:
    """Color/depth pairs of a ROS 1 or ROS 2 bag (``sensor_msgs/Image`` + ``CameraInfo``).

    A rosbag2 folder, its ``.mcap`` or ``.db3`` file alone, or a ROS 1 ``.bag``. Colour images
    (``rgb8``/``bgr8``) and depth images (``16UC1`` mm, ``32FC1`` m) are told apart by their
    encoding and paired by header stamp; the first valid CameraInfo gives the intrinsics, a
    ``/tf_static`` ``base_link`` → camera-frame transform the mount (as ``perception record
    --format mcap`` writes it). Every pair is decoded into memory (at most
    ``PRELOAD_MAX_BYTES``); messages that cannot be decoded are skipped and counted in ``bad``.
    """

    def __init__(self, path: Path) -> None:
        from rosbags.highlevel import AnyReader, AnyReaderError  # lazy: only bag users pay

        self._frames: list[tuple[float, np.ndarray, np.ndarray]] = []
        self.intrinsics: CameraIntrinsics | None = None
        self.mount: CameraMount | None = None
        #: Messages skipped, by kind.
        self.bad: dict[str, int] = {}
        colors: list[tuple[float, np.ndarray]] = []
        depths: list[tuple[float, np.ndarray]] = []
        tfs: list[Any] = []
        frame_ids: set[str] = set()
        size = 0
        try:
            with AnyReader([path], default_typestore=ros2msgs.typestore()) as reader:
                for conn, _t, raw in reader.messages():
                    kind = conn.msgtype.rsplit("/", 1)[-1]
                    if kind not in ("Image", "CameraInfo", "TFMessage"):
                        continue
                    try:
                        msg: Any = reader.deserialize(raw, conn.msgtype)
                        if kind == "TFMessage":
                            tfs.append(msg)
                        elif kind == "CameraInfo":
                            if self.intrinsics is None:
                                self.intrinsics = ros2msgs.intrinsics_of(msg)
                        elif msg.encoding in ros2msgs.COLOR_ENCODINGS:
                            colors.append(
                                (ros2msgs.stamp_of(msg.header) / 1e9, ros2msgs.color_bgr(msg))
                            )
                            frame_ids.add(str(msg.header.frame_id))
                            size += colors[-1][1].nbytes
                        else:
                            depths.append(
                                (ros2msgs.stamp_of(msg.header) / 1e9, ros2msgs.depth_units(msg))
                            )
                            size += depths[-1][1].nbytes
                    except (AnyReaderError, ros2msgs.Ros2MessageError) as exc:
                        self.bad[kind] = self.bad.get(kind, 0) + 1
                        log.warning(
                            "event=bag_message_skipped topic=%s error=%r", conn.topic, str(exc)
                        )
                    if size > PRELOAD_MAX_BYTES:
                        raise DriverError(
                            f"{path}: its images need more than "
                            f"{PRELOAD_MAX_BYTES / 2**30:.0f} GiB (a bag replays from memory)"
                        )
        except AnyReaderError as exc:
            raise DriverError(f"{path}: cannot read the bag ({exc})") from None
        self._pair(path, colors, depths)
        self._mount(tfs, frame_ids)

    def _pair(
        self,
        path: Path,
        colors: list[tuple[float, np.ndarray]],
        depths: list[tuple[float, np.ndarray]],
    ) -> None:
        pairs = associate(
            [(t, str(i)) for i, (t, _) in enumerate(colors)],
            [(t, str(i)) for i, (t, _) in enumerate(depths)],
        )
        if not pairs:
            raise DriverError(f"{path}: no associated color/depth image pairs")
        for t, ci, di in pairs:
            color, depth = colors[int(ci)][1], depths[int(di)][1]
            if color.shape[:2] != depth.shape:
                self.bad["size_mismatch"] = self.bad.get("size_mismatch", 0) + 1
                continue
            self._frames.append((t, color, depth))
        if not self._frames:
            raise DriverError(f"{path}: no color/depth pair of the same size")
        h, w = self._frames[0][2].shape
        if self.intrinsics is None or (self.intrinsics.height, self.intrinsics.width) != (h, w):
            self.intrinsics = CameraIntrinsics.kinect_v1(w, h)
            log.warning("event=bag_no_camera_info path=%s using=kinect_v1", path)
        self._frames = [f for f in self._frames if f[2].shape == (h, w)]

    def _mount(self, tfs: list[Any], frame_ids: set[str]) -> None:
        """The mount from the first base_link → colour-frame transform, when there is one."""
        for msg in tfs:
            for child in sorted(frame_ids):
                try:
                    mount = ros2msgs.mount_of(msg, "base_link", child)
                except ros2msgs.Ros2MessageError as exc:
                    log.warning("event=bag_tf_not_a_mount error=%r", str(exc))
                    continue
                if mount is not None:
                    self.mount = mount
                    return

    def __len__(self) -> int:
        return len(self._frames)

    def frame(self, i: int) -> tuple[float, np.ndarray, np.ndarray, CameraIntrinsics]:
        t, color, depth = self._frames[i]
        assert self.intrinsics is not None
        return t, color, depth, self.intrinsics
