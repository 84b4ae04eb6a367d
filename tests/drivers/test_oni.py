""".oni playback: recordings made by OpenNI2's own recorder from its Dummy device."""

from __future__ import annotations

import itertools
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from wheelchair_perception.drivers.errors import DriverError, EndOfStream
from wheelchair_perception.drivers.oni import FILE_HEADER, RECORD_HEADER, OniFile
from wheelchair_perception.drivers.openni2 import OpenNI2Source
from wheelchair_perception.schemas import keys
from wheelchair_perception.schemas.frames import RgbdFrame
from wheelchair_perception.schemas.wire import decode

from tests.drivers.test_openni2 import needs_openni
from tests.helpers import REPO, Listener, perception, stop, wait_for

N_FRAMES = 20
RECORDER = Path(__file__).with_name("oni_recorder.py")

pytestmark = needs_openni


def _record(out: Path, n_frames: int, *, lossy: bool) -> dict[str, dict[int, np.ndarray]]:
    """Record ``out`` in a child process; return the frames it read, by device timestamp."""
    args = [sys.executable, str(RECORDER), str(out), str(n_frames)]
    # OpenNI2's own recorder (the Dummy driver, not our code) hung once in a loaded run of the
    # suite: it records in about 1 s, beside two busy loops too, so a run past 60 s is that
    # hang, and the recording is made again (at most three tries).
    for attempt in range(3):
        try:
            proc = subprocess.run(
                [*args, *(["--lossy"] if lossy else [])],
                cwd=REPO,
                env={"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"},
                capture_output=True,
                timeout=60,
            )
            break
        except subprocess.TimeoutExpired:
            if attempt == 2:
                raise
    assert proc.returncode == 0, proc.stderr.decode()[-2000:]
    seen: dict[str, dict[int, np.ndarray]] = {"depth": {}, "color": {}}
    with np.load(out.with_suffix(".npz")) as z:
        for key in z.files:
            kind, _index, stamp = key.split("_")
            seen[kind][int(stamp)] = z[key]
    return seen


@pytest.fixture(scope="module")
def lossless(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    out = tmp_path_factory.mktemp("oni") / "dummy.oni"
    return out, _record(out, N_FRAMES, lossy=False)


@pytest.fixture(scope="module")
def lossy(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    out = tmp_path_factory.mktemp("oni") / "dummy_jpeg.oni"
    return out, _record(out, 10, lossy=True)


def _device_stamp_offset(recorded: np.ndarray, live: dict[int, np.ndarray]) -> int:
    """The recorder restarts timestamps at 0: find the device stamp of the first recorded frame."""
    matches = [ts for ts, arr in live.items() if np.array_equal(arr, recorded)]
    assert len(matches) == 1, f"first recorded frame matches {len(matches)} device frames"
    return matches[0]


def test_index_of_a_dummy_recording(lossless: tuple[Path, dict[str, Any]]) -> None:
    path, _ = lossless
    with OniFile(path) as f:
        depth, color = f.stream("depth"), f.stream("color")
        assert depth is not None and color is not None
        assert (depth.codec, color.codec) == ("16zT", "NONE")
        assert (depth.width, depth.height, depth.fps) == (320, 240, 30)
        assert (color.width, color.height) == (320, 240)
        for s in (depth, color):
            # Every frame the finalized NodeAdded record declares is in the index, in order.
            assert len(s.frames) == s.declared_frames and len(s.frames) >= N_FRAMES
            ids = [r.frame_id for r in s.frames]
            assert ids == list(range(1, len(ids) + 1))
            stamps = [r.timestamp_us for r in s.frames]
            assert all(b > a for a, b in itertools.pairwise(stamps))


def test_playback_equals_what_the_device_produced(lossless: tuple[Path, dict[str, Any]]) -> None:
    path, live = lossless
    with OpenNI2Source(oni_file=path, realtime=False) as src:
        n = len(src)
        frames = list(src)
        recorded = src.recorded_stamps_us
    with OniFile(path) as f:
        n_depth = len(f.stream("depth").frames)  # type: ignore[union-attr]
        n_color = len(f.stream("color").frames)  # type: ignore[union-attr]
    assert len(frames) == n == min(n_depth, n_color) >= N_FRAMES
    assert [f.seq for f in frames] == list(range(n))
    f0 = frames[0]
    assert f0.depth_shape == (240, 320) and f0.color_shape == (240, 320, 3)
    assert f0.depth_array().dtype == np.uint16 and f0.color_array().dtype == np.uint8
    assert f0.intrinsics.depth_scale == 1000.0
    # Stamps keep the recorded spacing exactly.
    assert [f.stamp_ns - f0.stamp_ns for f in frames] == [
        (t - recorded[0]) * 1000 for t in recorded
    ]
    # OpenNI2's recorder restarts each stream's clock at that stream's first recorded frame.
    off_d = _device_stamp_offset(f0.depth_array(), live["depth"])
    off_c = _device_stamp_offset(f0.color_array(), live["color"])
    compared = 0
    for frame, t in zip(frames, recorded, strict=True):
        if off_d + t in live["depth"] and off_c + t in live["color"]:
            np.testing.assert_array_equal(frame.depth_array(), live["depth"][off_d + t])
            np.testing.assert_array_equal(frame.color_array(), live["color"][off_c + t])
            compared += 1
    # The recording process read most frames itself (a few may be overwritten before a read).
    assert compared >= N_FRAMES - 3
    assert any(frame.depth_array().max() > 0 for frame in frames)


def test_jpeg_color_and_compressed_depth(lossy: tuple[Path, dict[str, Any]]) -> None:
    path, live = lossy
    with OpenNI2Source(oni_file=path, realtime=False) as src:
        assert src.codecs == ("16zT", "JPEG")
        frames = list(src)
        recorded = src.recorded_stamps_us
    off_d = _device_stamp_offset(frames[0].depth_array(), live["depth"])
    # JPEG frames are not bit-exact: the device frame nearest in content gives the color clock.
    c0 = frames[0].color_array().astype(np.float64)
    off_c = min(live["color"], key=lambda ts: float(np.mean((live["color"][ts] - c0) ** 2)))
    checked = 0
    for frame, t in zip(frames, recorded, strict=True):
        if off_d + t not in live["depth"] or off_c + t not in live["color"]:
            continue
        np.testing.assert_array_equal(frame.depth_array(), live["depth"][off_d + t])
        want = live["color"][off_c + t].astype(np.float64)
        mse = float(np.mean((frame.color_array().astype(np.float64) - want) ** 2))
        # JPEG is lossy: measured ≈ 53 dB against the right device frame, while two successive
        # device frames differ by ≈ 35 dB, so 45 dB fails a bad decode or a one-frame slip.
        assert 10 * np.log10(255.0**2 / max(mse, 1e-12)) > 45.0
        checked += 1
    assert checked >= len(frames) - 3 > 0


def test_seek_and_loop(lossless: tuple[Path, dict[str, Any]]) -> None:
    path, _ = lossless
    with OpenNI2Source(oni_file=path, realtime=False) as src:
        first = list(src)
    n = len(first)
    with OpenNI2Source(oni_file=path, realtime=False, loop=True) as src:
        src.seek(5)
        assert src.read().depth == first[5].depth
        src.seek(0)
        looped = [src.read() for _ in range(n + 3)]
        with pytest.raises(DriverError, match=r"seek to 999 outside"):
            src.seek(999)
    assert [f.depth for f in looped[n:]] == [f.depth for f in first[:3]]
    assert [f.color for f in looped[n:]] == [f.color for f in first[:3]]
    stamps = [f.stamp_ns for f in looped]
    assert all(b > a for a, b in itertools.pairwise(stamps))
    with OpenNI2Source(oni_file=path, realtime=False) as src:
        for _ in range(n):
            src.read()
        with pytest.raises(EndOfStream, match=r"dummy\.oni"):
            src.read()


def test_realtime_follows_the_recorded_timing(lossless: tuple[Path, dict[str, Any]]) -> None:
    path, _ = lossless
    with OpenNI2Source(oni_file=path, realtime=True, speed=2.0) as src:
        t0 = time.monotonic()
        frames = [src.read() for _ in range(7)]
        elapsed = time.monotonic() - t0
    span_s = (frames[-1].stamp_ns - frames[0].stamp_ns) / 1e9
    assert span_s > 0
    # Real time never delivers a frame before its recorded time (scaled by the speed).
    assert elapsed >= span_s / 2.0


def _damaged(src: Path, dst: Path, edit: Any) -> Path:
    data = bytearray(src.read_bytes())
    edit(data)
    dst.write_bytes(bytes(data))
    return dst


def _first_new_data(data: bytearray) -> tuple[int, int, int]:
    """(record position, payload position, payload size) of the first depth NewData record."""
    pos = FILE_HEADER.size
    while True:
        _, rtype, node, fields, payload, _ = RECORD_HEADER.unpack_from(data, pos)
        if rtype == 0x0A and node == 1:
            return pos, pos + fields, payload
        pos += fields + payload


@pytest.mark.timeout(30)
def test_truncated_or_corrupt_files_are_clear_errors(
    lossless: tuple[Path, dict[str, Any]], tmp_path: Path
) -> None:
    path, _ = lossless
    size = path.stat().st_size

    def cut(at: int) -> Any:
        return lambda d: d.__delitem__(slice(at, None))

    cases: list[tuple[str, Any, str]] = [
        ("half.oni", cut(size // 3), r"half\.oni: truncated: record at byte \d+ needs"),
        ("header.oni", cut(10), r"header\.oni: not an ONI recording"),
        ("noend.oni", cut(_end_record(path)), r"noend\.oni: truncated: no End record"),
        (
            "magic.oni",
            lambda d: d.__setitem__(slice(FILE_HEADER.size, FILE_HEADER.size + 4), b"XXXX"),
            r"magic\.oni: corrupt: no record magic at byte 24",
        ),
    ]
    for name, edit, message in cases:
        bad = _damaged(path, tmp_path / name, edit)
        with pytest.raises(DriverError, match=message):
            OpenNI2Source(oni_file=bad).connect()

    def scramble_depth(d: bytearray) -> None:
        _, at, n = _first_new_data(d)
        d[at + n - 8 : at + n] = b"\xe9" * 8  # runs past the frame's pixel count

    bad = _damaged(path, tmp_path / "pixels.oni", scramble_depth)
    with (
        OpenNI2Source(oni_file=bad, realtime=False) as src,
        pytest.raises(DriverError, match=r"pixels\.oni: Depth frame 1: 16z stream"),
    ):
        src.read()


def _end_record(path: Path) -> int:
    data = path.read_bytes()
    pos = FILE_HEADER.size
    while True:
        _, rtype, _, fields, payload, _ = RECORD_HEADER.unpack_from(data, pos)
        if rtype == 0x0B:
            return pos
        pos += fields + payload


_PLAYER_PROBE = """
import sys
from openni import openni2
from wheelchair_perception.drivers.openni2 import find_openni2_lib
openni2.initialize(find_openni2_lib())
dev = openni2.Device.open_file(sys.argv[1].encode())
depth = dev.create_depth_stream()
depth.start()
print("frame" if openni2.wait_for_any_stream([depth], 2.0) is not None else "none", flush=True)
import os; os._exit(0)
"""


@pytest.mark.timeout(60)
def test_openni2_player_still_drops_dummy_recordings(lossless: tuple[Path, Any]) -> None:
    """Why .oni files bypass OpenNI2's player: it delivers no frame of a Dummy recording.

    Should this start to fail, OpenNI2's player has been fixed: reconsider drivers/oni.py.
    """
    path, _ = lossless
    proc = subprocess.run(
        [sys.executable, "-c", _PLAYER_PROBE, str(path)],
        cwd=REPO,
        env={"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"},
        capture_output=True,
        timeout=30,
    )
    assert proc.stdout.decode().strip() == "none", proc.stderr.decode()[-2000:]


@pytest.mark.timeout(120)
def test_capture_openni2_file_publishes_on_zenoh(
    lossless: tuple[Path, dict[str, Any]], hub: Listener, tmp_path: Path
) -> None:
    path, _ = lossless
    with OpenNI2Source(oni_file=path, realtime=False) as src:
        expected = list(src)
    got: list[RgbdFrame] = []
    lock = threading.Lock()

    def on_frame(sample: Any) -> None:
        with lock:
            got.append(decode(bytes(sample.payload.to_bytes()), RgbdFrame))

    sub = hub.session.declare_subscriber(keys.camera_rgbd("onitest"), on_frame)
    log = tmp_path / "capture.log"
    proc = perception(
        "capture",
        "openni2",
        "--file",
        str(path),
        "--loop",
        "--robot",
        "onitest",
        "--connect",
        hub.endpoint,
        "--log-level",
        "INFO",
        log=log,
    )
    try:
        # Real-time playback with loop: at least one full pass and the start of the next.
        def enough() -> bool:
            assert proc.poll() is None, log.read_text()[-3000:]
            with lock:
                return len(got) >= len(expected) + 2

        wait_for(enough, 60, "a full pass of the recording over Zenoh")
    finally:
        assert stop(proc, signal.SIGINT) == 0, log.read_text()[-3000:]
        sub.undeclare()
    with lock:
        frames = list(got)
    # Zenoh delivers every frame in order: the first published frame is the first recorded.
    start = frames[0].seq
    assert [f.seq for f in frames] == list(range(start, start + len(frames)))
    for f in frames:
        want = expected[f.seq % len(expected)]
        assert f.robot == "onitest" and f.depth == want.depth and f.color == want.color
    assert "event=oni_open" in log.read_text()


def test_a_jpeg_frame_claiming_a_huge_size_is_refused_before_decoding(
    lossy: tuple[Path, dict[str, Any]], monkeypatch: pytest.MonkeyPatch
) -> None:
    """A crafted .oni colour frame whose JPEG header claims 20000 x 20000 never reaches imdecode."""
    from wheelchair_perception.drivers import oni

    from tests.service.vision2d.crafted import jpeg_header

    path, _ = lossy
    with oni.OniFile(path) as f:
        stream = f.stream("color")
        assert stream is not None and stream.frames
        ref = stream.frames[0]
        assert f.read_color(stream, ref).shape[:2] == (stream.height, stream.width)
        monkeypatch.setattr(f, "_payload", lambda _ref: jpeg_header(20000, 20000) + b"\0" * 64)

        def no_decode(*_a: Any, **_k: Any) -> None:
            raise AssertionError("imdecode called on a crafted frame")

        monkeypatch.setattr(oni.cv2, "imdecode", no_decode)
        with pytest.raises(oni.OniError, match="20000x20000"):
            f.read_color(stream, ref)


def test_recorded_depth_decodes_as_the_former_decoder_and_reencodes_identically(
    lossless: tuple[Path, dict[str, Any]], lossy: tuple[Path, dict[str, Any]]
) -> None:
    """Every recorded 16zT frame: the vectorized decoder equals the former loop bit for bit,
    and the test encoder (oni16z_reference.encode_16z) reproduces the recorder's own bytes, so
    the frames it encodes for test_oni16z.py are what OpenNI2 would write."""
    from wheelchair_perception.drivers.oni16z import decode_16z

    from tests.drivers.oni16z_reference import decode_16z_loop, encode_16z

    for path in (lossless[0], lossy[0]):
        with OniFile(path) as f:
            stream = f.stream("depth")
            assert stream is not None and stream.codec == "16zT"
            n = stream.width * stream.height
            for ref in stream.frames:
                data = f._payload(ref)
                old = decode_16z_loop(data, n, with_table=True)
                np.testing.assert_array_equal(decode_16z(data, n, with_table=True), old)
                assert encode_16z(old, with_table=True) == data
