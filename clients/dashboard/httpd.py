"""The dashboard's bounded threading HTTP server: admission, limits, refusals, shutdown."""

from __future__ import annotations

import contextlib
import logging
import socket
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass
from http.server import ThreadingHTTPServer
from typing import Any

from . import views
from .access import HostPolicy
from .enroll import Enroller
from .handler import Handler, load_static
from .state import DashboardState

log = logging.getLogger(__name__)

REFUSED_LINGER_S = 1.0
"""A refused connection is closed this long after its 503 (closing at once, with its request
unread, would reset the connection and lose the answer)."""

MAX_REFUSED = 256
"""Refused connections lingering at most; beyond, the oldest is closed at once."""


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
        enroller: enrolment from the page (None: its API says it is off).
    """

    daemon_threads = True
    allow_reuse_address = True
    request_queue_size = 64

    def __init__(
        self, address: tuple[str, int], state: DashboardState, enroller: Enroller | None = None
    ) -> None:
        self.state = state
        self.enroller = enroller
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
        super().__init__(address, Handler)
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
