"""A loopback TCP relay whose links a test can cut and restore (a Zenoh link lost for a while)."""

from __future__ import annotations

import contextlib
import socket
import threading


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
