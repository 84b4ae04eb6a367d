"""``perception capture --encoding lan``: compressed frames on Zenoh, lossless depth, and a
``perception serve`` that processes them like raw ones."""

from __future__ import annotations

import signal
import subprocess
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from wheelchair_perception.drivers.publish import DEFAULT_LAN_DEPTH, FrameEncoding, run_publisher
from wheelchair_perception.plumbing.children import perception_argv
from wheelchair_perception.schemas import keys
from wheelchair_perception.schemas.frames import RgbdFrame
from wheelchair_perception.schemas.wire import decode

from tests.helpers import (
    Listener,
    good_frames,
    start_capture,
    start_serve,
    stop,
    wait_for,
    wait_ready,
)


class _Session:
    """Just what run_publisher declares: publishers that keep what they are given."""

    def __init__(self) -> None:
        self.put: dict[str, list[bytes]] = {}

    def declare_publisher(self, key: str) -> Any:
        out = self.put.setdefault(key, [])
        return type("Pub", (), {"put": lambda _s, b: out.append(b), "undeclare": lambda _s: None})()

    def liveliness(self) -> Any:
        token = type("Token", (), {"undeclare": lambda _s: None})()
        return type("Live", (), {"declare_token": lambda _s, _k: token})()


class _Frames:
    def __init__(self, frames: list[RgbdFrame]) -> None:
        self.frames = list(frames)

    def read(self) -> RgbdFrame:
        from wheelchair_perception.drivers.errors import EndOfStream

        if not self.frames:
            raise EndOfStream()
        return self.frames.pop(0)


@pytest.mark.parametrize("lan_depth", ["rvl", "png"])
def test_run_publisher_codes_frames_as_asked(room_recording: Path, lan_depth: str) -> None:
    frames = good_frames(room_recording, 4)
    session = _Session()
    coding = FrameEncoding(depth=lan_depth, color="jpeg", jpeg_quality=70)  # type: ignore[arg-type]
    n = run_publisher(
        session,
        _Frames(frames),  # type: ignore[arg-type]
        robot="jiaolong",
        rate_hz=None,
        stop=threading.Event(),
        encoding=coding,
    )
    assert n == len(frames)
    payloads = session.put[keys.camera_rgbd()]
    for want, payload in zip(frames, payloads, strict=True):
        got = decode(payload, RgbdFrame)
        assert (got.depth_encoding, got.color_encoding) == (lan_depth, "jpeg")
        assert len(payload) < (len(want.depth) + len(want.color)) / 4
        np.testing.assert_array_equal(got.depth_array(), want.depth_array())
        err = np.abs(got.color_array().astype(np.int16) - want.color_array()).mean()
        assert err < 8.0  # JPEG at quality 70 on rendered rooms: a few grey levels


def test_a_bad_jpeg_quality_is_a_usage_error(room_recording: Path) -> None:
    args = ("capture", "replay", str(room_recording), "--encoding", "lan", "--jpeg-quality", "101")
    r = subprocess.run(perception_argv(*args), capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip().splitlines()[-1] == (
        "perception capture replay: error: argument --jpeg-quality: '101': "
        "expected an integer from 1 to 100"
    )


@pytest.mark.timeout(300)
def test_serve_processes_lan_frames(
    room_model: Path, room_recording: Path, hub: Listener, tmp_path: Path
) -> None:
    """The capture publishes png + jpeg; a remote viewer decodes them losslessly (depth), and
    serve's workers (tracked mode: the tracker, a recognizer, the 3D helpers) detect as on raw."""
    got: list[RgbdFrame] = []
    lock = threading.Lock()

    def on_frame(sample: Any) -> None:
        with lock:
            got.append(decode(bytes(sample.payload.to_bytes()), RgbdFrame))

    sub = hub.session.declare_subscriber(keys.camera_rgbd(), on_frame)
    config = {"workers": 2, "max_age_ms": 2000, "tracker": {"ttl_s": 3.0}}
    serve = start_serve(room_model, hub, tmp_path, config=config)
    capture = None
    try:
        wait_ready(hub, 2, serve, tmp_path / "serve.log")
        capture = start_capture(
            room_recording, hub, tmp_path / "capture.log", "--loop", "--encoding", "lan"
        )
        wait_for(lambda: len(hub.sets) >= 12, 90, "DetectionSets from LAN-coded frames")
        assert stop(capture, signal.SIGINT) == 0, (tmp_path / "capture.log").read_text()[-2000:]
        capture = None
    finally:
        if capture is not None:
            stop(capture, signal.SIGKILL)
        assert stop(serve, signal.SIGTERM, timeout_s=60) == 0
        sub.undeclare()
    with hub.lock:
        sets = list(hub.sets)
        metrics = list(hub.metrics)
    assert {d.label for s in sets for d in s.detections} & {"desk", "door", "bed", "cabinet"}
    errors = {k: v for m in metrics if m.component == "perception" for k, v in m.errors.items()}
    assert not any(k.startswith("worker_") or k == "wire" for k in errors), errors
    want = {f.seq: f for f in good_frames(room_recording, 1000)}
    with lock:
        frames = list(got)
    coded = {(f.depth_encoding, f.color_encoding) for f in frames}
    assert frames and coded == {(DEFAULT_LAN_DEPTH, "jpeg")}
    for f in frames[:5]:
        np.testing.assert_array_equal(f.depth_array(), want[f.seq % len(want)].depth_array())
