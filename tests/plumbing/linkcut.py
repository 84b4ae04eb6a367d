"""A loopback TCP relay whose links a test can cut and restore (a Zenoh link lost for a while).

Also a pytest plugin (tests/conftest.py's ``pytest_plugins``): the ``linked`` fixture.
"""

from __future__ import annotations

import contextlib
import socket
import threading
import time
from collections.abc import Callable, Iterator

import pytest
import zenoh
from wheelchair_perception.plumbing import bus
from wheelchair_perception.schemas.detections import DetectionSet
from wheelchair_perception.schemas.wire import encode

from tests.helpers import free_port, wait_for

# The connecting side retries every 0.2-0.5 s (set below); the heartbeat says the last sequence
# number within HEARTBEAT_S; Zenoh's queries (history, recovery) time out after 10 s by default.
# Every bound of these tests is that sum with a wide margin, for a loaded 2-core machine.
RETRY_MAX_S = 0.5
QUERY_TIMEOUT_S = 10.0
BOUND_S = 3 * (RETRY_MAX_S + bus.HEARTBEAT_S + QUERY_TIMEOUT_S)


class CuttableLink:
    """Relays ``127.0.0.1:port`` to ``127.0.0.1:target_port``, both ways, byte for byte.

    ``cut()`` closes every relayed connection and refuses new ones (accepted, then closed at
    once) until ``restore()``: to both Zenoh sessions the link is gone, as when a cable is
    pulled, and the connecting side reconnects by its own retry policy afterwards.

    Args:
        target_port: the port the real listener is on.
    """

    def __init__(self, target_port: int) -> None:
        self.target_port = target_port
        self._server = socket.socket()
        self._server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._server.bind(("127.0.0.1", 0))
        self._server.listen(8)
        self.port = int(self._server.getsockname()[1])
        self._open = threading.Event()
        self._open.set()
        self._lock = threading.Lock()
        self._conns: list[socket.socket] = []
        self._closed = False
        threading.Thread(target=self._accept, name="linkcut-accept", daemon=True).start()

    @property
    def endpoint(self) -> str:
        """The Zenoh endpoint of the relay."""
        return f"tcp/127.0.0.1:{self.port}"

    def _accept(self) -> None:
        while True:
            try:
                client, _ = self._server.accept()
            except OSError:
                return  # closed
            if not self._open.is_set():
                client.close()
                continue
            try:
                upstream = socket.create_connection(("127.0.0.1", self.target_port), timeout=5)
                upstream.settimeout(None)
            except OSError:
                client.close()
                continue
            with self._lock:
                self._conns += [client, upstream]
            for src, dst in ((client, upstream), (upstream, client)):
                threading.Thread(
                    target=self._pump, args=(src, dst), name="linkcut-pump", daemon=True
                ).start()

    @staticmethod
    def _pump(src: socket.socket, dst: socket.socket) -> None:
        try:
            while data := src.recv(65536):
                dst.sendall(data)
        except OSError:
            pass
        for s in (src, dst):
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)

    def cut(self) -> None:
        """Close every relayed connection and refuse new ones."""
        self._open.clear()
        with self._lock:
            conns, self._conns = self._conns, []
        for s in conns:
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)
            s.close()

    def restore(self) -> None:
        """Accept connections again."""
        self._open.set()

    def close(self) -> None:
        """Cut, and stop listening."""
        self.cut()
        self._server.close()


def connecting_config(endpoint: str) -> zenoh.Config:
    """A peer that reaches the other side only through ``endpoint`` (no listener, no gossip)."""
    conf = bus.zenoh_config(connect=[endpoint])
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("scouting/gossip/enabled", "false")
    conf.insert_json5(
        "connect/retry",
        f"{{period_init_ms: 200, period_max_ms: {int(RETRY_MAX_S * 1000)}, "
        "period_increase_factor: 2}",
    )
    return conf


def connected(session: zenoh.Session) -> bool:
    """True while the session has a peer."""
    return bool(list(session.info.peers_zid()))


@contextlib.contextmanager
def linked_sessions() -> Iterator[tuple[zenoh.Session, zenoh.Session, CuttableLink]]:
    """(listening side, connecting side, the cuttable link between them), closed after."""
    port = free_port()
    a = zenoh.open(bus.zenoh_config(listen=[f"tcp/127.0.0.1:{port}"]))
    link = CuttableLink(port)
    b = zenoh.open(connecting_config(link.endpoint))
    try:
        wait_for(lambda: connected(a), BOUND_S, "the two sessions linked")
        yield a, b, link
    finally:
        b.close()
        a.close()
        link.close()


def wait_matched(session: zenoh.Session, key: str) -> None:
    """Wait until ``session`` knows a subscriber of ``key`` (a sample put before is lost)."""
    probe = session.declare_publisher(key)
    try:
        wait_for(lambda: probe.matching_status, BOUND_S, f"a subscriber of {key}")
    finally:
        probe.undeclare()


def cut_while(
    a: zenoh.Session, b: zenoh.Session, link: CuttableLink, publish: Callable[[], object]
) -> None:
    """Cut the link, call ``publish`` once both sides know it is down, restore the link."""
    link.cut()
    wait_for(lambda: not connected(a) and not connected(b), BOUND_S, "both sides unlinked")
    publish()
    link.restore()
    wait_for(lambda: connected(a), BOUND_S, "the sessions linked again")


@pytest.fixture
def linked() -> Iterator[tuple[zenoh.Session, zenoh.Session, CuttableLink]]:
    """(publishing side, subscribing side, the link between them that the test can cut)."""
    with linked_sessions() as sessions:
        yield sessions


def dets(seq: int) -> bytes:
    """The payload of DetectionSet ``seq``, stamped now."""
    return encode(DetectionSet(seq=seq, stamp_ns=time.time_ns()))
