"""Helpers for tests that run real processes and real Zenoh sessions on loopback."""

from __future__ import annotations

import json
import socket
import subprocess
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import zenoh
from wheelchair_perception.plumbing.bus import zenoh_config
from wheelchair_perception.plumbing.children import perception_argv, stop_child, unbuffered_env
from wheelchair_perception.plumbing.liveliness import apply_liveliness
from wheelchair_perception.schemas import keys
from wheelchair_perception.schemas.detections import DetectionSet, Metrics
from wheelchair_perception.schemas.frames import RgbdFrame
from wheelchair_perception.schemas.wire import decode

REPO = Path(__file__).resolve().parent.parent
#: How long a serve worker may take to start (imports, the model load, its 3D helpers), s: the
#: harness's bound for a start, so also for a replacement. Measured 15-25 s beside two busy
#: processes on two cores; the unit gives systemd 180 s (TimeoutStartSec).
WORKER_START_S = 90.0


def free_port() -> int:
    """A free TCP port on 127.0.0.1."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def perception(*args: str, log: Path | None = None) -> subprocess.Popen[bytes]:
    """Start ``perception ARGS…`` as a child process (output to ``log`` when given)."""
    out = open(log, "wb") if log else subprocess.DEVNULL  # noqa: SIM115 - owned by the child
    return subprocess.Popen(
        perception_argv(*args),
        cwd=REPO,
        env=unbuffered_env(),
        stdout=out,
        stderr=subprocess.STDOUT,
    )


def one_line_error(*args: str, timeout_s: float = 120.0) -> str:
    """Run ``perception ARGS`` to completion; it must exit 2 with one stderr line: that line."""
    r = subprocess.run(
        perception_argv(*args),
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=timeout_s,
    )
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    return lines[0]


def start_capture(
    recording: Path, hub: Listener, log: Path, *extra: str, rate_hz: float = 10
) -> subprocess.Popen[bytes]:
    """``perception capture replay RECORDING --rate R EXTRA…`` connected to the test's hub."""
    return perception(
        "capture",
        "replay",
        str(recording),
        "--rate",
        str(rate_hz),
        *extra,
        "--connect",
        hub.endpoint,
        log=log,
    )


def good_frames(recording: Path, n: int) -> list[RgbdFrame]:
    """The first ``n`` frames of a recording, decoded once (for tests that publish them)."""
    from wheelchair_perception.drivers.replay import ReplaySource

    src = ReplaySource(recording, realtime=False)
    with src:
        return [src.read() for _ in range(min(n, len(src)))]


def wait_for(cond: Callable[[], bool], timeout_s: float, what: str, step_s: float = 0.1) -> None:
    """Poll ``cond`` until true, or fail the test naming ``what``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return
        time.sleep(step_s)
    raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}")


def stop(proc: subprocess.Popen[bytes], sig: int, timeout_s: float = 15.0) -> int:
    """Send ``sig`` and wait; kill and fail if the process does not exit in time."""
    code = stop_child(proc, signals=(sig,), timeout_s=timeout_s, kill=False)
    if code is None:
        stop_child(proc, signals=(), timeout_s=0, kill_timeout_s=None)  # killed and reaped
        raise AssertionError(f"pid {proc.pid} did not exit within {timeout_s} s of {sig}")
    return code


def children_of(pid: int) -> list[int]:
    """Live descendant pids of ``pid``."""
    import psutil

    try:
        return [c.pid for c in psutil.Process(pid).children(recursive=True) if c.is_running()]
    except psutil.NoSuchProcess:
        return []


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
        with self.lock:
            apply_liveliness(self.alive, sample)

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()
        self.session.close()


def start_serve(
    model: Path, hub: Listener, tmp_path: Path, *extra: str, config: dict[str, Any] | None = None
) -> subprocess.Popen[bytes]:
    """``perception serve`` on the test's hub, logging to ``serve.log``; with ``config``, that
    ServeConfig (JSON, written to ``serve.json``) is passed as ``--config``."""
    if config is not None:
        (tmp_path / "serve.json").write_text(json.dumps(config))
        extra = (*extra, "--config", str(tmp_path / "serve.json"))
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

    wait_for(ready, WORKER_START_S, "the service and its workers to declare liveliness")
