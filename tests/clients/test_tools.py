"""The command-line tools against a running service: echo, query, record (→ replay)."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

from wheelchair_perception.drivers.replay import ReplaySource

from tests.helpers import (
    REPO,
    Listener,
    start_capture,
    start_serve,
    stop,
    wait_for,
    wait_ready,
)


def _run(*args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "wheelchair_perception.cli", *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def test_echo_query_and_record_against_a_live_service(
    room_model: Path, room_recording: Path, hub: Listener, tmp_path: Path
) -> None:
    config = {"workers": 1, "max_age_ms": 3000, "tracker": {"ttl_s": 5.0}}
    serve = start_serve(room_model, hub, tmp_path, config=config)
    capture = None
    try:
        wait_ready(hub, 1, serve, tmp_path / "serve.log")
        capture = start_capture(room_recording, hub, tmp_path / "capture.log", "--loop")
        wait_for(lambda: len(hub.sets) >= 3, 60, "DetectionSets")

        echo = _run(
            "echo",
            "wheelchair/jiaolong/perception/detections",
            "--json",
            "--count",
            "3",
            "--duration",
            "30",
            "--connect",
            hub.endpoint,
        )
        assert echo.returncode == 0, echo.stderr
        lines = [json.loads(x) for x in echo.stdout.splitlines()]
        assert len(lines) == 3 and all(x["schema"] == "DetectionSet" for x in lines)

        query = _run("query", "--json", "--connect", hub.endpoint)
        assert query.returncode == 0, query.stderr
        labels = {d["label"] for d in json.loads(query.stdout)["detections"]}
        assert "desk" in labels

        out = tmp_path / "recorded"
        rec = _run(
            "record", str(out), "--frames", "5", "--duration", "30", "--connect", hub.endpoint
        )
        assert rec.returncode == 0, rec.stderr
        assert "recorded 5 frames" in rec.stdout
        with ReplaySource(out, realtime=False) as src:
            frames = list(src)
        assert len(frames) >= 5 and frames[0].intrinsics.width == 640
        assert (out / "detections.jsonl").exists()
        assert not list(tmp_path.glob(".recorded.partial-*")), "nothing half-written remains"

        missing = _run("query", "bed", "--timeout", "1", "--connect", hub.endpoint)
        assert missing.returncode == 1 and "no live detection" in missing.stderr
    finally:
        if capture is not None:
            stop(capture, signal.SIGINT)
        assert stop(serve, signal.SIGTERM) == 0


def test_record_refuses_an_existing_directory(tmp_path: Path) -> None:
    (tmp_path / "exists").mkdir()
    r = _run("record", str(tmp_path / "exists"), "--duration", "0.1")
    assert r.returncode == 2 and "already exists" in r.stderr
