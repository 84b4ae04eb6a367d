"""``perception capture ros2``: frames from a ROS 2 camera driver, through zenoh-bridge-ros2dds.

A ROS 2 RGB-D driver (RealSense, Astra, Kinect, ``openni2_camera``…) publishes a colour
``sensor_msgs/Image`` (``rgb8``/``bgr8``), a registered depth Image (``16UC1`` in millimetres or
``32FC1`` in metres, REP 118) and a ``CameraInfo``. zenoh-bridge-ros2dds routes each topic on a
Zenoh key (``plumbing.ros2msgs.topic_key``: the name without its leading ``/``, behind the
bridge's namespace), the payload the CDR bytes. This source subscribes to the three, pairs colour
and depth by header stamp (the nearest depth within half a frame period of the colour image; the
period is measured from the colour stamps) and yields RgbdFrames stamped with the colour image's
header stamp, depth as uint16 at ``depth_scale`` units per metre, the intrinsics of the latest
CameraInfo (its ``k``; the depth must already be registered to the colour image, as the
``aligned_depth_to_color`` / ``depth_registered`` topics are).

Bad messages (not CDR, an unsupported encoding, sizes that disagree with each other or with the
CameraInfo) are counted in ``bad.counts`` and logged once per kind per interval; they never stop
the capture. A colour image whose depth never came (or the reverse) is counted as ``unpaired``.
"""

from __future__ import annotations

import argparse
import collections
import itertools
import logging
import statistics
import sys
import threading
import time
from typing import Any

import numpy as np
from wheelchair_perception.plumbing.logs import BadInputLog
from wheelchair_perception.plumbing.reach import watch_reach
from wheelchair_perception.plumbing.ros2msgs import (
    CAMERA_INFO,
    IMAGE,
    Ros2MessageError,
    color_bgr,
    depth_units,
    deserialize,
    intrinsics_of,
    stamp_of,
    topic_key,
)
from wheelchair_perception.schemas.frames import CameraIntrinsics, CameraMount, RgbdFrame

from .base import RgbdSource
from .errors import DeviceNotFound, DriverError, EndOfStream

log = logging.getLogger(__name__)

#: Frame period assumed until two colour stamps have been seen, s (30 Hz).
DEFAULT_PERIOD_S = 1.0 / 30.0
#: Messages kept per stream while waiting for their partner (older ones are dropped, counted).
MAX_PENDING = 8
STREAMS = ("color", "depth", "info")


class Ros2Source(RgbdSource):
    """RgbdFrames from three ROS 2 topics on Zenoh (the zenoh-bridge-ros2dds layout).

    Args:
        session: an open Zenoh session (subscribed to in ``connect``).
        color_topic, depth_topic, info_topic: ROS 2 topic names.
        namespace: the namespace configured on zenoh-bridge-ros2dds (``/`` = none).
        robot: robot id put in the frames.
        mount: the camera's mount on the chair, put in every frame.
        depth_scale: depth units per metre of the published frames (1000 = millimetres).
        max_dt_s: the pairing window; default half the measured colour frame period.
        read_timeout_s: ``read`` raises DriverError, naming what is missing, when no frame
            could be made for this long (the publisher logs it and reads again).
        stop: when set, ``read`` ends with EndOfStream (a clean shutdown while waiting).
    """

    def __init__(
        self,
        session: Any,
        *,
        color_topic: str,
        depth_topic: str,
        info_topic: str,
        namespace: str = "/",
        robot: str = "jiaolong",
        mount: CameraMount | None = None,
        depth_scale: float = 1000.0,
        max_dt_s: float | None = None,
        read_timeout_s: float = 5.0,
        stop: threading.Event | None = None,
    ) -> None:
        self.session = session
        self.topics = {"color": color_topic, "depth": depth_topic, "info": info_topic}
        self.namespace = namespace
        self.robot = robot
        self.mount = mount
        self.depth_scale = depth_scale
        self.max_dt_s = max_dt_s
        self.read_timeout_s = read_timeout_s
        self.stop = stop or threading.Event()
        self.bad = BadInputLog(log)
        #: Colour or depth images dropped without a partner.
        self.unpaired = 0
        #: Messages dropped undecoded because ``read`` fell behind (latest wins).
        self.dropped = 0
        self.intrinsics: CameraIntrinsics | None = None
        self._raw: dict[str, collections.deque[bytes]] = {
            s: collections.deque(maxlen=MAX_PENDING) for s in STREAMS
        }
        self._received = dict.fromkeys(STREAMS, 0)
        self._cond = threading.Condition()
        self._colors: list[tuple[int, np.ndarray]] = []
        self._depths: list[tuple[int, np.ndarray]] = []
        self._color_stamps: collections.deque[int] = collections.deque(maxlen=16)
        self._subs: list[Any] = []
        self._seq = 0

    def keys(self) -> dict[str, str]:
        """The Zenoh key of each stream.

        Raises:
            ValueError: a topic or the namespace is not a ROS 2 name.
        """
        return {s: topic_key(t, self.namespace) for s, t in self.topics.items()}

    def connect(self) -> None:
        try:
            stream_keys = self.keys()
        except ValueError as exc:
            raise DeviceNotFound(str(exc)) from None
        for stream, key in stream_keys.items():
            self._subs.append(self.session.declare_subscriber(key, self._callback(stream)))
        log.info("event=ros2_subscribed %s", " ".join(f"{s}={k}" for s, k in stream_keys.items()))

    def disconnect(self) -> None:
        for s in self._subs:
            s.undeclare()
        self._subs = []

    def _callback(self, stream: str) -> Any:
        def cb(sample: Any) -> None:
            self.push(stream, bytes(sample.payload.to_bytes()))

        return cb

    def push(self, stream: str, payload: bytes) -> None:
        """Queue one message of ``stream`` (the Zenoh callback; never blocks, never decodes)."""
        with self._cond:
            self._received[stream] += 1
            if len(self._raw[stream]) == MAX_PENDING:
                self.dropped += 1  # the reader is behind: the oldest message goes
            self._raw[stream].append(payload)
            self._cond.notify_all()

    @property
    def rate_hz(self) -> float | None:
        period = self._period_s(None)
        return 1.0 / period if period else None

    def _period_s(self, default: float | None = DEFAULT_PERIOD_S) -> float | None:
        """The median colour frame period, s (``default`` until two stamps are known)."""
        s = list(self._color_stamps)
        diffs = [b - a for a, b in itertools.pairwise(s) if b > a]
        return statistics.median(diffs) / 1e9 if diffs else default

    def read(self) -> RgbdFrame:
        deadline = time.monotonic() + self.read_timeout_s
        while True:
            if self.stop.is_set():
                raise EndOfStream("stopped")
            with self._cond:
                raw = {s: list(q) for s, q in self._raw.items()}
                for q in self._raw.values():
                    q.clear()
            for stream in ("info", "color", "depth"):  # CameraInfo first: images need its size
                for payload in raw[stream]:
                    self._decode(stream, payload)
            frame = self._pair()
            if frame is not None:
                return frame
            left = deadline - time.monotonic()
            if left <= 0:
                raise DriverError(self._missing())
            with self._cond:
                if not any(self._raw.values()):
                    self._cond.wait(min(left, 0.1))

    def _decode(self, stream: str, payload: bytes) -> None:
        """Decode one message into the pending lists; bad input is counted, never raised."""
        try:
            if stream == "info":
                self.intrinsics = intrinsics_of(deserialize(payload, CAMERA_INFO), self.depth_scale)
                return
            msg = deserialize(payload, IMAGE)
            stamp = stamp_of(msg.header)
            if stream == "color":
                self._colors.append((stamp, color_bgr(msg)))
                self._color_stamps.append(stamp)
            else:
                self._depths.append((stamp, depth_units(msg, self.depth_scale)))
        except Ros2MessageError as exc:
            self.bad.report(f"{stream}.malformed", exc, topic=self.topics[stream])
            return
        for pending in (self._colors, self._depths):
            pending.sort(key=lambda item: item[0])
            while len(pending) > MAX_PENDING:
                pending.pop(0)
                self.unpaired += 1

    def _pair(self) -> RgbdFrame | None:
        """The oldest colour image with its nearest depth within the window, as a frame."""
        window_ns = (self.max_dt_s or (self._period_s() or DEFAULT_PERIOD_S) / 2.0) * 1e9
        while self._colors and self.intrinsics is not None:
            tc, color = self._colors[0]
            # Depths too old for this colour image are too old for every later one.
            while self._depths and self._depths[0][0] < tc - window_ns:
                self._depths.pop(0)
                self.unpaired += 1
            if not self._depths:
                return None
            j = min(range(len(self._depths)), key=lambda k: abs(self._depths[k][0] - tc))
            if abs(self._depths[j][0] - tc) > window_ns:
                if self._depths[-1][0] > tc + window_ns:
                    self._colors.pop(0)  # its depth is not coming: later ones are newer
                    self.unpaired += 1
                    continue
                return None
            depth = self._depths[j][1]
            del self._colors[0]
            del self._depths[: j + 1]
            self.unpaired += j  # older depths skipped over: none is nearer any later colour
            frame = self._frame(tc, color, depth)
            if frame is not None:
                return frame
        return None

    def _frame(self, stamp_ns: int, color: np.ndarray, depth: np.ndarray) -> RgbdFrame | None:
        intr = self.intrinsics
        assert intr is not None
        size = (intr.height, intr.width)
        if color.shape[:2] != size or depth.shape != size:
            self.bad.report(
                "size_mismatch",
                f"colour {color.shape[1]}x{color.shape[0]}, depth {depth.shape[1]}x"
                f"{depth.shape[0]}, CameraInfo {intr.width}x{intr.height} (depth must be "
                "registered to colour)",
            )
            return None
        frame = RgbdFrame.from_arrays(
            color,
            depth,
            intr,
            seq=self._seq,
            stamp_ns=stamp_ns,
            robot=self.robot,
            mount=self.mount,
        )
        self._seq += 1
        return frame

    def _missing(self) -> str:
        """Why no frame could be made: the first missing piece, with the received counts."""
        got = ", ".join(f"{s} {self._received[s]}" for s in STREAMS)
        if not self._received["color"] or not self._received["depth"]:
            stream = "color" if not self._received["color"] else "depth"
            why = f"no image on {self.topics[stream]}"
        elif self.intrinsics is None:
            why = f"no valid CameraInfo on {self.topics['info']}"
        else:
            why = "no colour and depth images paired by stamp"
        return (
            f"{why} in {self.read_timeout_s:g} s (messages received: {got}; bad: {self.bad.counts})"
        )


def capture(args: argparse.Namespace, mount: CameraMount | None) -> int:
    """``perception capture ros2``: subscribe, pair, publish until interrupted or ``--frames``.

    Returns:
        0; 2 when a topic name is invalid.
    """
    from wheelchair_perception.plumbing.bus import open_session
    from wheelchair_perception.plumbing.children import install_stop_handlers

    from .publish import FrameEncoding, run_publisher

    stop = threading.Event()
    install_stop_handlers(stop)
    source = Ros2Source(
        None,
        color_topic=args.color,
        depth_topic=args.depth,
        info_topic=args.info,
        namespace=args.namespace,
        robot=args.robot,
        mount=mount,
        max_dt_s=args.max_dt_ms / 1000.0 if args.max_dt_ms else None,
        read_timeout_s=args.read_timeout,
        stop=stop,
    )
    try:
        source.keys()
    except ValueError as exc:  # before Zenoh opens: a usage error
        print(f"perception capture ros2: error: {exc}", file=sys.stderr)
        return 2
    source.session = open_session(args)
    watch_reach(source.session, args, "perception capture ros2")
    try:
        with source:
            n = run_publisher(
                source.session,
                source,
                robot=args.robot,
                rate_hz=None,  # the camera paces
                stop=stop,
                max_frames=args.frames,
                encoding=FrameEncoding.from_args(args),
            )
    finally:
        source.session.close()
    log.info(
        "event=capture_done frames=%d unpaired=%d dropped=%d bad=%s",
        n,
        source.unpaired,
        source.dropped,
        source.bad.counts,
    )
    return 0
