"""Faults: a worker killed mid-stream is replaced; a restarted capture is picked up again."""

from __future__ import annotations

import contextlib
import signal
import time
from pathlib import Path

import psutil

from tests.helpers import (
    Listener,
    children_of,
    start_capture,
    start_serve,
    stop,
    wait_for,
    wait_ready,
)


def workers_of(pid: int) -> list[int]:
    """The worker processes of a service: its direct children (not multiprocessing's resource
    tracker, nor the tracking worker's own 3D helper)."""
    out = []
    for c in children_of(pid):
        try:
            p = psutil.Process(c)
            if p.ppid() == pid and "spawn_main" in " ".join(p.cmdline()):
                out.append(c)
        except psutil.NoSuchProcess:
            pass
    return out


def test_worker_killed_mid_stream_is_replaced(
    room_model: Path,
    room_recording: Path,
    hub: Listener,
    tmp_path: Path,
) -> None:
    serve = start_serve(room_model, hub, tmp_path, "--workers", "2", "--max-age-ms", "2000")
    capture = None
    try:
        wait_ready(hub, 2, serve, tmp_path / "serve.log")
        capture = start_capture(room_recording, hub, tmp_path / "capture.log", "--loop")
        wait_for(lambda: len(hub.sets) >= 5, 60, "the first DetectionSets")
        victim = workers_of(serve.pid)[0]
        t_kill = time.time_ns()
        psutil.Process(victim).send_signal(signal.SIGKILL)
        wait_for(
            lambda: any(s.published_ns > t_kill for s in hub.sets),
            2.0,
            "a DetectionSet published within 2 s of the kill",
        )
        wait_for(
            lambda: (
                len(workers_of(serve.pid)) == 2
                and victim not in workers_of(serve.pid)
                and hub.metrics
                and hub.metrics[-1].errors.get("worker_died", 0) >= 1
            ),
            30,
            "the dead worker to be counted and replaced",
        )
        wait_for(
            lambda: {"serve-worker-0", "serve-worker-1"} <= hub.alive,
            60,
            "the replacement worker's liveliness",
        )
        n = len(hub.sets)
        wait_for(lambda: len(hub.sets) >= n + 5, 30, "publication to go on")
        with hub.lock:
            stamps = [s.stamp_ns for s in hub.sets]
            late = [s for s in hub.sets if s.published_ns - s.stamp_ns > 2e9]
        assert len(stamps) == len(set(stamps)), "a frame was processed twice"
        assert stamps == sorted(stamps)
        assert not late, "a stale detection was published"
        assert serve.poll() is None
    finally:
        if capture is not None:
            stop(capture, signal.SIGINT)
        assert stop(serve, signal.SIGTERM) == 0, (tmp_path / "serve.log").read_text()[-3000:]


def test_restarted_capture_is_picked_up(
    room_model: Path,
    room_recording: Path,
    hub: Listener,
    tmp_path: Path,
) -> None:
    serve = start_serve(room_model, hub, tmp_path, "--workers", "1", "--max-age-ms", "2000")
    try:
        wait_ready(hub, 1, serve, tmp_path / "serve.log")
        for run in range(2):
            n = len(hub.sets)
            capture = start_capture(
                room_recording, hub, tmp_path / f"capture{run}.log", "--frames", "10"
            )
            assert capture.wait(timeout=60) == 0
            wait_for(lambda n=n: len(hub.sets) >= n + 3, 30, f"DetectionSets of capture run {run}")
    finally:
        assert stop(serve, signal.SIGTERM) == 0


def test_a_killed_3d_helper_is_covered_and_replaced(
    room_model: Path,
    room_recording: Path,
    hub: Listener,
    tmp_path: Path,
) -> None:
    """Tracked mode: the tracking worker's 3D helpers die → it locates the objects itself."""
    serve = start_serve(room_model, hub, tmp_path, "--workers", "2", "--max-age-ms", "2000")
    capture = None
    try:
        wait_ready(hub, 2, serve, tmp_path / "serve.log")

        def helpers() -> list[int]:
            out = []
            for w in workers_of(serve.pid):
                with contextlib.suppress(psutil.NoSuchProcess):
                    out += [c.pid for c in psutil.Process(w).children()]
            return out

        wait_for(lambda: len(helpers()) == 2, 30, "the tracking worker's two 3D helpers")
        capture = start_capture(room_recording, hub, tmp_path / "capture.log", "--loop")
        wait_for(lambda: any(s.detections for s in hub.sets), 60, "DetectionSets with detections")
        victims = helpers()
        t_kill = time.time_ns()
        for pid in victims:
            psutil.Process(pid).send_signal(signal.SIGKILL)
        wait_for(
            lambda: sum(1 for s in hub.sets if s.published_ns > t_kill and s.detections) >= 5,
            5.0,
            "located detections published after the helpers died",
        )
        wait_for(
            lambda: len(helpers()) == 2 and not set(helpers()) & set(victims),
            30,
            "two new helpers",
        )
        with hub.lock:
            seqs = [s.seq for s in hub.sets]
        assert seqs == sorted(seqs) and len(seqs) == len(set(seqs))
        assert not hub.metrics[-1].errors.get("worker_died"), hub.metrics[-1].errors
        last = helpers()
    finally:
        if capture is not None:
            stop(capture, signal.SIGINT)
        assert stop(serve, signal.SIGTERM) == 0, (tmp_path / "serve.log").read_text()[-3000:]
    alive = [
        p
        for p in last
        if psutil.pid_exists(p) and psutil.Process(p).status() != psutil.STATUS_ZOMBIE
    ]
    assert not alive, "orphan helpers"
