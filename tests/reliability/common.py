"""Shared pieces of the reliability tests: a hub session that records what the service says."""

from __future__ import annotations

import contextlib
import threading
import time
from typing import Any

import psutil
import zenoh
from wheelchair_perception.plumbing.bus import decode_sample, zenoh_config
from wheelchair_perception.plumbing.liveliness import apply_liveliness
from wheelchair_perception.schemas import keys
from wheelchair_perception.schemas.detections import DetectionSet, Metrics


class Hub:
    """The test's own Zenoh session: the hub processes connect to, and a recording subscriber.

    Args:
        port: loopback TCP port to listen on.
        robot: robot id of the key space.
    """

    def __init__(self, port: int, robot: str = keys.DEFAULT_ROBOT) -> None:
        zenoh.init_log_from_env_or("error")
        self.endpoint = f"tcp/127.0.0.1:{port}"
        self.session = zenoh.open(zenoh_config(listen=[self.endpoint]))
        self.lock = threading.Lock()
        self.sets: list[tuple[int, DetectionSet]] = []  # (receive time ns, message)
        self.metrics: dict[str, Metrics] = {}  # latest per component
        self.alive: set[str] = set()
        self.bad = 0
        self.keep_sets = True
        self.n_sets = 0
        self.on_set: Any = None
        self.subs = [
            self.session.declare_subscriber(keys.detections(robot), self._on_set),
            self.session.declare_subscriber(
                f"{keys.robot_prefix(robot)}/*/metrics", self._on_metrics
            ),
            self.session.liveliness().declare_subscriber(
                keys.alive(robot), self._on_alive, history=True
            ),
        ]

    def _on_set(self, sample: Any) -> None:
        now = time.time_ns()
        ds = decode_sample(sample, DetectionSet)
        with self.lock:
            if ds is None:
                self.bad += 1
                return
            self.n_sets += 1
            if self.keep_sets:
                self.sets.append((now, ds))
        if self.on_set is not None:
            self.on_set(now, ds)

    def _on_metrics(self, sample: Any) -> None:
        m = decode_sample(sample, Metrics)
        with self.lock:
            if m is None:
                self.bad += 1
            else:
                self.metrics[m.component] = m

    def _on_alive(self, sample: Any) -> None:
        with self.lock:
            apply_liveliness(self.alive, sample)

    def metric(self, component: str = "perception") -> Metrics | None:
        """The latest Metrics of ``component`` (None before the first)."""
        with self.lock:
            return self.metrics.get(component)

    def close(self) -> None:
        """Undeclare everything and close the session."""
        for s in self.subs:
            with contextlib.suppress(Exception):  # a closing session: nothing to undeclare
                s.undeclare()
        self.session.close()


def process_tree(pid: int) -> list[psutil.Process]:
    """``pid`` and its live descendants (the service and its workers)."""
    try:
        root = psutil.Process(pid)
        return [root, *root.children(recursive=True)]
    except psutil.NoSuchProcess:
        return []


def sample_tree(pid: int) -> dict[str, float]:
    """RSS (MiB), open file descriptors and threads of ``pid`` and its descendants.

    Returns:
        ``rss_mb`` (sum over the tree), ``rss_main_mb``, ``fds``, ``threads``, ``procs``.
    """
    rss = rss_main = 0.0
    fds = threads = procs = 0
    for p in process_tree(pid):
        try:
            with p.oneshot():
                r = p.memory_info().rss / 2**20
                fds += p.num_fds()
                threads += p.num_threads()
        except psutil.Error:
            continue
        rss += r
        procs += 1
        if p.pid == pid:
            rss_main = r
    return {"rss_mb": rss, "rss_main_mb": rss_main, "fds": fds, "threads": threads, "procs": procs}


class LoopPublisher:
    """A recording held in memory, re-published in a loop at a steady rate with fresh stamps.

    The soak's load generator: decoding PNGs at 30 Hz in a capture process competes with the
    workers for the two cores, so the frames are read once and only re-stamped (≈0.3 ms each).

    Args:
        session: an open Zenoh session.
        recording: TUM-layout folder.
        rate_hz: publication rate, Hz.
        robot: robot id.
    """

    def __init__(
        self,
        session: zenoh.Session,
        recording: Any,
        rate_hz: float,
        robot: str = keys.DEFAULT_ROBOT,
    ) -> None:
        from wheelchair_perception.drivers.replay import ReplaySource

        src = ReplaySource(recording, realtime=False, robot=robot)
        with src:
            self.frames = [src.read() for _ in range(len(src))]
        self.rate_hz = rate_hz
        self.pub = session.declare_publisher(keys.camera_rgbd(robot))
        self.sent = 0
        self.late = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="loop-publisher", daemon=True)

    def start(self) -> LoopPublisher:
        """Start publishing in a thread."""
        self._thread.start()
        return self

    def _run(self) -> None:
        from wheelchair_perception.schemas.wire import encode

        period = 1.0 / self.rate_hz
        due = time.monotonic()
        while not self._stop.is_set():
            frame = self.frames[self.sent % len(self.frames)]
            self.pub.put(
                encode(frame.model_copy(update={"seq": self.sent, "stamp_ns": time.time_ns()}))
            )
            self.sent += 1
            due += period
            delay = due - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            elif delay < -period:
                self.late += 1
                due = time.monotonic()

    def stop(self) -> int:
        """Stop and undeclare; the number of frames published."""
        self._stop.set()
        self._thread.join(timeout=5)
        self.pub.undeclare()
        return self.sent
