"""``perception dashboard``: a live web page of the perception stream, fed from Zenoh."""

from __future__ import annotations

import argparse
import contextlib
import hmac
import io
import ipaddress
import logging
import re
import signal
import socket
import sys
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from pathlib import Path
from types import FrameType
from typing import Any
from urllib.parse import parse_qs, urlsplit

from wheelchair_perception.schemas import keys

from . import views
from .config import LOOPBACK_NAMES, DashboardConfig, parse_host, token_from_env
from .errors import ConfigError, DashboardError
from .state import DashboardState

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
    root = resources.files("wheelchair_perception.clients.dashboard") / "static"
    return {name: (root / name).read_bytes() for name, _ in set(STATIC_FILES.values())}


STREAM_SNDBUF_BYTES = 64 * 1024
"""Kernel send buffer of an event stream: a page that stops reading fills it within seconds
(state pushes are a few KiB at ``update_hz``), so the write timeout soon drops it."""

REFUSED_LINGER_S = 1.0
"""A refused connection is closed this long after its 503 (closing at once, with its request
unread, would reset the connection and lose the answer)."""

MAX_REFUSED = 256
"""Refused connections lingering at most; beyond, the oldest is closed at once."""

PUBLIC_PATHS = frozenset({*STATIC_FILES, "/api/depth-legend.png", "/healthz"})
"""Served without the token: the page's own code and a static colour strip, no data."""

_TOKEN_IN_TEXT = re.compile(r"(token=)[^&\s\"]*", re.IGNORECASE)


def _redact(text: str) -> str:
    """``text`` with any ``token=…`` value replaced (request lines go to the log)."""
    return _TOKEN_IN_TEXT.sub(r"\1***", text)


def _is_wildcard(host: str) -> bool:
    return host.strip("[]") in ("", "0.0.0.0", "::")


def _is_ip(name: str) -> bool:
    try:
        ipaddress.ip_address(name)
    except ValueError:
        return False
    return True


def _norm(name: str) -> str:
    """A host name as compared: an IP address in its canonical form, a name as it is."""
    try:
        return str(ipaddress.ip_address(name))
    except ValueError:
        return name


class HostPolicy:
    """Which ``Host`` headers the dashboard answers: the defence against DNS rebinding.

    A web page on another site can make the browser resolve its own name to 127.0.0.1 and
    read this server's answers as same-origin; the ``Host`` header still carries that name.
    Accepted: ``localhost``, ``127.0.0.1`` and ``[::1]`` with the dashboard's port, the bind
    address, and the configured ``allow_hosts`` (``NAME`` with the dashboard's port,
    ``NAME:PORT`` as given, ``*`` for any). With a wildcard bind address (``0.0.0.0``, ``::``)
    any IP address literal is accepted too: a rebinding page can only reach the server under a
    *name*, so an address in the Host header is what the user typed.

    Args:
        config: the dashboard's settings.
        port: the bound port.
    """

    def __init__(self, config: DashboardConfig, port: int) -> None:
        self.port = port
        self.any_host = "*" in config.allow_hosts
        self.any_ip = _is_wildcard(config.host)
        names: list[tuple[str, int | None]] = [(n, None) for n in LOOPBACK_NAMES]
        if not self.any_ip:
            bind = config.host.strip("[]")
            names.append((bind.lower(), None) if _is_ip(bind) else parse_host(bind))
        names += [parse_host(h) for h in config.allow_hosts if h != "*"]
        self._names = {(_norm(n), p) for n, p in names}

    def allows(self, value: str) -> bool:
        """True when a request with ``Host: value`` may be answered."""
        if self.any_host:
            return True
        try:
            name, port = parse_host(value)
        except ValueError:
            return False
        name = _norm(name)
        for n, p in self._names:
            if n == name and self._port_ok(port, p):
                return True
        return self.any_ip and _is_ip(name) and self._port_ok(port, None)

    def _port_ok(self, got: int | None, entry: int | None) -> bool:
        if entry is None:  # the dashboard's own port (a Host without one means 80)
            return (got or 80) == self.port
        # An entry with a port (a proxy in front): without one the browser used 80 or 443.
        return got == entry or (got is None and entry in (80, 443))


@dataclass
class _Conn:
    """One accepted connection, counted against the limits until its thread ends."""

    host: str
    stream: bool = False


class DashboardHTTPServer(ThreadingHTTPServer):
    """A threading HTTP server holding the dashboard state; one thread per admitted connection.

    Bounded on every side (``DashboardConfig``): at most ``max_connections`` connections for
    pages, API and images (``max_connections_per_host`` from one address) and, apart from them,
    ``max_clients`` event streams (``max_clients_per_host``), so open pages never lock requests
    out. A connection beyond a limit is answered 503 from the accept loop, with no thread. A
    request's line and headers must arrive within ``header_timeout_s`` in total (a slowloris
    client that trickles a byte at a time is cut off like a silent one), and any write that
    blocks for ``write_timeout_s`` drops the connection (a page that stopped reading). The
    ``Host`` header must pass `HostPolicy`, and with a token every API call must carry it.

    Args:
        address: (host, port) to bind; port 0 picks a free one.
        state: the state it serves (its ``config`` holds the limits).
    """

    daemon_threads = True
    allow_reuse_address = True
    request_queue_size = 64

    def __init__(self, address: tuple[str, int], state: DashboardState) -> None:
        self.state = state
        self.config = state.config
        self.stopping = threading.Event()
        self.static = load_static()
        self.legend = views.depth_legend_png()
        token = self.config.token
        self.token = None if token is None else token.get_secret_value().encode()
        self._lock = threading.Lock()
        self._conns: dict[socket.socket, _Conn] = {}
        self._conns_by_host: Counter[str] = Counter()
        self._streams_by_host: Counter[str] = Counter()
        self.connections = 0
        """Admitted connections that are not event streams, now."""
        self.streams = 0
        """Open event streams, now."""
        self.peak_threads = 0
        """Most handler threads alive at once since start."""
        self._refused: deque[tuple[float, socket.socket]] = deque()
        if ":" in address[0]:
            self.address_family = socket.AF_INET6
        super().__init__(address, _Handler)
        self.hosts = HostPolicy(self.config, self.port)

    @property
    def port(self) -> int:
        """The bound TCP port."""
        return int(self.server_address[1])

    # ------------------------------------------------------------------ admission (accept loop)

    def process_request(self, request: Any, client_address: Any) -> None:
        """Admit a connection to a thread of its own, or answer 503 here when over a limit."""
        host = str(client_address[0])
        cfg = self.config
        reason = None
        with self._lock:
            if self.connections >= cfg.max_connections:
                reason = f"{cfg.max_connections} connections open"
            elif self._conns_by_host[host] >= cfg.max_connections_per_host:
                reason = f"{cfg.max_connections_per_host} connections open from {host}"
            else:
                self._conns[request] = _Conn(host)
                self.connections += 1
                self._conns_by_host[host] += 1
                self.peak_threads = max(self.peak_threads, self.connections + self.streams)
        if reason is not None:
            self.state.count_error("http.busy", f"refused a connection from {host}: {reason}")
            self._refuse(request, f"the dashboard is busy ({reason}); try again in a moment")
            return
        super().process_request(request, client_address)

    def process_request_thread(self, request: Any, client_address: Any) -> None:
        """Serve one connection, then give its place back."""
        try:
            super().process_request_thread(request, client_address)
        finally:
            with self._lock:
                conn = self._conns.pop(request, None)
                if conn is not None:
                    if conn.stream:
                        self.streams -= 1
                        _decrement(self._streams_by_host, conn.host)
                    else:
                        self.connections -= 1
                        _decrement(self._conns_by_host, conn.host)

    def open_stream(self, request: Any) -> str | None:
        """Move a connection from the request pool to the event-stream pool.

        Returns:
            None when it may stream; else why not (a limit reached).
        """
        cfg = self.config
        with self._lock:
            conn = self._conns.get(request)
            if conn is None:
                return "not an admitted connection"
            if conn.stream:
                return None
            if self.streams >= cfg.max_clients:
                return f"{cfg.max_clients} pages open"
            if self._streams_by_host[conn.host] >= cfg.max_clients_per_host:
                return f"{cfg.max_clients_per_host} pages open from {conn.host}"
            conn.stream = True
            self.connections -= 1
            _decrement(self._conns_by_host, conn.host)
            self.streams += 1
            self._streams_by_host[conn.host] += 1
            return None

    def _refuse(self, sock: socket.socket, text: str) -> None:
        body = (text + "\n").encode()
        head = (
            "HTTP/1.1 503 Service Unavailable\r\n"
            "Content-Type: text/plain; charset=utf-8\r\n"
            f"Content-Length: {len(body)}\r\n"
            "Retry-After: 1\r\nConnection: close\r\n\r\n"
        ).encode()
        try:
            sock.setblocking(False)  # a few hundred bytes into a fresh socket never block
            sock.send(head + body)
            sock.shutdown(socket.SHUT_WR)
        except OSError:
            pass
        with self._lock:
            self._refused.append((time.monotonic(), sock))
            overflow = len(self._refused) > MAX_REFUSED
            old = self._refused.popleft()[1] if overflow else None
        if old is not None:
            _close_quietly(old)

    def service_actions(self) -> None:
        """Close refused connections once their answer had time to leave (accept loop)."""
        now = time.monotonic()
        due: list[socket.socket] = []
        with self._lock:
            while self._refused and now - self._refused[0][0] >= REFUSED_LINGER_S:
                due.append(self._refused.popleft()[1])
        for sock in due:
            _close_quietly(sock)

    def server_close(self) -> None:
        """Stop: wake every connection thread (its socket shut down), wait for them, close."""
        self.stopping.set()
        with self._lock:
            live = list(self._conns)
            refused = [s for _, s in self._refused]
            self._refused.clear()
        for sock in live:
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RDWR)
        for sock in refused:
            _close_quietly(sock)
        super().server_close()

    def handle_error(self, request: Any, client_address: Any) -> None:
        """A page that went away mid-request is routine; anything else is logged in full."""
        import sys

        exc = sys.exc_info()[1]
        if isinstance(exc, (ConnectionError, TimeoutError)):
            log.debug("event=client_gone client=%s error=%r", client_address, exc)
        else:
            log.exception("event=http_error client=%s", client_address)


def _decrement(counter: Counter[str], key: str) -> None:
    counter[key] -= 1
    if counter[key] <= 0:
        del counter[key]


def _close_quietly(sock: socket.socket) -> None:
    try:
        sock.setblocking(False)
        # Drain what the client sent, so that the close is a FIN, not a reset (bounded: a
        # client streaming bytes at us gets its reset).
        for _ in range(16):
            if not sock.recv(65536):
                break
    except OSError:
        pass
    with contextlib.suppress(OSError):
        sock.close()


class _HeadReader(io.RawIOBase):
    """The connection's input with a deadline on the whole request head.

    A socket timeout alone bounds each ``recv``: a client sending one byte every few seconds
    would hold its thread forever. Here every ``recv`` gets only the time left until the
    handler's deadline.
    """

    def __init__(self, handler: _Handler) -> None:
        super().__init__()
        self._h = handler

    def readable(self) -> bool:
        return True

    def readinto(self, b: Any) -> int:
        h = self._h
        sock = h.connection
        timeout = h.server.config.header_timeout_s
        if h.deadline is not None:
            left = h.deadline - time.monotonic()
            if left <= 0:
                h.timed_out = True
                raise TimeoutError(f"request head not complete within {timeout:g} s")
            sock.settimeout(left)
        try:
            n = sock.recv_into(b)
        except TimeoutError:
            h.timed_out = True
            raise TimeoutError(f"request head not complete within {timeout:g} s") from None
        h.head_bytes += n
        return n


class _Handler(BaseHTTPRequestHandler):
    server: DashboardHTTPServer
    protocol_version = "HTTP/1.1"
    # Headers and body leave in two writes: with Nagle on, a keep-alive client waits for the
    # peer's delayed ACK (~40 ms) before the body, which caps images at a few per second.
    disable_nagle_algorithm = True
    server_version = "perception-dashboard/1"

    deadline: float | None = None
    timed_out = False
    head_bytes = 0

    def setup(self) -> None:
        super().setup()
        self.rfile.close()  # the buffered socket file; a still-open one would keep the fd
        self.rfile = io.BufferedReader(_HeadReader(self))

    def handle_one_request(self) -> None:
        """One request, its head due within ``header_timeout_s`` from now."""
        cfg = self.server.config
        self.deadline = time.monotonic() + cfg.header_timeout_s
        self.timed_out, self.head_bytes = False, 0
        super().handle_one_request()
        if self.timed_out:
            self.close_connection = True
            host = self.client_address[0]
            if self.head_bytes:  # an idle keep-alive connection closing is routine
                self.server.state.count_error(
                    "http.slow_request",
                    f"{host}: request head not complete within {cfg.header_timeout_s:g} s "
                    f"({self.head_bytes} bytes)",
                )
                self._send_now(
                    b"HTTP/1.1 408 Request Timeout\r\nContent-Length: 0\r\n"
                    b"Connection: close\r\n\r\n"
                )
            else:
                log.debug("event=idle_close client=%s", host)

    def parse_request(self) -> bool:
        ok = super().parse_request()
        # The head is in: from here on only writes block, each for at most write_timeout_s.
        self.deadline = None
        self.connection.settimeout(self.server.config.write_timeout_s)
        return ok

    def _send_now(self, data: bytes) -> None:
        try:
            self.connection.setblocking(False)
            self.connection.send(data)
        except OSError:
            pass

    def log_message(self, format: str, *args: Any) -> None:
        log.debug("event=http client=%s %s", self.client_address[0], _redact(format % args))

    def do_GET(self) -> None:
        url = urlsplit(self.path)
        path = url.path
        try:
            if not self._host_ok():
                return
            if path not in PUBLIC_PATHS and not self._authorized(url.query):
                return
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

    def _host_ok(self) -> bool:
        """Refuse (421) a Host header the `HostPolicy` does not allow."""
        values = self.headers.get_all("Host") or []
        if not values:
            return True  # HTTP/1.0 without Host: not a browser, so no rebinding
        value = values[0] if len(values) == 1 else ", ".join(values)
        if len(values) == 1 and self.server.hosts.allows(value):
            return True
        shown = repr(value[:100])
        self.server.state.count_error(
            "http.host", f"{self.client_address[0]}: Host {shown} refused"
        )
        self.close_connection = True
        self._send(
            HTTPStatus.MISDIRECTED_REQUEST,
            (
                f"Host {shown} is not allowed: this dashboard answers only to the names it was "
                "started with (protection against DNS rebinding). Open it by one of those, or "
                "start it with --allow-host NAME.\n"
            ).encode(),
            "text/plain; charset=utf-8",
        )
        return False

    def _authorized(self, query: str) -> bool:
        """With a token configured: check ``Authorization: Bearer`` or ``?token=`` (401 if not)."""
        token = self.server.token
        if token is None:
            return True
        given: str | None = None
        scheme, _, credentials = self.headers.get("Authorization", "").partition(" ")
        if scheme.lower() == "bearer":
            given = credentials.strip()
        else:
            values = parse_qs(query).get("token")
            given = values[0] if values else None
        if given is not None and hmac.compare_digest(given.encode("utf-8", "replace"), token):
            return True
        problem = "no token" if given is None else "a wrong token"
        self.server.state.count_error(
            "http.auth", f"{self.client_address[0]}: {problem} for {urlsplit(self.path).path}"
        )
        self._send(
            HTTPStatus.UNAUTHORIZED,
            (
                f"this dashboard needs its access token ({problem} was given): open the page "
                "as http://HOST:PORT/#token=TOKEN, or send Authorization: Bearer TOKEN\n"
            ).encode(),
            "text/plain; charset=utf-8",
            extra={"WWW-Authenticate": 'Bearer realm="perception dashboard"'},
        )
        return False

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
        """Server-Sent Events: ``state`` every update interval, ``history`` when it changed.

        Each push doubles as the heartbeat: a page that stops reading fills the small send
        buffer, the next write blocks for ``write_timeout_s`` and the stream is closed.
        """
        srv = self.server
        refused = srv.open_stream(self.request)
        if refused is not None:
            srv.state.count_error(
                "http.streams", f"refused an event stream from {self.client_address[0]}: {refused}"
            )
            self.close_connection = True
            self._send(
                HTTPStatus.SERVICE_UNAVAILABLE,
                f"too many pages open ({refused})\n".encode(),
                "text/plain; charset=utf-8",
                extra={"Retry-After": "2"},
            )
            return
        state = srv.state
        pages = state.page_opened()
        self.close_connection = True
        client = self.client_address[0]
        log.info("event=page_open client=%s pages=%d", client, pages)
        try:
            self.connection.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, STREAM_SNDBUF_BYTES)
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
        except TimeoutError:
            log.info(
                "event=page_stalled client=%s write_timeout_s=%g",
                client,
                state.config.write_timeout_s,
            )
        except (BrokenPipeError, ConnectionResetError, OSError):
            pass
        finally:
            pages = state.page_closed()
            log.info("event=page_close client=%s pages=%d", client, pages)


def exposure_warning(config: DashboardConfig, port: int) -> str | None:
    """The warning for a dashboard reachable beyond this machine without a token, or None."""
    if not config.exposed or config.token is not None:
        return None
    return (
        f"listening on {config.host or '*'}:{port} without a token: anyone who can reach this "
        "port can watch the camera and the chair's state; set WHEELCHAIR_DASHBOARD_TOKEN, "
        "--token-file or --token (then open the page as http://HOST:PORT/#token=TOKEN)"
    )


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
        log.info(
            "event=dashboard_start url=%s robot=%s token=%s",
            self.url,
            robot,
            "yes" if self.config.token is not None else "no",
        )
        warning = exposure_warning(self.config, self.port)
        if warning is not None:
            log.warning("event=unauthenticated_exposure host=%s %s", self.config.host, warning)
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
        host = self.config.host.strip("[]")
        shown = "127.0.0.1" if _is_wildcard(host) else host
        if ":" in shown:
            shown = f"[{shown}]"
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
    from wheelchair_perception.plumbing.bus import add_log_arg, add_zenoh_args

    ap = argparse.ArgumentParser(prog="perception dashboard", description=__doc__)
    ap.add_argument("--config", type=Path, default=None, help="DashboardConfig JSON file")
    ap.add_argument("--port", type=int, default=None, help="HTTP port (default 8080)")
    ap.add_argument(
        "--host",
        default=None,
        help="HTTP bind address (default 127.0.0.1; anything else warns unless a token is set)",
    )
    ap.add_argument(
        "--allow-host",
        action="append",
        default=[],
        metavar="NAME[:PORT]",
        help="also answer requests for this Host name (repeatable; localhost, 127.0.0.1, "
        "[::1] and --host always are; any other name is refused with 421 against DNS rebinding)",
    )
    ap.add_argument(
        "--token",
        default=None,
        help="access token of the API and event stream (visible in `ps`: prefer --token-file "
        "or the WHEELCHAIR_DASHBOARD_TOKEN environment variable)",
    )
    ap.add_argument(
        "--token-file",
        type=Path,
        default=None,
        help="file whose first line is the access token",
    )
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
    from wheelchair_perception.plumbing.bus import open_session, setup_logging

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
        secret = args.token
        if secret is None and args.token_file is None:
            secret = token_from_env()
        config = DashboardConfig.load(
            args.config,
            token=secret,
            token_file=args.token_file,
            host=args.host,
            port=args.port,
            robot=args.robot,
            update_hz=args.update_hz,
            depth_max_m=args.depth_max_m,
            aliases=aliases,
            allow_hosts=tuple(args.allow_host) or None,
        )
    except ConfigError as exc:
        log.error("event=bad_config error=%s", exc)
        print(f"perception dashboard: error: {exc}", file=sys.stderr)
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
            print(f"perception dashboard: error: {exc}", file=sys.stderr)
            return 1
        warning = exposure_warning(config, dashboard.port)
        if warning is not None:
            print(f"perception dashboard: warning: {warning}", file=sys.stderr, flush=True)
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
