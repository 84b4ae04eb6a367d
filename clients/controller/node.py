"""The controller process: Zenoh in, the control core at a fixed rate, Zenoh out."""

from __future__ import annotations

import argparse
import logging
import sys
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
from wheelchair_perception.plumbing import bus, sdnotify
from wheelchair_perception.plumbing.bus import open_session, subscribe_threadsafe
from wheelchair_perception.plumbing.children import install_stop_handlers
from wheelchair_perception.plumbing.cliopts import command_parser, one_line
from wheelchair_perception.plumbing.logs import BadInputLog, setup_logging
from wheelchair_perception.plumbing.reach import watch_reach
from wheelchair_perception.schemas import keys
from wheelchair_perception.schemas.control import Odometry, UserCommand
from wheelchair_perception.schemas.detections import DetectionSet
from wheelchair_perception.schemas.frames import RgbdFrame
from wheelchair_perception.schemas.wire import StampError, WireError, check_stamp, decode, encode

from .config import ControllerConfig
from .core import Controller, ControlOutput
from .errors import ConfigError
from .safety import Arrival
from .shared_control import points_from_depth

log = logging.getLogger(__name__)

STATS_INTERVAL_S = 5.0


def arrival_now(stamp_ns: int) -> Arrival:
    """An input arriving now: the receiver's monotonic clock, and the age its stamp gives it."""
    return Arrival(time.monotonic(), (time.time_ns() - stamp_ns) * 1e-9)


class Inbox:
    """What the Zenoh callbacks hand to the control loop; they never block on the loop.

    Joystick and odometry: the newest wins. DetectionSets: the last few, in order (each one is
    fused). Depth frames: the newest raw payload, decoded by the loop (at most one per tick).
    Each comes with its `Arrival` (when it was received), so that freshness is judged on this
    host's monotonic clock.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.user: tuple[UserCommand, Arrival] | None = None
        self.odom: tuple[Odometry, Arrival] | None = None
        self.detections: deque[tuple[DetectionSet, Arrival]] = deque(maxlen=8)
        self.depth_payload: tuple[bytes, float] | None = None
        self.bad_log = BadInputLog(log)
        self.received: dict[str, int] = {}

    @property
    def bad(self) -> dict[str, int]:
        """Bad inputs by kind since start."""
        return dict(self.bad_log.counts)

    def count_bad(self, what: str, detail: object = "") -> None:
        """Count (and log, rate-limited) one bad input."""
        self.bad_log.report(what, detail)

    def reset_counts(self) -> None:
        """Start counting received messages afresh (a benchmark's measured window)."""
        with self._lock:
            self.received.clear()

    def _got(self, what: str) -> None:
        self.received[what] = self.received.get(what, 0) + 1

    def put_user(self, m: UserCommand) -> None:
        a = arrival_now(m.stamp_ns)
        with self._lock:
            self.user = (m, a)
            self._got("user")

    def put_odom(self, m: Odometry) -> None:
        a = arrival_now(m.stamp_ns)
        with self._lock:
            self.odom = (m, a)
            self._got("odom")

    def put_detections(self, m: DetectionSet) -> None:
        a = arrival_now(m.stamp_ns)
        with self._lock:
            self.detections.append((m, a))
            self._got("detections")

    def put_depth(self, payload: bytes) -> None:
        recv_s = time.monotonic()
        with self._lock:
            self.depth_payload = (payload, recv_s)
            self._got("depth")

    def take(
        self,
    ) -> tuple[
        tuple[UserCommand, Arrival] | None,
        tuple[Odometry, Arrival] | None,
        list[tuple[DetectionSet, Arrival]],
        tuple[bytes, float] | None,
    ]:
        """Everything new since the last call."""
        with self._lock:
            u, o, d, p = self.user, self.odom, list(self.detections), self.depth_payload
            self.user = self.odom = None
            self.detections.clear()
            self.depth_payload = None
        return u, o, d, p


class ControllerNode:
    """The controller on Zenoh: subscriptions, the fixed-rate loop, publications, liveliness.

    Args:
        session: an open Zenoh session (the caller closes it).
        config: controller configuration.
        robot: robot id (key prefix).
        use_depth: subscribe to the camera's RgbdFrames for obstacle points.
        depth_stride: pixel step when turning a depth frame into points.
    """

    def __init__(
        self,
        session: Any,
        config: ControllerConfig,
        robot: str = keys.DEFAULT_ROBOT,
        use_depth: bool = True,
        depth_stride: int = 8,
    ) -> None:
        self.session = session
        self.cfg = config
        self.robot = robot
        self.depth_stride = depth_stride
        self.use_depth = use_depth
        self.controller = Controller(config, robot=robot, require_obstacles=use_depth)
        self.inbox = Inbox()
        # Detection sets lost on the way (gaps the service's cache could not fill): counted
        # and sent in every ControllerStatus (samples_missed).
        self.misses = bus.MissCounter(log)
        self.ticks = 0
        self.overruns = 0
        self.compute_ms: deque[float] = deque(maxlen=2000)
        self.last_output: ControlOutput | None = None
        self._subs: list[Any] = []
        self._subs.append(self._subscribe(keys.cmd_user(robot), UserCommand, self.inbox.put_user))
        self._subs.append(self._subscribe(keys.odom(robot), Odometry, self.inbox.put_odom))
        self._subs.append(
            self._subscribe(
                keys.detections(robot), DetectionSet, self.inbox.put_detections, advanced=True
            )
        )
        if use_depth:
            self._subs.append(
                subscribe_threadsafe(
                    session, keys.camera_rgbd(robot), lambda p, _k: self.inbox.put_depth(p)
                )
            )
        self._pub_vel = session.declare_publisher(keys.cmd_vel(robot))
        # Advanced (cached): a dashboard opened late shows the controller's state at once.
        # cmd/vel stays plain: a motor bridge joining late must never get an old command.
        self._pub_status = bus.declare_advanced_publisher(session, keys.controller_status(robot))
        self._token = session.liveliness().declare_token(keys.alive(robot, "controller"))
        self._closed = False
        log.info(
            "event=controller_ready robot=%s rate_hz=%.0f depth=%s recognition=%s",
            robot,
            config.rate_hz,
            use_depth,
            config.recognition,
        )

    def _subscribe(self, key: str, cls: type[Any], put: Any, advanced: bool = False) -> Any:
        name = cls.__name__

        tolerance = self.cfg.future_tolerance_s

        def on_payload(payload: bytes, _key: str) -> None:
            try:
                msg = decode(payload, cls)
                check_stamp(msg.stamp_ns, future_tolerance_s=tolerance, schema=name)
            except StampError as exc:
                self.inbox.count_bad(f"{name}.future_stamp", exc)
                return
            except WireError as exc:
                self.inbox.count_bad(name, exc)
                return
            if getattr(msg, "robot", self.robot) != self.robot:
                return
            put(msg)

        if advanced:  # the last set at once (history), gaps recovered or counted
            return bus.subscribe_advanced(self.session, key, on_payload, self.misses)
        return subscribe_threadsafe(self.session, key, on_payload)

    @property
    def bad_messages(self) -> dict[str, int]:
        """Bad payloads by schema since start."""
        return dict(self.inbox.bad)

    def _feed(self) -> None:
        user, odom, dets, depth = self.inbox.take()
        c = self.controller
        if odom is not None:
            c.on_odom(*odom)
        if user is not None:
            c.on_user(*user)
        for d in dets:
            c.on_detections(*d)
        if depth is not None:
            self._feed_depth(*depth)

    def _feed_depth(self, payload: bytes, recv_s: float) -> None:
        """Turn the newest depth frame into obstacle points, or say why it gave none."""
        c = self.controller
        try:
            frame = decode(payload, RgbdFrame)
            check_stamp(
                frame.stamp_ns, future_tolerance_s=self.cfg.future_tolerance_s, schema="RgbdFrame"
            )
        except StampError as exc:
            self.inbox.count_bad("RgbdFrame.future_stamp", exc)
            c.on_unusable_obstacles("a depth frame stamped in the future was refused")
            return
        except WireError as exc:
            self.inbox.count_bad("RgbdFrame", exc)
            c.on_unusable_obstacles("a malformed depth frame was refused")
            return
        if frame.robot != self.robot:
            return
        if frame.mount is None:
            # Without the camera's pose on the chair, depth cannot become obstacles: with depth
            # obstacles on this is a stale input (the chair stops and says why), never a
            # silent drive without them.
            self.inbox.count_bad(
                "RgbdFrame.mount", "frame carries no camera mount (capture --mount FILE)"
            )
            c.on_unusable_obstacles("frames carry no camera mount: start the capture with --mount")
            return
        k = frame.intrinsics
        pts = points_from_depth(
            frame.depth_m(),
            k.fx,
            k.fy,
            k.cx,
            k.cy,
            frame.mount.camera_to_base(),
            self.depth_stride,
        )
        c.on_obstacles(
            pts, frame.stamp_ns, Arrival(recv_s, (time.time_ns() - frame.stamp_ns) * 1e-9)
        )

    def tick(self) -> ControlOutput:
        """One control period: feed the inputs, step the core, publish."""
        t0 = time.perf_counter()
        self._feed()
        out = self.controller.step(time.time_ns(), time.monotonic())
        self._pub_vel.put(encode(out.command))
        out.status.samples_missed = self.misses.total
        self._pub_status.put(encode(out.status))
        self.compute_ms.append((time.perf_counter() - t0) * 1e3)
        self.ticks += 1
        self.last_output = out
        return out

    def run(self, stop: threading.Event, max_ticks: int | None = None) -> None:
        """Tick at the configured rate until `stop` is set (or max_ticks ticks)."""
        period = 1.0 / self.cfg.rate_hz
        nxt = time.monotonic()
        last_stats = nxt
        while not stop.is_set() and (max_ticks is None or self.ticks < max_ticks):
            self.tick()
            # From the loop itself: a stalled control loop stops the pings and systemd
            # restarts the process (rate-limited inside, cheap every tick).
            sdnotify.watchdog_ping()
            nxt += period
            now = time.monotonic()
            if now > nxt:
                self.overruns += 1
                nxt = now  # do not try to catch up: the command is the newest anyway
            if now - last_stats >= STATS_INTERVAL_S:
                self.log_stats()
                last_stats = now
            stop.wait(max(0.0, nxt - time.monotonic()))
        self.log_stats()

    def stats(self) -> dict[str, float]:
        """Loop figures: ticks, overruns, compute time per tick (p50, p95, max)."""
        c = np.asarray(self.compute_ms) if self.compute_ms else np.zeros(1)
        return {
            "ticks": float(self.ticks),
            "overruns": float(self.overruns),
            "compute_ms_p50": float(np.percentile(c, 50)),
            "compute_ms_p95": float(np.percentile(c, 95)),
            "compute_ms_max": float(c.max()),
        }

    def log_stats(self) -> None:
        """One key=value line of loop figures and bad-message counts."""
        s = self.stats()
        bad = ",".join(f"{k}:{v}" for k, v in sorted(self.bad_messages.items())) or "0"
        mode = self.last_output.status.mode.value if self.last_output else "none"
        log.info(
            "event=controller_stats ticks=%d overruns=%d compute_ms_p50=%.2f "
            "compute_ms_p95=%.2f compute_ms_max=%.2f bad=%s samples_missed=%d mode=%s",
            s["ticks"],
            s["overruns"],
            s["compute_ms_p50"],
            s["compute_ms_p95"],
            s["compute_ms_max"],
            bad,
            self.misses.total,
            mode,
        )

    def close(self) -> None:
        """Undeclare everything (publishes a last zero command first)."""
        if self._closed:
            return
        self._closed = True
        sdnotify.notify_stopping()
        try:
            from wheelchair_perception.schemas.control import ControlMode, VelocityCommand

            self._pub_vel.put(
                encode(
                    VelocityCommand(
                        robot=self.robot,
                        stamp_ns=time.time_ns(),
                        v_mps=0.0,
                        omega_radps=0.0,
                        mode=ControlMode.STOP,
                    )
                )
            )
        except Exception:  # the session may already be closing
            log.debug("event=final_stop_not_sent")
        for s in self._subs:
            s.undeclare()
        self._pub_vel.undeclare()
        self._pub_status.undeclare()
        self._token.undeclare()
        log.info("event=controller_closed ticks=%d", self.ticks)


def build_parser() -> argparse.ArgumentParser:
    """The `perception controller` options."""
    ap = command_parser(
        "perception controller",
        "Shared control with target behaviours: joystick, odometry and detections "
        "in, velocity commands and status out.",
        daemon=True,
        zenoh=True,
    )
    ap.add_argument("--robot", default=keys.DEFAULT_ROBOT, help="robot id (key prefix)")
    ap.add_argument("--config", type=Path, default=None, help="controller config JSON")
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="override a config field, e.g. max_speed_mps=0.5 or "
        "shared.alpha_per_m=2 (repeatable; VALUE is JSON)",
    )
    ap.add_argument(
        "--rate", type=float, default=None, help="loop rate, Hz, >= 20 (default: the config's)"
    )
    ap.add_argument(
        "--no-depth",
        action="store_true",
        help="do not subscribe to the camera's frames (obstacles from boxes only)",
    )
    ap.add_argument("--depth-stride", type=int, default=8, help="depth pixel step for obstacles")
    ap.add_argument("--no-recognition", action="store_true", help="shared control alone")
    return ap


def _overrides(args: argparse.Namespace) -> dict[str, Any]:
    import json

    out: dict[str, Any] = {}
    for item in args.set:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected FIELD=VALUE")
        k, v = item.split("=", 1)
        try:
            out[k.strip()] = json.loads(v)
        except json.JSONDecodeError:
            out[k.strip()] = v
    if args.rate is not None:
        out["rate_hz"] = args.rate
    if args.no_recognition:
        out["recognition"] = False
    return out


def main(argv: list[str] | None = None) -> int:
    """`perception controller`: run until SIGINT or SIGTERM."""
    args = build_parser().parse_args(argv)
    setup_logging(args.log_level)
    try:
        cfg = ControllerConfig.load(args.config, _overrides(args))
    except ConfigError as exc:
        print(f"perception controller: error: {one_line(exc)}", file=sys.stderr)
        return 2
    stop = threading.Event()
    install_stop_handlers(stop)  # SIGINT and SIGTERM end node.run: a clean shutdown
    session = open_session(args)
    watch_reach(session, args, "perception controller")
    node = None
    try:
        node = ControllerNode(
            session,
            cfg,
            robot=args.robot,
            use_depth=not args.no_depth,
            depth_stride=args.depth_stride,
        )
        # Subscribed and publishing: dependents (a drive bridge) may start.
        sdnotify.notify_ready(status=f"controlling robot={args.robot} rate_hz={cfg.rate_hz:.0f}")
        node.run(stop)
    finally:
        if node is not None:
            node.close()
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
