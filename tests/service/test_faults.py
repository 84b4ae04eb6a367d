"""Faults: a worker killed mid-stream is replaced; a restarted capture is picked up again.

Every time bound here follows from the service's configured timeouts (or from the harness's
bound for a worker's start), never from how fast a quiet machine is: they hold with two
CPU-bound processes beside them (tests/README.md, ``make test-loaded``).
"""

from __future__ import annotations

import contextlib
import signal
import time
from pathlib import Path

import msgpack
import psutil
import zenoh
from wheelchair_perception.schemas import keys
from wheelchair_perception.schemas.wire import encode
from wheelchair_perception.service.daemon.config import ServeConfig

from tests.helpers import (
    WORKER_START_S,
    Listener,
    children_of,
    good_frames,
    start_capture,
    start_serve,
    stop,
    wait_for,
    wait_ready,
)

#: A worker silent this long on a frame is replaced (ServeConfig default): so a live service
#: answers every frame within it, however loaded the machine.
RESULT_TIMEOUT_S = ServeConfig().result_timeout_s
#: Metrics are published this often: a count shows up within it.
METRICS_S = ServeConfig().metrics_period_s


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
    max_age_ms = 2000.0
    serve = start_serve(
        room_model, hub, tmp_path, "--workers", "2", "--max-age-ms", str(max_age_ms)
    )
    capture = None
    try:
        wait_ready(hub, 2, serve, tmp_path / "serve.log")
        capture = start_capture(room_recording, hub, tmp_path / "capture.log", "--loop")
        wait_for(lambda: len(hub.sets) >= 5, 5 * RESULT_TIMEOUT_S, "the first DetectionSets")
        victim = workers_of(serve.pid)[0]
        t_kill = time.time_ns()
        psutil.Process(victim).send_signal(signal.SIGKILL)
        # While the tracking worker is replaced the recognizer runs whole frames; it is niced
        # (19), so beside two busy processes it gets ~1 % of a core and its results come too
        # late to publish: what bounds the gap is the replacement's start.
        wait_for(
            lambda: any(s.published_ns > t_kill for s in hub.sets),
            WORKER_START_S + max_age_ms / 1e3,
            "a DetectionSet published after the kill",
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
            WORKER_START_S,
            "the replacement worker's liveliness",
        )
        n = len(hub.sets)
        wait_for(lambda: len(hub.sets) >= n + 5, 5 * RESULT_TIMEOUT_S, "publication to go on")
        with hub.lock:
            stamps = [s.stamp_ns for s in hub.sets]
            late = [s for s in hub.sets if s.published_ns - s.stamp_ns > max_age_ms * 1e6]
        assert len(stamps) == len(set(stamps)), "a frame was processed twice"
        assert stamps == sorted(stamps)
        # Dropped at publication instead (counted in stale): the detection of a frame
        # dispatched in time but done late (the loaded machine of the issue: 2.1 s).
        assert not late, f"a detection older than max_age_ms was published: {late[0]}"
        assert serve.poll() is None
    finally:
        if capture is not None:
            stop(capture, signal.SIGINT)
        assert stop(serve, signal.SIGTERM) == 0, (tmp_path / "serve.log").read_text()[-3000:]


def test_a_result_older_than_max_age_is_not_published(
    room_model: Path,
    room_recording: Path,
    hub: Listener,
    tmp_path: Path,
) -> None:
    """A frame young enough to dispatch whose result is too old when done: dropped, counted."""
    max_age_s, work_s = 10.0, 1.0
    config = {"workers": 1, "max_age_ms": max_age_s * 1e3, "simulate_work_ms": work_s * 1e3}
    serve = start_serve(room_model, hub, tmp_path, config=config)
    frame = good_frames(room_recording, 1)[0]
    pub = hub.session.declare_publisher(
        keys.camera_rgbd(), congestion_control=zenoh.CongestionControl.BLOCK
    )
    try:
        wait_ready(hub, 1, serve, tmp_path / "serve.log")
        # Fresh: published. Every wait is a worker's answer (within result_timeout_s) plus
        # the next Metrics.
        fresh = encode(frame.model_copy(update={"seq": 1, "stamp_ns": time.time_ns()}))
        pub.put(fresh)
        stamp = msgpack.unpackb(fresh)["stamp_ns"]
        wait_for(
            lambda: any(s.stamp_ns == stamp for s in hub.sets),
            RESULT_TIMEOUT_S,
            "the fresh frame's DetectionSet",
        )
        # Stamped work_s less than max_age ago: dispatched (the worker is idle), but its
        # result, done at least work_s later, is older than max_age.
        old_ns = time.time_ns() - int((max_age_s - work_s) * 1e9)
        pub.put(encode(frame.model_copy(update={"seq": 2, "stamp_ns": old_ns})))
        wait_for(
            lambda: bool(hub.metrics) and hub.metrics[-1].stale == 1,
            RESULT_TIMEOUT_S + 2 * METRICS_S,
            "the late result to be counted",
        )
        m = hub.metrics[-1]
        with hub.lock:
            seqs = [s.seq for s in hub.sets]
        assert seqs == [1], f"only the fresh frame is published: {seqs}"
        assert m.frames_out == 1 and not m.errors, m
    finally:
        pub.undeclare()
        rc = stop(serve, signal.SIGTERM)
    log = (tmp_path / "serve.log").read_text()
    assert rc == 0, log[-3000:]
    # Counted as a result too old to publish, not as a frame too old to dispatch.
    assert " stale=1 stale_results=1 " in log, log[-3000:]


def _taken_in(hub: Listener) -> tuple[int, int]:
    """(frames received, frames published or dropped by latest-frame-wins), last Metrics."""
    if not hub.metrics:
        return 0, 0
    m = hub.metrics[-1]
    return m.frames_in, m.frames_out + m.dropped


def test_restarted_capture_is_picked_up(
    room_model: Path,
    room_recording: Path,
    hub: Listener,
    tmp_path: Path,
) -> None:
    # Any frame the worker answers (within result_timeout_s, or it is replaced) is published:
    # one waits at most for the frame before it and its own.
    max_age_s = 2 * RESULT_TIMEOUT_S
    serve = start_serve(
        room_model, hub, tmp_path, "--workers", "1", "--max-age-ms", str(max_age_s * 1e3)
    )
    try:
        wait_ready(hub, 1, serve, tmp_path / "serve.log")
        for run in range(2):
            t_run = time.time_ns()
            in0, out0 = _taken_in(hub)
            capture = start_capture(
                room_recording, hub, tmp_path / f"capture{run}.log", "--frames", "10"
            )
            assert capture.wait(timeout=WORKER_START_S) == 0
            # Its first frame (seq 0 again) finds the worker idle: it is processed.
            wait_for(
                lambda t=t_run: any(s.seq == 0 and s.stamp_ns >= t for s in hub.sets),
                max_age_s,
                f"the first DetectionSet of capture run {run}",
            )
            # Each of its 10 frames is published or dropped (latest-frame-wins), none lost.
            wait_for(
                lambda i=in0, o=out0: _taken_in(hub) == (i + 10, o + 10),
                max_age_s + 2 * METRICS_S,
                f"the 10 frames of run {run} accounted for",
            )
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
        # The worker locates the objects itself, answering each frame within
        # result_timeout_s (else it would be replaced: worker_died, checked below).
        wait_for(
            lambda: sum(1 for s in hub.sets if s.published_ns > t_kill and s.detections) >= 5,
            5 * RESULT_TIMEOUT_S,
            "located detections published after the helpers died",
        )
        wait_for(
            lambda: len(helpers()) == 2 and not set(helpers()) & set(victims),
            WORKER_START_S,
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
