"""Publish an RgbdSource's frames on ``wheelchair/<robot>/camera/rgbd`` at a steady rate."""

from __future__ import annotations

import argparse
import logging
import sys
import threading
import time
from typing import Any

from wheelchair_perception.plumbing.children import install_stop_handlers
from wheelchair_perception.plumbing.sdnotify import notify_ready, notify_stopping, watchdog_ping
from wheelchair_perception.schemas import keys
from wheelchair_perception.schemas.detections import Metrics
from wheelchair_perception.schemas.wire import encode

from .base import RgbdSource
from .errors import DriverError, EndOfStream

log = logging.getLogger(__name__)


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
) -> int:
    """Read frames from an open source and publish them until ``stop`` or the end.

    Returns:
        The number of frames published.
    """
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
            pub.put(encode(frame))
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
        args: parsed options (``--rate``, ``--robot``, ``--frames`` and the Zenoh options).
        pace: publish at ``args.rate`` (False: as the source delivers frames).
    """
    from wheelchair_perception.plumbing.bus import open_session

    stop = threading.Event()
    install_stop_handlers(stop)
    rate = getattr(args, "rate", None) if pace else None
    robot = getattr(args, "robot", keys.DEFAULT_ROBOT)
    session = open_session(args)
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
