"""``perception capture ros2``: CDR Image + CameraInfo from the bridge layout → RgbdFrames."""

from __future__ import annotations

import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from wheelchair_perception.drivers.errors import DriverError, EndOfStream
from wheelchair_perception.drivers.ros2 import Ros2Source
from wheelchair_perception.plumbing import ros2msgs
from wheelchair_perception.schemas import keys
from wheelchair_perception.schemas.frames import CameraIntrinsics, RgbdFrame
from wheelchair_perception.schemas.wire import decode

from tests.helpers import WORKER_START_S, Listener, free_port, one_line_error, perception, stop

H, W = 24, 32
INTR = CameraIntrinsics(fx=40.0, fy=41.0, cx=15.5, cy=11.5, width=W, height=H)
T0 = 1_700_000_000_000_000_000
PERIOD = 33_333_333
TOPICS = {
    "color": "/camera/color/image_raw",
    "depth": "/camera/aligned_depth_to_color/image_raw",
    "info": "/camera/color/camera_info",
}


def _color(stamp: int, value: int = 200, encoding: str = "rgb8") -> bytes:
    rgb = np.zeros((H, W, 3), np.uint8)
    rgb[..., 0] = value  # red, in RGB order
    arr = rgb if encoding == "rgb8" else rgb[..., ::-1].copy()
    return ros2msgs.serialize(ros2msgs.image_msg(arr, encoding, stamp, "cam"), ros2msgs.IMAGE)


def _depth_mm(stamp: int, mm: int) -> bytes:
    d = np.full((H, W), mm, np.uint16)
    d[0, 0] = 0
    return ros2msgs.serialize(ros2msgs.image_msg(d, "16UC1", stamp, "cam"), ros2msgs.IMAGE)


def _depth_m(stamp: int, metres: float) -> bytes:
    d = np.full((H, W), metres, np.float32)
    d[0, 0] = np.nan
    d[0, 1] = 0.0
    d[0, 2] = np.inf
    return ros2msgs.serialize(ros2msgs.image_msg(d, "32FC1", stamp, "cam"), ros2msgs.IMAGE)


def _info(intr: CameraIntrinsics = INTR) -> bytes:
    return ros2msgs.serialize(ros2msgs.camera_info_msg(intr, T0, "cam"), ros2msgs.CAMERA_INFO)


def _source(**kw: object) -> Ros2Source:
    return Ros2Source(
        None,
        color_topic=TOPICS["color"],
        depth_topic=TOPICS["depth"],
        info_topic=TOPICS["info"],
        read_timeout_s=kw.pop("read_timeout_s", 0.5),  # type: ignore[arg-type]
        **kw,  # type: ignore[arg-type]
    )


def test_pairs_by_nearest_stamp_and_converts_encodings() -> None:
    src = _source()
    src.push("info", _info())
    for i in range(4):
        t = T0 + i * PERIOD
        src.push("color", _color(t, value=10 * (i + 1), encoding="rgb8" if i % 2 else "bgr8"))
    # Depth 3 ms after the first two colour images, in millimetres then in metres; none within
    # half a period (16.7 ms) of the third; the fourth's nearest is 2 ms before it, the stray
    # 20 ms after the third is farther from it.
    src.push("depth", _depth_mm(T0 + 3_000_000, 1500))
    src.push("depth", _depth_m(T0 + PERIOD + 3_000_000, 2.25))
    src.push("depth", _depth_mm(T0 + 2 * PERIOD + 20_000_000, 999))
    src.push("depth", _depth_mm(T0 + 3 * PERIOD - 2_000_000, 1700))
    frames = [src.read() for _ in range(3)]
    assert [f.stamp_ns for f in frames] == [T0, T0 + PERIOD, T0 + 3 * PERIOD]
    assert src.unpaired == 2  # the third colour image and the stray depth
    for i, f in zip((0, 1, 3), frames, strict=True):
        assert f.intrinsics == INTR and f.depth_shape == (H, W)
        assert tuple(f.color_array()[5, 5]) == (0, 0, 10 * (i + 1))  # BGR: red last
    d0, d1, d3 = (f.depth_array() for f in frames)
    assert d0[0, 0] == 0 and d0[5, 5] == 1500
    assert d1[5, 5] == 2250 and list(d1[0, :3]) == [0, 0, 0]  # NaN, 0, inf: no reading
    assert d3[5, 5] == 1700
    assert src.rate_hz == pytest.approx(30.0, rel=1e-6)
    assert not src.bad.counts


def test_bad_messages_are_counted_and_never_stop_the_source() -> None:
    src = _source()
    src.push("info", b"\x00\x01\x00\x00garbage")
    src.push("info", _info())
    src.push("color", b"not cdr")
    mono = ros2msgs.image_msg(np.zeros((H, W), np.uint16), "16UC1", T0, "cam")
    src.push("color", ros2msgs.serialize(mono, ros2msgs.IMAGE))  # a depth encoding as colour
    short = ros2msgs.image_msg(np.zeros((H, W, 3), np.uint8), "rgb8", T0, "cam")
    short.data = short.data[:100]
    src.push("color", ros2msgs.serialize(short, ros2msgs.IMAGE))
    small = ros2msgs.image_msg(np.zeros((H // 2, W, 3), np.uint8), "rgb8", T0 + PERIOD, "cam")
    src.push("color", ros2msgs.serialize(small, ros2msgs.IMAGE))
    src.push("depth", _depth_mm(T0 + PERIOD, 1000))
    src.push("color", _color(T0 + 2 * PERIOD))
    src.push("depth", _depth_mm(T0 + 2 * PERIOD, 1234))
    frame = src.read()
    assert frame.stamp_ns == T0 + 2 * PERIOD and frame.depth_array()[3, 3] == 1234
    assert src.bad.counts == {
        "info.malformed": 1,
        "color.malformed": 3,
        "size_mismatch": 1,
    }


def test_a_read_without_camera_info_names_what_is_missing() -> None:
    src = _source(read_timeout_s=0.3)
    src.push("color", _color(T0))
    src.push("depth", _depth_mm(T0, 1000))
    with pytest.raises(DriverError, match=r"no valid CameraInfo on /camera/color/camera_info"):
        src.read()
    src.push("info", _info())
    assert src.read().stamp_ns == T0  # the pair waited for it


def test_a_stop_ends_a_waiting_read() -> None:
    ev = threading.Event()
    src = _source(read_timeout_s=30.0, stop=ev)
    threading.Timer(0.2, ev.set).start()
    with pytest.raises(EndOfStream):
        src.read()


def test_bad_topic_and_missing_mount_are_usage_errors() -> None:
    line = one_line_error(
        "capture", "ros2", "--color", "/a b", "--depth", "/d", "--info", "/i", "--no-mount"
    )
    assert line.startswith("perception capture ros2: error: topic '/a b'")
    line = one_line_error("capture", "ros2", "--color", "/c", "--depth", "/d", "--info", "/i")
    assert "--mount FILE is required" in line


def test_capture_process_publishes_frames_from_a_ros2_publisher(tmp_path: Path) -> None:
    hub = Listener(free_port())
    frames: list[RgbdFrame] = []
    lock = threading.Lock()

    def on_frame(sample: object) -> None:
        with lock:
            frames.append(decode(bytes(sample.payload.to_bytes()), RgbdFrame))  # type: ignore[attr-defined]

    sub = hub.session.declare_subscriber(keys.camera_rgbd(), on_frame)
    ns = "/bot1"  # the ROS bridge's namespace prefixes every key
    pubs = {s: hub.session.declare_publisher(ros2msgs.topic_key(t, ns)) for s, t in TOPICS.items()}
    log = tmp_path / "capture.log"
    args = ["capture", "ros2", "--no-mount", "--frames", "3", "--namespace", ns]
    for stream, topic in TOPICS.items():
        args += [f"--{stream}", topic]
    proc = perception(*args, "--connect", hub.endpoint, log=log)
    try:
        deadline = time.monotonic() + WORKER_START_S  # the harness's bound for a start
        i = 0
        while proc.poll() is None and time.monotonic() < deadline:
            t = time.time_ns()
            pubs["info"].put(_info())
            pubs["color"].put(_color(t, value=(i % 200) + 1))
            pubs["depth"].put(_depth_m(t + 1_000_000, 1.5))
            i += 1
            time.sleep(0.05)
        rc = proc.wait(timeout=15) if proc.poll() is None else proc.returncode
        assert rc == 0, log.read_text()  # it ends by itself once it has published 3 frames
    finally:
        if proc.poll() is None:
            stop(proc, signal.SIGINT)
        sub.undeclare()
        for p in pubs.values():
            p.undeclare()
        hub.close()
    with lock:
        got = list(frames)
    assert len(got) == 3, log.read_text()
    for f in got:
        assert f.intrinsics.fx == 40.0 and f.intrinsics.depth_scale == 1000.0
        assert f.depth_array()[5, 5] == 1500 and f.depth_array()[0, 0] == 0
        assert f.color_array()[5, 5, 2] > 0 and f.mount is None
    assert [f.seq for f in got] == [0, 1, 2]


def test_a_reader_that_falls_behind_keeps_the_newest_messages() -> None:
    src = _source()
    src.push("info", _info())
    for i in range(12):  # more than MAX_PENDING (8) before any read
        t = T0 + i * PERIOD
        src.push("color", _color(t))
        src.push("depth", _depth_mm(t, 1000 + i))
    assert src.dropped == 8  # 4 colour + 4 depth
    assert src.read().depth_array()[5, 5] == 1004
