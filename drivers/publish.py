"""Publish an RgbdSource's frames on ``wheelchair/<robot>/camera/rgbd`` at a steady rate."""

from __future__ import annotations

import argparse
import logging
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any

from wheelchair_perception.plumbing.children import install_stop_handlers
from wheelchair_perception.plumbing.sdnotify import notify_ready, notify_stopping, watchdog_ping
from wheelchair_perception.schemas import keys
from wheelchair_perception.schemas.detections import Metrics
from wheelchair_perception.schemas.framecodec import DEFAULT_JPEG_QUALITY
from wheelchair_perception.schemas.frames import ColorEncoding, DepthEncoding, RgbdFrame
from wheelchair_perception.schemas.wire import encode

from .base import RgbdSource
from .errors import DriverError, EndOfStream

log = logging.getLogger(__name__)


#: ``--encoding`` choices: raw pixels (loopback: the default), or compressed for LAN links.
ENCODINGS = ("raw", "lan")
#: Depth codec of ``--encoding lan``: PNG (zlib level 1) came out 25-40 % smaller than RVL on
#: the synthetic and the real Kinect frames, and only it keeps the rooms under 8 MB/s at 30 Hz
#: (``perception bench frames``, docs/RESULTS.md); ``--lan-depth rvl`` encodes faster.
DEFAULT_LAN_DEPTH: DepthEncoding = "png"


@dataclass(frozen=True)
class FrameEncoding:
    """How the capture codes its frames on the wire."""

    depth: DepthEncoding = "raw"
    color: ColorEncoding = "bgr8"
    jpeg_quality: int = DEFAULT_JPEG_QUALITY

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> FrameEncoding:
        """From ``--encoding``, ``--lan-depth`` and ``--jpeg-quality`` (raw when absent)."""
        if getattr(args, "encoding", "raw") != "lan":
            return cls()
        return cls(
            depth=getattr(args, "lan_depth", DEFAULT_LAN_DEPTH),
            color="jpeg",
            jpeg_quality=getattr(args, "jpeg_quality", DEFAULT_JPEG_QUALITY),
        )

    def apply(self, frame: RgbdFrame) -> RgbdFrame:
        """The frame coded this way (the same object when raw)."""
        return frame.encoded(self.depth, self.color, jpeg_quality=self.jpeg_quality)


def add_encoding_args(p: argparse.ArgumentParser) -> None:
    """``--encoding``, ``--lan-depth`` and ``--jpeg-quality`` of ``perception capture``."""
    p.add_argument(
        "--encoding",
        choices=ENCODINGS,
        default="raw",
        help="raw pixels (default; loopback consumers) or lan: lossless depth and JPEG colour, "
        "about 1/7 of the bytes for links between hosts",
    )
    p.add_argument(
        "--lan-depth",
        choices=("rvl", "png"),
        default=DEFAULT_LAN_DEPTH,
        help=f"with --encoding lan: the depth codec (default {DEFAULT_LAN_DEPTH})",
    )
    p.add_argument(
        "--jpeg-quality",
        type=_quality,
        default=DEFAULT_JPEG_QUALITY,
        metavar="Q",
        help=f"with --encoding lan: JPEG quality 1-100 (default {DEFAULT_JPEG_QUALITY})",
    )


def _quality(text: str) -> int:
    try:
        q = int(text)
    except ValueError:
        q = 0
    if not 1 <= q <= 100:
        raise argparse.ArgumentTypeError(f"{text!r}: expected an integer from 1 to 100")
    return q


class Pacer:
    """Sleeps so that successive ticks are ``1/rate_hz`` apart, without drift."""

    def __init__(self, rate_hz: float | None) -> None:
        self.period_s = 1.0 / rate_hz if rate_hz else 0.0
        self._next = time.monotonic()
        self.late = 0

    def wait(self, stop: threading.Event) -> None:
        """Wait for the next tick (or until ``stop`` is set)."""
        if not self.period_s:
            return
        self._next += self.period_s
        delay = self._next - time.monotonic()
        if delay > 0:
            stop.wait(delay)
        elif delay < -self.period_s:
            # Fell behind by more than a period (a slow read): resynchronise, don't burst.
            self.late += 1
            self._next = time.monotonic()


def run_publisher(
    session: Any,
    source: RgbdSource,
    *,
    robot: str,
    rate_hz: float | None,
    stop: threading.Event,
    max_frames: int | None = None,
    encoding: FrameEncoding | None = None,
) -> int:
    """Read frames from an open source and publish them until ``stop`` or the end.

    Args:
        encoding: how frames are coded on the wire (default raw).

    Returns:
        The number of frames published.
    """
    coding = encoding or FrameEncoding()
    log.info(
        "event=capture_encoding depth=%s color=%s jpeg_quality=%d",
        coding.depth,
        coding.color,
        coding.jpeg_quality,
    )
    pub = session.declare_publisher(keys.camera_rgbd(robot))
    metrics_pub = session.declare_publisher(keys.metrics(robot, "capture"))
    token = session.liveliness().declare_token(keys.alive(robot, "capture"))
    notify_ready("publishing frames")
    pacer = Pacer(rate_hz)
    sent, errors, t_start = 0, 0, time.monotonic()
    window_t, window_n = t_start, 0
    try:
        while not stop.is_set() and (max_frames is None or sent < max_frames):
            try:
                frame = source.read()
            except EndOfStream:
                log.info("event=end_of_stream frames=%d", sent)
                break
            except DriverError as exc:
                errors += 1
                log.error("event=read_error error=%r", str(exc))
                stop.wait(0.2)
                continue
            if frame.robot != robot:
                frame = frame.model_copy(update={"robot": robot})
            pub.put(encode(coding.apply(frame)))
            watchdog_ping()  # a camera that stops delivering stops the pings
            sent += 1
            window_n += 1
            now = time.monotonic()
            if now - window_t >= 1.0:
                fps = window_n / (now - window_t)
                metrics_pub.put(
                    encode(
                        Metrics(
                            robot=robot,
                            component="capture",
                            stamp_ns=time.time_ns(),
                            uptime_s=now - t_start,
                            fps_in=fps,
                            fps_out=fps,
                            frames_in=sent,
                            frames_out=sent,
                            dropped=pacer.late,
                            queue_depth=0,
                            errors={"read": errors} if errors else {},
                        )
                    )
                )
                window_t, window_n = now, 0
            pacer.wait(stop)
    finally:
        notify_stopping()
        token.undeclare()
        pub.undeclare()
        metrics_pub.undeclare()
    return sent


def publish_source(source: RgbdSource, args: argparse.Namespace, *, pace: bool = True) -> int:
    """``perception capture …``: open Zenoh, publish ``source`` until interrupted.

    Args:
        source: an unopened source.
        args: parsed options (``--rate``, ``--robot``, ``--frames``, ``--encoding`` and the
            Zenoh options).
        pace: publish at ``args.rate`` (False: as the source delivers frames).
    """
    from wheelchair_perception.plumbing.bus import open_session
    from wheelchair_perception.plumbing.reach import watch_reach

    stop = threading.Event()
    install_stop_handlers(stop)
    rate = getattr(args, "rate", None) if pace else None
    robot = getattr(args, "robot", keys.DEFAULT_ROBOT)
    session = open_session(args)
    watch_reach(session, args, "perception capture")
    opened = False
    try:
        with source:
            opened = True
            n = run_publisher(
                session,
                source,
                robot=robot,
                rate_hz=rate,
                stop=stop,
                max_frames=getattr(args, "frames", None),
                encoding=FrameEncoding.from_args(args),
            )
        log.info("event=capture_done frames=%d", n)
        return 0
    except DriverError as exc:
        # Nothing to open (a missing recording, no device): a usage error, exit 2. A failure
        # once streaming (the device went away): exit 1, and systemd restarts the unit.
        log.error("event=capture_failed error=%r", str(exc))
        print(f"perception capture: error: {exc}", file=sys.stderr)
        return 1 if opened else 2
    finally:
        session.close()
