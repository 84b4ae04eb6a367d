"""capture → serve → subscribers, over real Zenoh sessions on loopback, in real processes."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil
import zenoh
from wheelchair_perception.drivers.replay import read_tum_list
from wheelchair_perception.plumbing.bus import zenoh_config
from wheelchair_perception.schemas import keys
from wheelchair_perception.schemas.detections import Detection
from wheelchair_perception.schemas.wire import decode

from tests.helpers import (
    REPO,
    Listener,
    children_of,
    perception,
    start_capture,
    start_serve,
    stop,
    wait_for,
    wait_ready,
)


def test_capture_serve_subscribe_query_and_clean_shutdown(
    room_model: Path, room_recording: Path, hub: Listener, tmp_path: Path
) -> None:
    config = {"workers": 2, "max_age_ms": 2000, "tracker": {"ttl_s": 3.0}}
    serve = start_serve(room_model, hub, tmp_path, config=config)
    capture = None
    try:
        wait_ready(hub, 2, serve, tmp_path / "serve.log")
        ext = subprocess.Popen(
            [
                sys.executable,
                str(REPO / "tests/service/external_subscriber.py"),
                hub.endpoint,
                keys.detections(),
                str(REPO / "schemas/json/DetectionSet.json"),
                "3",
            ],
            cwd="/",
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            env={"PATH": "/usr/bin"},
        )
        time.sleep(1.0)
        capture = start_capture(room_recording, hub, tmp_path / "capture.log", "--loop")
        wait_for(lambda: len(hub.sets) >= 12, 90, "DetectionSets")

        # A late joiner asks for the latest detections by key while the stream runs.
        late = zenoh.open(zenoh_config(connect=[hub.endpoint]))
        try:
            time.sleep(0.5)
            replies = [r.ok for r in late.get(keys.latest(label="desk"), timeout=3) if r.ok]
            everything = [r.ok for r in late.get(keys.latest(), timeout=3) if r.ok]
        finally:
            late.close()
        assert [decode(bytes(r.payload.to_bytes()), Detection).label for r in replies] == ["desk"]
        live = {str(r.key_expr).rsplit("/", 1)[-1] for r in everything}
        assert "desk" in live and live <= {"desk", "door", "bed", "cabinet", "box"}

        assert stop(capture, signal.SIGINT) == 0, (tmp_path / "capture.log").read_text()[-2000:]
        assert (
            "capture" not in hub.alive
            or wait_for(lambda: "capture" not in hub.alive, 5, "the capture token to go") is None
        )
        with hub.lock:
            sets = list(hub.sets)
        labels = {d.label for s in sets for d in s.detections}
        assert {"door", "desk"} <= labels, labels
        stamps = [s.stamp_ns for s in sets]
        assert stamps == sorted(stamps), "DetectionSets must arrive in frame order"
        assert len(set(stamps)) == len(stamps), "no frame is published twice"
        # Track ids over the first pass (the loop teleports the chair back to the start).
        n_rec = len(read_tum_list(room_recording / "rgb.txt"))
        desk = [
            d for s in sets if s.seq < n_rec for d in s.detections if d.label == "desk" and d.size_m
        ]
        assert desk and all(d.id > 0 for d in desk)
        ids = [d.id for d in desk]
        trace = [
            (s.seq, [(d.label, d.id, d.center_m, d.corners_px[0]) for d in s.detections])
            for s in sets
            if s.seq < n_rec
        ]
        assert len(set(ids)) == 1, f"the desk keeps one track id while the chair drives: {trace}"

        # Time-to-live: with the camera stopped, the latest entries are withdrawn.
        time.sleep(4.0)
        late = zenoh.open(zenoh_config(connect=[hub.endpoint]))
        try:
            time.sleep(0.5)
            assert not [r for r in late.get(keys.latest(), timeout=2) if r.ok]
        finally:
            late.close()

        out, _ = ext.communicate(timeout=60)
        lines = [json.loads(line) for line in out.decode().splitlines() if line.startswith("{")]
        assert ext.returncode == 0, out.decode()
        assert lines[-1] == {"own_modules_imported": []}
        assert all("error" not in line for line in lines), lines

        wait_for(lambda: len(hub.metrics) >= 2, 10, "Metrics")
        m = hub.metrics[-1]
        assert m.frames_out >= 10 and m.latency_ms is not None and "total" in m.stages
        # Worker processes only: multiprocessing's resource tracker exits by itself later.
        workers = [
            p
            for p in children_of(serve.pid)
            if "spawn_main" in " ".join(psutil.Process(p).cmdline())
        ]
        assert len(workers) >= 2
    finally:
        if capture is not None and capture.poll() is None:
            capture.kill()
        rc = stop(serve, signal.SIGTERM)
    assert rc == 0, (tmp_path / "serve.log").read_text()[-3000:]

    assert not [
        p
        for p in workers
        if psutil.pid_exists(p) and psutil.Process(p).status() != psutil.STATUS_ZOMBIE
    ], "orphan workers"
    wait_for(
        lambda: not (hub.alive & {"serve", "serve-worker-0", "serve-worker-1"}),
        10,
        "liveliness tokens to be withdrawn",
    )


def test_slow_worker_drops_frames_instead_of_queueing(
    room_model: Path, room_recording: Path, hub: Listener, tmp_path: Path
) -> None:
    slow = {"simulate_work_ms": 400, "workers": 1, "max_age_ms": 5000}
    serve = start_serve(room_model, hub, tmp_path, config=slow)
    try:
        wait_ready(hub, 1, serve, tmp_path / "serve.log")
        capture = start_capture(room_recording, hub, tmp_path / "capture.log", rate_hz=30)
        assert capture.wait(timeout=60) == 0, (tmp_path / "capture.log").read_text()[-2000:]
        wait_for(
            lambda: len(hub.metrics) >= 1 and hub.metrics[-1].frames_in >= 25,
            10,
            "the service to count the frames in",
        )
        time.sleep(1.5)
        with hub.lock:
            n_sets, m = len(hub.sets), hub.metrics[-1]
        # 30 frames in 1 s against 0.4 s a frame: most are dropped, none waits in a queue.
        assert m.dropped >= 20, m
        assert n_sets <= 8
        assert m.queue_depth <= 2
    finally:
        assert stop(serve, signal.SIGINT) == 0, (tmp_path / "serve.log").read_text()[-3000:]


def test_serve_refuses_a_missing_model(tmp_path: Path) -> None:
    proc = perception("serve", "--model", str(tmp_path / "nope"), log=tmp_path / "log")
    assert proc.wait(timeout=60) == 2
    assert "not found" in (tmp_path / "log").read_text()
