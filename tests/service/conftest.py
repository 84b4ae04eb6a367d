"""Fixtures of the service tests: the test's own Zenoh hub and a running service."""

from __future__ import annotations

import subprocess
import threading
from pathlib import Path
from typing import Any

import pytest
import zenoh

from schemas import keys
from schemas.detections import DetectionSet, Metrics
from schemas.wire import decode
from service.bus import zenoh_config
from tests.helpers import free_port, perception, wait_for


class Listener:
    """The test's own session: the hub the processes connect to, and a subscriber."""

    def __init__(self, port: int) -> None:
        zenoh.init_log_from_env_or("error")
        self.endpoint = f"tcp/127.0.0.1:{port}"
        self.session = zenoh.open(zenoh_config(listen=[self.endpoint]))
        self.sets: list[DetectionSet] = []
        self.metrics: list[Metrics] = []
        self.alive: set[str] = set()
        self.lock = threading.Lock()
        self.subs = [
            self.session.declare_subscriber(keys.detections(), self._on_sets),
            self.session.declare_subscriber(keys.metrics(), self._on_metrics),
            self.session.liveliness().declare_subscriber(
                keys.alive(), self._on_alive, history=True
            ),
        ]

    def _on_sets(self, sample: Any) -> None:
        with self.lock:
            self.sets.append(decode(bytes(sample.payload.to_bytes()), DetectionSet))

    def _on_metrics(self, sample: Any) -> None:
        with self.lock:
            self.metrics.append(decode(bytes(sample.payload.to_bytes()), Metrics))

    def _on_alive(self, sample: Any) -> None:
        name = str(sample.key_expr).rsplit("/", 1)[-1]
        with self.lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(name)
            else:
                self.alive.discard(name)

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()
        self.session.close()


@pytest.fixture()
def hub() -> Any:
    listener = Listener(free_port())
    yield listener
    listener.close()


def start_serve(model: Path, hub: Listener, tmp_path: Path, *extra: str) -> subprocess.Popen[bytes]:
    return perception(
        "serve",
        "--model",
        str(model),
        "--connect",
        hub.endpoint,
        "--log-level",
        "INFO",
        *extra,
        log=tmp_path / "serve.log",
    )


def wait_ready(hub: Listener, workers: int, proc: subprocess.Popen[bytes], log: Path) -> None:
    def ready() -> bool:
        assert proc.poll() is None, log.read_text()[-3000:]
        return {"serve", *(f"serve-worker-{i}" for i in range(workers))} <= hub.alive

    wait_for(ready, 90, "the service and its workers to declare liveliness")
