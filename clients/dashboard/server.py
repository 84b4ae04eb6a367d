"""``perception dashboard``: a live web page of the perception stream, fed from Zenoh."""

from __future__ import annotations

import argparse
import logging
import signal
import threading
import time
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from pathlib import Path
from types import FrameType
from typing import Any
from urllib.parse import urlsplit

from clients.dashboard import views
from clients.dashboard.config import DashboardConfig
from clients.dashboard.errors import ConfigError, DashboardError
from clients.dashboard.state import DashboardState
from schemas import keys

log = logging.getLogger(__name__)

STATIC_FILES: dict[str, tuple[str, str]] = {
    "/": ("index.html", "text/html; charset=utf-8"),
    "/index.html": ("index.html", "text/html; charset=utf-8"),
    "/static/app.js": ("app.js", "text/javascript; charset=utf-8"),
    "/static/style.css": ("style.css", "text/css; charset=utf-8"),
}
"""URL path -> (file in static/, content type). Nothing else is served from disk."""

# Everything the page loads comes from this server; nothing external can sneak in.
CSP = (
    "default-src 'self'; img-src 'self' blob: data:; style-src 'self'; script-src 'self'; "
    "connect-src 'self'; frame-ancestors 'none'"
)


def metrics_key(robot: str) -> str:
    """Metrics of every component of a robot (``keys.metrics`` with ``*`` as the component)."""
    return f"{keys.robot_prefix(robot)}/*/metrics"


def load_static() -> dict[str, bytes]:
    """The page's files, read once from the installed package."""
    root = resources.files("clients.dashboard") / "static"
    return {name: (root / name).read_bytes() for name, _ in set(STATIC_FILES.values())}


class DashboardHTTPServer(ThreadingHTTPServer):
    """A threading HTTP server holding the dashboard state; one thread per connection.

    Args:
        address: (host, port) to bind; port 0 picks a free one.
        state: the state it serves.
    """

    daemon_threads = True
    allow_reuse_address = True

    def __init__(self, address: tuple[str, int], state: DashboardState) -> None:
        self.state = state
        self.stopping = threading.Event()
        self.static = load_static()
        self.legend = views.depth_legend_png()
        self.stream_slots = threading.BoundedSemaphore(state.config.max_clients)
        super().__init__(address, _Handler)

    @property
    def port(self) -> int:
        """The bound TCP port."""
        return int(self.server_address[1])

    def handle_error(self, request: Any, client_address: Any) -> None:
        """A page that went away mid-request is routine; anything else is logged in full."""
        import sys

        exc = sys.exc_info()[1]
        if isinstance(exc, (ConnectionError, TimeoutError)):
            log.debug("event=client_gone client=%s error=%r", client_address, exc)
        else:
            log.exception("event=http_error client=%s", client_address)


class _Handler(BaseHTTPRequestHandler):
    server: DashboardHTTPServer
    protocol_version = "HTTP/1.1"
    # Headers and body leave in two writes: with Nagle on, a keep-alive client waits for the
    # peer's delayed ACK (~40 ms) before the body, which caps images at a few per second.
    disable_nagle_algorithm = True
    server_version = "perception-dashboard/1"

    def log_message(self, format: str, *args: Any) -> None:
        log.debug("event=http client=%s %s", self.client_address[0], format % args)

    def do_GET(self) -> None:
        path = urlsplit(self.path).path
        try:
            if path in STATIC_FILES:
                name, ctype = STATIC_FILES[path]
                self._send(HTTPStatus.OK, self.server.static[name], ctype)
            elif path == "/api/events":
                self._events()
            elif path == "/api/state":
                self._send(HTTPStatus.OK, self.server.state.snapshot_json(), "application/json")
            elif path == "/api/history":
                self._send(HTTPStatus.OK, self.server.state.history_json(), "application/json")
            elif path in ("/api/frame/color.jpg", "/api/frame/depth.jpg"):
                self._image(path.rsplit("/", 1)[-1].split(".")[0])
            elif path == "/api/depth-legend.png":
                self._send(HTTPStatus.OK, self.server.legend, "image/png", cache=True)
            elif path == "/healthz":
                self._send(HTTPStatus.OK, b"ok\n", "text/plain")
            else:
                self._send(HTTPStatus.NOT_FOUND, b"not found\n", "text/plain")
        except (BrokenPipeError, ConnectionResetError):
            self.close_connection = True

    def _send(
        self,
        code: HTTPStatus,
        body: bytes,
        ctype: str,
        *,
        cache: bool = False,
        extra: dict[str, str] | None = None,
    ) -> None:
        self.send_response(code)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "max-age=3600" if cache else "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        if ctype.startswith("text/html"):
            self.send_header("Content-Security-Policy", CSP)
        for k, v in (extra or {}).items():
            self.send_header(k, v)
        self.end_headers()
        self.wfile.write(body)

    def _image(self, kind: str) -> None:
        img = self.server.state.image(kind)
        if img is None:
            self._send(HTTPStatus.NO_CONTENT, b"", "text/plain")
            return
        self._send(
            HTTPStatus.OK,
            img.data,
            img.content_type,
            extra={
                "X-Frame-Seq": str(img.seq),
                "X-Frame-Rev": str(img.rev),
                "X-Frame-Stamp-Ns": str(img.stamp_ns),
            },
        )

    def _events(self) -> None:
        """Server-Sent Events: ``state`` every update interval, ``history`` when it changed."""
        srv = self.server
        if not srv.stream_slots.acquire(blocking=False):
            self._send(HTTPStatus.SERVICE_UNAVAILABLE, b"too many pages open\n", "text/plain")
            return
        state = srv.state
        pages = state.page_opened()
        self.close_connection = True
        log.info("event=page_open client=%s pages=%d", self.client_address[0], pages)
        try:
            self.send_response(HTTPStatus.OK)
            self.send_header("Content-Type", "text/event-stream")
            self.send_header("Cache-Control", "no-store")
            self.send_header("Connection", "close")
            self.end_headers()
            self.wfile.write(b"retry: 1000\n\n")
            interval = state.config.frame_interval_s
            sent_history, history_at = -1, 0.0
            next_t = time.monotonic()
            while not srv.stopping.is_set():
                chunks = [b"event: state\ndata: ", state.snapshot_json(), b"\n\n"]
                rev, now = state.history_rev, time.monotonic()
                # Metrics arrive about once a second each; at most two history pushes a second.
                if rev != sent_history and now - history_at >= 0.5:
                    chunks += [b"event: history\ndata: ", state.history_json(), b"\n\n"]
                    sent_history, history_at = rev, now
                self.wfile.write(b"".join(chunks))
                self.wfile.flush()
                next_t += interval
                delay = next_t - time.monotonic()
                if delay < -interval:  # fell behind (a slow page): don't burst to catch up
                    next_t, delay = time.monotonic(), 0.0
                if delay > 0:
                    srv.stopping.wait(delay)
        except (BrokenPipeError, ConnectionResetError, TimeoutError, OSError):
            pass
        finally:
            pages = state.page_closed()
            srv.stream_slots.release()
            log.info("event=page_close client=%s pages=%d", self.client_address[0], pages)


class Dashboard:
    """The running dashboard: Zenoh subscribers feeding a state, and the HTTP server.

    Args:
        config: settings.
        session: an open Zenoh session (owned by the caller, who closes it after `close`).
    """

    def __init__(self, config: DashboardConfig, session: Any) -> None:
        self.config = config
        self.session = session
        self.state = DashboardState(config)
        self._subs: list[Any] = []
        self._http: DashboardHTTPServer | None = None
        self._thread: threading.Thread | None = None

    def start(self) -> Dashboard:
        """Declare the subscribers and start serving.

        Raises:
            DashboardError: the HTTP port cannot be bound.
        """
        try:
            self._http = DashboardHTTPServer((self.config.host, self.config.port), self.state)
        except OSError as exc:
            raise DashboardError(
                f"cannot listen on {self.config.host}:{self.config.port} ({exc}); "
                "pick another --port"
            ) from None
        robot, st = self.config.robot, self.state
        alive_prefix = keys.alive(robot, "**")[: -len("**")]
        self._subs = [
            self._subscribe(keys.camera_rgbd(robot), st.on_frame, "camera_rgbd"),
            self._subscribe(keys.detections(robot), st.on_detections, "detections"),
            self._subscribe(metrics_key(robot), st.on_metrics, "metrics"),
            self._subscribe(
                keys.controller_status(robot), st.on_controller_status, "controller_status"
            ),
            self._subscribe(keys.cmd_vel(robot), st.on_velocity, "cmd_vel"),
        ]
        import zenoh

        def on_alive(sample: Any) -> None:
            try:
                token = str(sample.key_expr)[len(alive_prefix) :]
                st.on_liveliness(token, sample.kind == zenoh.SampleKind.PUT)
            except Exception as exc:  # Zenoh would swallow it silently
                st.count_error("liveliness", repr(exc))

        self._subs.append(
            self.session.liveliness().declare_subscriber(keys.alive(robot), on_alive, history=True)
        )
        self._thread = threading.Thread(
            target=self._http.serve_forever,
            kwargs={"poll_interval": 0.2},
            name="dashboard-http",
            daemon=True,
        )
        self._thread.start()
        log.info("event=dashboard_start url=%s robot=%s", self.url, robot)
        return self

    def _subscribe(self, key: str, handler: Any, source: str) -> Any:
        st = self.state

        def cb(sample: Any) -> None:
            try:
                handler(bytes(sample.payload.to_bytes()))
            except Exception as exc:  # never let a callback die silently
                log.exception("event=callback_error key=%s", key)
                st.count_error(source, f"internal: {exc!r}")

        return self.session.declare_subscriber(key, cb)

    @property
    def port(self) -> int:
        """The HTTP port it serves on."""
        if self._http is None:
            raise DashboardError("the dashboard is not started")
        return self._http.port

    @property
    def url(self) -> str:
        """The page's address."""
        host = self.config.host
        shown = "127.0.0.1" if host in ("", "0.0.0.0") else host
        return f"http://{shown}:{self.port}/"

    def close(self) -> None:
        """Stop serving and undeclare the subscribers (the session stays open)."""
        if self._http is not None:
            self._http.stopping.set()
            self._http.shutdown()
            self._http.server_close()
            self._http = None
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:  # the session may already be closing
                log.debug("event=undeclare_failed", exc_info=True)
        self._subs = []
        log.info("event=dashboard_stop")

    def __enter__(self) -> Dashboard:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()


def build_parser() -> argparse.ArgumentParser:
    """The command line of ``perception dashboard``."""
    from service.bus import add_log_arg, add_zenoh_args

    ap = argparse.ArgumentParser(prog="perception dashboard", description=__doc__)
    ap.add_argument("--config", type=Path, default=None, help="DashboardConfig JSON file")
    ap.add_argument("--port", type=int, default=None, help="HTTP port (default 8080)")
    ap.add_argument("--host", default=None, help="HTTP bind address (default 127.0.0.1)")
    ap.add_argument("--robot", default=None, help=f"robot id (default {keys.DEFAULT_ROBOT})")
    ap.add_argument(
        "--update-hz",
        type=float,
        default=None,
        help="state pushes per second to each page (default 20)",
    )
    ap.add_argument(
        "--depth-max-m",
        type=float,
        default=None,
        help="far end of the depth colour map, metres (default 6)",
    )
    ap.add_argument(
        "--alias",
        action="append",
        default=[],
        metavar="TOKEN=COMPONENT",
        help="liveliness token name shown as a metrics component (repeatable; "
        "default serve=perception)",
    )
    add_zenoh_args(ap)
    add_log_arg(ap)
    return ap


def main(argv: list[str] | None = None) -> int:
    """Serve the dashboard until SIGINT/SIGTERM."""
    from service.bus import open_session, setup_logging

    args = build_parser().parse_args(argv)
    setup_logging(args.log_level)
    try:
        aliases = None
        if args.alias:
            aliases = dict(DashboardConfig().aliases)
            for a in args.alias:
                token, sep, comp = a.partition("=")
                if not sep or not token or not comp:
                    raise ConfigError(f"--alias {a!r}: expected TOKEN=COMPONENT")
                aliases[token] = comp
        config = DashboardConfig.load(
            args.config,
            host=args.host,
            port=args.port,
            robot=args.robot,
            update_hz=args.update_hz,
            depth_max_m=args.depth_max_m,
            aliases=aliases,
        )
    except ConfigError as exc:
        log.error("event=bad_config error=%s", exc)
        return 2
    stop = threading.Event()

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        log.info("event=signal signum=%d", signum)
        stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, on_signal)
    session = open_session(args)
    try:
        dashboard = Dashboard(config, session)
        try:
            dashboard.start()
        except DashboardError as exc:
            log.error("event=start_failed error=%s", exc)
            return 1
        print(f"dashboard: {dashboard.url}", flush=True)
        try:
            while not stop.wait(0.5):
                pass
        finally:
            dashboard.close()
    finally:
        session.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
