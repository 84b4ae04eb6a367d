"""``perception ros-bridge``: the detections, and optionally the frames, as ROS 2 messages.

Subscribes to ``…/perception/detections`` (and with ``--frames`` to ``…/camera/rgbd``) and
republishes each message CDR-encoded on the Zenoh key that zenoh-bridge-ros2dds maps to a ROS 2
topic (``plumbing.ros2msgs.topic_key``): a ROS 2 node behind that bridge (RViz, Foxglove, Nav2)
subscribes with no code of ours. Topics (defaults; ``--namespace`` is the ROS bridge's own):

- ``/wheelchair/perception/detections3d``: ``vision_msgs/Detection3DArray``, ``camera_optical``;
- ``/wheelchair/perception/detections3d_base``: the same in ``base_link``, for the detections
  with a base-frame position (the frame carried a camera mount); ``--base-topic ''`` turns it off;
- with ``--frames``: ``/wheelchair/camera/color/image_raw`` (``bgr8``),
  ``/wheelchair/camera/depth_registered/image_raw`` (``16UC1`` mm, ``32FC1`` m when the frame's
  depth scale is not millimetres) and a ``camera_info`` beside each.

Zenoh callbacks only queue the payloads; one thread decodes, converts and publishes. Detection
sets wait in a bounded queue (an overflow is counted), frames are latest-wins (a frame replaced
before it was sent is counted as dropped). Malformed and future-stamped messages are counted and
logged once per kind per interval, never fatal.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import logging
import queue
import sys
import threading
import time
from typing import Any

from wheelchair_perception.plumbing.bus import open_session
from wheelchair_perception.plumbing.children import install_stop_handlers
from wheelchair_perception.plumbing.logs import BadInputLog, setup_logging
from wheelchair_perception.plumbing.reach import watch_reach
from wheelchair_perception.plumbing.ros2msgs import (
    CAMERA_INFO,
    DETECTION3D_ARRAY,
    IMAGE,
    camera_info_msg,
    image_msg,
    serialize,
    topic_key,
)
from wheelchair_perception.schemas import keys
from wheelchair_perception.schemas.detections import DetectionSet
from wheelchair_perception.schemas.frames import RgbdFrame
from wheelchair_perception.schemas.wire import (
    DEFAULT_FUTURE_TOLERANCE_S,
    StampError,
    WireError,
    check_stamp,
    decode,
)

from ..tools.common import tool_parser
from . import msgs

log = logging.getLogger(__name__)

#: Detection sets waiting for the publishing thread before new ones are dropped (counted).
SET_QUEUE = 64


class Ros2Bridge:
    """Republishes DetectionSets (and RgbdFrames) as CDR ROS 2 messages on one Zenoh session.

    Args:
        session: an open Zenoh session.
        robot: robot id of the keys subscribed to.
        namespace: the namespace configured on zenoh-bridge-ros2dds (``/`` = none).
        detections_topic: topic of the camera-frame Detection3DArray.
        base_topic: topic of the base-frame Detection3DArray; empty = not published.
        frames: also publish the colour and depth images and their CameraInfo.
        frame_id: the camera frame's name in the headers (default: the messages' own).
        future_tolerance_s: refuse messages stamped further than this ahead of this host.
    """

    def __init__(
        self,
        session: Any,
        *,
        robot: str = keys.DEFAULT_ROBOT,
        namespace: str = "/",
        detections_topic: str = msgs.DETECTIONS_TOPIC,
        base_topic: str = msgs.BASE_DETECTIONS_TOPIC,
        frames: bool = False,
        color_topic: str = msgs.COLOR_TOPIC,
        depth_topic: str = msgs.DEPTH_TOPIC,
        frame_id: str | None = None,
        future_tolerance_s: float = DEFAULT_FUTURE_TOLERANCE_S,
    ) -> None:
        self.session = session
        self.robot = robot
        self.frame_id = frame_id
        self.future_tolerance_s = future_tolerance_s
        self.bad = BadInputLog(log)
        #: Published: detection sets, frames; detections left out (no 3D box), per frame.
        self.sets_out = 0
        self.frames_out = 0
        self.no_box = 0
        self.no_base = 0
        self.frames_dropped = 0
        self._keys: dict[str, str] = {"detections": topic_key(detections_topic, namespace)}
        if base_topic:
            self._keys["base"] = topic_key(base_topic, namespace)
        if frames:
            self._keys["color"] = topic_key(color_topic, namespace)
            self._keys["color_info"] = topic_key(_info_topic(color_topic), namespace)
            self._keys["depth"] = topic_key(depth_topic, namespace)
            self._keys["depth_info"] = topic_key(_info_topic(depth_topic), namespace)
        self.frames = frames
        self._sets: queue.Queue[bytes] = queue.Queue(maxsize=SET_QUEUE)
        self._frame: collections.deque[bytes] = collections.deque(maxlen=1)
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._pubs: dict[str, Any] = {}
        self._subs: list[Any] = []
        self._token: Any = None
        self._thread: threading.Thread | None = None

    @property
    def keys(self) -> dict[str, str]:
        """The Zenoh key of each output stream."""
        return dict(self._keys)

    def start(self) -> None:
        """Declare the publishers, the subscribers and the liveliness token; start the thread."""
        self._pubs = {name: self.session.declare_publisher(k) for name, k in self._keys.items()}
        self._thread = threading.Thread(target=self._run, name="ros2-bridge", daemon=True)
        self._thread.start()
        self._subs.append(
            self.session.declare_subscriber(keys.detections(self.robot), self._on_set)
        )
        if self.frames:
            self._subs.append(
                self.session.declare_subscriber(keys.camera_rgbd(self.robot), self._on_frame)
            )
        self._token = self.session.liveliness().declare_token(keys.alive(self.robot, "ros-bridge"))
        log.info("event=ros_bridge_started keys=%s", ",".join(self._keys.values()))

    def close(self) -> None:
        """Undeclare everything and stop the thread (what is queued is not sent)."""
        for s in self._subs:
            s.undeclare()
        self._subs = []
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=10.0)
        for p in self._pubs.values():
            p.undeclare()
        self._pubs = {}
        if self._token is not None:
            self._token.undeclare()
            self._token = None

    # Zenoh threads: queue only.
    def _on_set(self, sample: Any) -> None:
        try:
            self._sets.put_nowait(bytes(sample.payload.to_bytes()))
        except queue.Full:
            self.bad.report("detections.overflow", "publishing thread behind, set dropped")
        self._wake.set()

    def _on_frame(self, sample: Any) -> None:
        with self._lock:
            if self._frame:
                self.frames_dropped += 1
            self._frame.append(bytes(sample.payload.to_bytes()))
        self._wake.set()

    def _run(self) -> None:
        while not self._stop.is_set():
            self._wake.wait(0.5)
            self._wake.clear()
            while not self._stop.is_set():
                try:
                    payload = self._sets.get_nowait()
                except queue.Empty:
                    break
                self._handle(payload, "detections")
            with self._lock:
                frame = self._frame.popleft() if self._frame else None
            if frame is not None:
                self._handle(frame, "frame")

    def _handle(self, payload: bytes, kind: str) -> None:
        """Decode one message and publish it; bad input is counted, never raised."""
        try:
            if kind == "detections":
                self.publish_set(decode(payload, DetectionSet))
            else:
                self.publish_frame(decode(payload, RgbdFrame))
        except StampError as exc:
            self.bad.report(f"{kind}.future_stamp", exc)
        except WireError as exc:
            self.bad.report(f"{kind}.wire", exc)

    def publish_set(self, ds: DetectionSet) -> None:
        """Publish one DetectionSet's arrays.

        Raises:
            StampError: stamped more than ``future_tolerance_s`` ahead of this host.
        """
        check_stamp(ds.stamp_ns, future_tolerance_s=self.future_tolerance_s)
        arr, skipped = msgs.detection3d_array(ds, self.frame_id)
        self._pubs["detections"].put(serialize(arr, DETECTION3D_ARRAY))
        self.no_box += skipped
        if "base" in self._pubs:
            base, no_base = msgs.base_detection3d_array(ds)
            self._pubs["base"].put(serialize(base, DETECTION3D_ARRAY))
            self.no_base += no_base
        self.sets_out += 1

    def publish_frame(self, frame: RgbdFrame) -> None:
        """Publish one frame's images and CameraInfo.

        Raises:
            StampError: stamped more than ``future_tolerance_s`` ahead of this host.
        """
        check_stamp(frame.stamp_ns, future_tolerance_s=self.future_tolerance_s)
        fid, t = self.frame_id or frame.frame_id, frame.stamp_ns
        info = serialize(camera_info_msg(frame.intrinsics, t, fid), CAMERA_INFO)
        self._pubs["color"].put(serialize(image_msg(frame.color_array(), "bgr8", t, fid), IMAGE))
        self._pubs["color_info"].put(info)
        if frame.intrinsics.depth_scale == 1000.0:
            depth = image_msg(frame.depth_array(), "16UC1", t, fid)
        else:
            depth = image_msg(frame.depth_m(), "32FC1", t, fid)  # NaN = no reading (REP 118)
        self._pubs["depth"].put(serialize(depth, IMAGE))
        self._pubs["depth_info"].put(info)
        self.frames_out += 1


def _info_topic(image_topic: str) -> str:
    """``…/image_raw`` → ``…/camera_info`` (image_transport's camera-publisher layout)."""
    return image_topic.rsplit("/", 1)[0] + "/camera_info" if "/" in image_topic else "camera_info"


def _parser() -> argparse.ArgumentParser:
    ap = tool_parser(
        "perception ros-bridge", __doc__.split("\n\n")[0] if __doc__ else None, daemon=True
    )
    ap.add_argument(
        "--namespace",
        default="/",
        help="the namespace configured on zenoh-bridge-ros2dds: prefixes every key (default: /)",
    )
    ap.add_argument("--detections-topic", default=msgs.DETECTIONS_TOPIC, help="camera frame")
    ap.add_argument(
        "--base-topic", default=msgs.BASE_DETECTIONS_TOPIC, help="base_link frame ('' = off)"
    )
    ap.add_argument("--frames", action="store_true", help="also publish images + CameraInfo")
    ap.add_argument("--color-topic", default=msgs.COLOR_TOPIC, help="with --frames: colour Image")
    ap.add_argument("--depth-topic", default=msgs.DEPTH_TOPIC, help="with --frames: depth Image")
    ap.add_argument("--frame-id", default=None, help="camera frame id (default: camera_optical)")
    ap.add_argument("--duration", type=float, default=None, help="stop after S seconds")
    ap.add_argument(
        "--future-tolerance-s",
        type=float,
        default=DEFAULT_FUTURE_TOLERANCE_S,
        help="refuse messages stamped further than this ahead of this host's clock, s",
    )
    return ap


def main(argv: list[str] | None = None) -> int:
    """Bridge until Ctrl-C, SIGTERM or ``--duration``.

    Returns:
        0; 2 on a bad topic or namespace name.
    """
    args = _parser().parse_args(argv)
    setup_logging(args.log_level)
    topics = [args.detections_topic, args.base_topic, args.color_topic, args.depth_topic]
    try:
        # Names are checked before Zenoh opens: a typo is a usage error, not a half-started node.
        for topic in filter(None, topics):
            topic_key(topic, args.namespace)
    except ValueError as exc:
        print(f"perception ros-bridge: error: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    install_stop_handlers(stop)
    session = open_session(args)
    watch_reach(session, args, "perception ros-bridge")
    try:
        bridge = Ros2Bridge(
            session,
            robot=args.robot,
            namespace=args.namespace,
            detections_topic=args.detections_topic,
            base_topic=args.base_topic,
            frames=args.frames,
            color_topic=args.color_topic,
            depth_topic=args.depth_topic,
            frame_id=args.frame_id,
            future_tolerance_s=args.future_tolerance_s,
        )
        t0 = time.monotonic()
        bridge.start()
        with contextlib.suppress(KeyboardInterrupt):
            stop.wait(args.duration)
        bridge.close()
    finally:
        session.close()
    print(
        f"bridged {bridge.sets_out} detection sets and {bridge.frames_out} frames in "
        f"{time.monotonic() - t0:.1f} s (bad input: {bridge.bad.counts or 'none'})"
    )
    return 0
