"""The dashboard's HTTP request handler: static files, API, images and the event stream."""

from __future__ import annotations

import hmac
import io
import logging
import socket
import time
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler
from importlib import resources
from typing import TYPE_CHECKING, Any
from urllib.parse import parse_qs, urlsplit

from . import enroll_http
from .access import redact

if TYPE_CHECKING:
    from .httpd import DashboardHTTPServer

log = logging.getLogger(__name__)

STATIC_FILES: dict[str, tuple[str, str]] = {
    "/": ("index.html", "text/html; charset=utf-8"),
    "/index.html": ("index.html", "text/html; charset=utf-8"),
    "/static/app.js": ("app.js", "text/javascript; charset=utf-8"),
    "/static/enroll.js": ("enroll.js", "text/javascript; charset=utf-8"),
    "/static/style.css": ("style.css", "text/css; charset=utf-8"),
}
"""URL path -> (file in static/, content type). Nothing else is served from disk."""

# Everything the page loads comes from this server; nothing external can sneak in.
CSP = (
    "default-src 'self'; img-src 'self' blob: data:; style-src 'self'; script-src 'self'; "
    "connect-src 'self'; frame-ancestors 'none'"
)


def load_static() -> dict[str, bytes]:
    """The page's files, read once from the installed package."""
    root = resources.files("wheelchair_perception.clients.dashboard") / "static"
    return {name: (root / name).read_bytes() for name, _ in set(STATIC_FILES.values())}


STREAM_SNDBUF_BYTES = 64 * 1024
"""Kernel send buffer of an event stream: a page that stops reading fills it within seconds
(state pushes are a few KiB at ``update_hz``), so the write timeout soon drops it."""

PUBLIC_PATHS = frozenset({*STATIC_FILES, "/api/depth-legend.png", "/healthz"})
"""Served without the token: the page's own code and a static colour strip, no data."""


class _HeadReader(io.RawIOBase):
    """The connection's input with a deadline on the whole request head.

    A socket timeout alone bounds each ``recv``: a client sending one byte every few seconds
    would hold its thread forever. Here every ``recv`` gets only the time left until the
    handler's deadline.
    """

    def __init__(self, handler: Handler) -> None:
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


class Handler(BaseHTTPRequestHandler):
    """One connection's requests (see `DashboardHTTPServer` for the limits)."""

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
        log.debug("event=http client=%s %s", self.client_address[0], redact(format % args))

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
            elif path in enroll_http.GET_PATHS:
                enroll_http.handle_get(self, path, url.query)
            else:
                self._send(HTTPStatus.NOT_FOUND, b"not found\n", "text/plain")
        except (BrokenPipeError, ConnectionResetError):
            self.close_connection = True

    def do_POST(self) -> None:
        """The write actions (enrolment), behind the same Host and token checks."""
        url = urlsplit(self.path)
        try:
            if not self._host_ok() or not self._authorized(url.query):
                self.close_connection = True  # the body is not read
                return
            if url.path in enroll_http.POST_PATHS:
                enroll_http.handle_post(self, url.path)
            else:
                self.close_connection = True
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
