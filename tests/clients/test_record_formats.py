"""``perception record`` formats, each read back: TUM (ours and a third-party TUM reader), MCAP."""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from wheelchair_perception.clients.tools.record import RecordingWriter
from wheelchair_perception.clients.tools.record_mcap import McapRecordingWriter
from wheelchair_perception.drivers.replay import ReplaySource
from wheelchair_perception.plumbing import ros2msgs
from wheelchair_perception.schemas import keys
from wheelchair_perception.schemas.detections import Detection, DetectionSet
from wheelchair_perception.schemas.frames import CameraIntrinsics, CameraMount, RgbdFrame
from wheelchair_perception.schemas.wire import encode

from tests.helpers import REPO, WORKER_START_S, Listener, free_port, one_line_error

H, W = 30, 40
MOUNT = CameraMount(height_m=0.95, tilt_deg=12.5, x_m=0.1, y_m=-0.02)
T0 = time.time_ns() - 20_000_000_000
QUAD = [(1.0, 1.0), (9.0, 1.0), (9.0, 9.0), (1.0, 9.0)]


def _frames(n: int, depth_scale: float = 1000.0) -> list[RgbdFrame]:
    intr = CameraIntrinsics(
        fx=35.0, fy=36.0, cx=19.5, cy=14.5, width=W, height=H, depth_scale=depth_scale
    )
    out = []
    for i in range(n):
        rng = np.random.default_rng(i)
        color = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
        depth = rng.integers(400, 9000, (H, W)).astype(np.uint16)  # 0.4-9 m at mm scale
        depth[:3, :3] = 0
        if depth_scale != 1000.0:
            depth = np.rint(depth * depth_scale / 1000.0).astype(np.uint16)
        stamp = T0 + i * 33_333_333
        out.append(RgbdFrame.from_arrays(color, depth, intr, seq=i, stamp_ns=stamp, mount=MOUNT))
    return out


def _set(i: int) -> DetectionSet:
    det = Detection(
        id=4,
        label="bed",
        score=0.75,
        corners_px=QUAD,
        center_m=(0.1, 0.3, 2.0 + i),
        size_m=(2.0, 1.0, 0.5),
        yaw_deg=0.0,
        uncertainty_m=0.01,
        base_position_m=(2.0 + i, -0.1, 0.25),
        base_yaw_deg=90.0,
    )
    return DetectionSet(seq=i, stamp_ns=T0 + i * 33_333_333, detections=[det])


def _replay(path: Path) -> tuple[list[RgbdFrame], ReplaySource]:
    return _replay_at(path, 1000.0)


def _replay_at(path: Path, depth_scale: float | None) -> tuple[list[RgbdFrame], ReplaySource]:
    src = ReplaySource(path, realtime=False, depth_scale=depth_scale)
    with src:
        return list(src), src


def test_tum_depth_is_at_5000_per_metre_and_reads_back_the_same_metres(tmp_path: Path) -> None:
    frames = _frames(3)
    writer = RecordingWriter(tmp_path / "tum")
    for f in frames:
        writer.add_frame(f)
    out = writer.close()
    assert "5000 units per metre" in (out / "depth.txt").read_text()
    got, src = _replay(out)
    assert src.mount == MOUNT
    for a, b in zip(frames, got, strict=True):  # replayed in millimetres, as recorded
        assert b.intrinsics == a.intrinsics and b.intrinsics.depth_scale == 1000.0
        assert np.array_equal(a.color_array(), b.color_array())
        assert np.array_equal(a.depth_array(), b.depth_array())
    fine, _ = _replay_at(out, None)  # the recording's own scale
    assert fine[0].intrinsics.depth_scale == 5000.0
    assert np.array_equal(fine[0].depth_array(), frames[0].depth_array() * 5)


def _third_party_tum(folder: Path) -> list[tuple[float, np.ndarray, np.ndarray]]:
    """A TUM reader written from the benchmark's conventions alone (associate.py style):
    ``timestamp filename`` lines, ``#`` comments, nearest stamps within 20 ms, depth PNG / 5000.
    """

    def read_list(name: str) -> dict[float, str]:
        out = {}
        for line in (folder / name).read_text().splitlines():
            if line.strip() and not line.startswith("#"):
                stamp, filename = line.split()[:2]
                out[float(stamp)] = filename
        return out

    rgb, depth = read_list("rgb.txt"), read_list("depth.txt")
    pairs = []
    for t in sorted(rgb):
        nearest = min(depth, key=lambda d: abs(d - t))
        if abs(nearest - t) < 0.02:
            color = cv2.imread(str(folder / rgb[t]), cv2.IMREAD_COLOR)
            d = cv2.imread(str(folder / depth[nearest]), cv2.IMREAD_UNCHANGED)
            pairs.append((t, color, d.astype(np.float64) / 5000.0))
    return pairs


def test_a_third_party_tum_reader_gets_the_right_metres(tmp_path: Path) -> None:
    for scale in (1000.0, 5000.0):
        frames = _frames(2, depth_scale=scale)
        writer = RecordingWriter(tmp_path / f"tum{scale:g}")
        for f in frames:
            writer.add_frame(f)
        pairs = _third_party_tum(writer.close())
        assert len(pairs) == 2
        for f, (t, color, metres) in zip(frames, pairs, strict=True):
            assert t == pytest.approx(f.stamp_ns / 1e9, abs=1e-6)
            assert np.array_equal(color, f.color_array())
            want = f.depth_array().astype(np.float64) / scale
            assert np.abs(metres - want).max() < 1e-9


def test_mcap_round_trip_frames_mount_and_detections(tmp_path: Path) -> None:
    frames = _frames(4)
    out = tmp_path / "run1"
    writer = McapRecordingWriter(out)
    for i, f in enumerate(frames):
        writer.add_frame(f)
        writer.add_detections(_set(i))
    assert writer.close() == out
    assert (out / "metadata.yaml").exists() and (out / "run1.mcap").exists()
    assert not list(tmp_path.glob(".run1.partial-*"))
    for path in (out, out / "run1.mcap"):  # the rosbag2 folder, or the MCAP file alone
        got, src = _replay(path)
        assert src.mount is not None
        assert src.mount.height_m == pytest.approx(MOUNT.height_m)
        assert src.mount.tilt_deg == pytest.approx(MOUNT.tilt_deg)
        assert src.mount.x_m == pytest.approx(MOUNT.x_m) and src.mount.y_m == pytest.approx(-0.02)
        assert len(got) == 4
        for a, b in zip(frames, got, strict=True):
            assert b.intrinsics == a.intrinsics
            assert np.array_equal(a.color_array(), b.color_array())
            assert np.array_equal(a.depth_array(), b.depth_array())

    from rosbags.highlevel import AnyReader

    with AnyReader([out / "run1.mcap"]) as reader:  # its own message definitions only
        topics = {c.topic: c.msgtype for c in reader.connections}
        arrays = [
            reader.deserialize(raw, c.msgtype)
            for c, _t, raw in reader.messages()
            if c.topic == "/wheelchair/perception/detections3d"
        ]
        base = [
            reader.deserialize(raw, c.msgtype)
            for c, _t, raw in reader.messages()
            if c.topic == "/wheelchair/perception/detections3d_base"
        ]
    assert topics["/tf_static"] == "tf2_msgs/msg/TFMessage"
    assert topics["/wheelchair/camera/color/image_raw"] == "sensor_msgs/msg/Image"
    assert len(arrays) == 4 and len(base) == 4
    d = arrays[2].detections[0]
    assert d.results[0].hypothesis.class_id == "bed" and d.id == "4"
    assert d.bbox.center.position.z == pytest.approx(4.0)
    assert base[2].header.frame_id == "base_link"
    assert base[2].detections[0].bbox.center.position.x == pytest.approx(4.0)


def test_mcap_of_frames_not_in_millimetres_keeps_their_depth(tmp_path: Path) -> None:
    frames = _frames(2, depth_scale=5000.0)
    writer = McapRecordingWriter(tmp_path / "fine")
    for f in frames:
        writer.add_frame(f)
    got, _ = _replay(writer.close())  # 32FC1 metres in the bag, millimetres on replay
    for a, b in zip(frames, got, strict=True):
        assert b.intrinsics.depth_scale == 1000.0
        valid = a.depth_array() > 0
        assert np.array_equal(valid, b.depth_array() > 0)
        assert np.abs(a.depth_m()[valid] - b.depth_m()[valid]).max() <= 0.0005 + 1e-6


def test_a_bag_message_that_cannot_be_decoded_is_skipped(tmp_path: Path) -> None:
    from rosbags.rosbag2 import StoragePlugin, Writer

    store = ros2msgs.typestore()
    frames = _frames(3)
    with Writer(tmp_path / "bag", version=8, storage_plugin=StoragePlugin.MCAP) as bag:
        c = bag.add_connection("/c", ros2msgs.IMAGE, typestore=store)
        d = bag.add_connection("/d", ros2msgs.IMAGE, typestore=store)
        for f in frames:
            t = f.stamp_ns
            color = ros2msgs.image_msg(f.color_array(), "bgr8", t, "cam")
            if f.seq == 1:
                color.data = color.data[:10]  # shorter than its rows
            bag.write(c, t, ros2msgs.serialize(color, ros2msgs.IMAGE))
            depth = ros2msgs.image_msg(f.depth_array(), "16UC1", t, "cam")
            bag.write(d, t, ros2msgs.serialize(depth, ros2msgs.IMAGE))
    got, src = _replay(tmp_path / "bag")
    assert [int(g.depth_array()[5, 5]) for g in got] == [
        int(frames[i].depth_array()[5, 5]) for i in (0, 2)
    ]
    assert src.bad_messages == {"Image": 1}


def test_record_cli_writes_mcap_from_live_messages(tmp_path: Path) -> None:
    hub = Listener(free_port())
    out = tmp_path / "live"
    # --duration bounds the recording once its session is open; the start is bounded apart.
    argv = ["record", str(out), "--format", "mcap", "--frames", "3", "--duration", "60"]
    proc = subprocess.Popen(
        [sys.executable, "-m", "wheelchair_perception.cli", *argv, "--connect", hub.endpoint],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    stop_feed = threading.Event()

    def feed() -> None:
        pub_f = hub.session.declare_publisher(keys.camera_rgbd())
        pub_d = hub.session.declare_publisher(keys.detections())
        i = 0
        while not stop_feed.is_set():
            f = _frames(1)[0].model_copy(update={"seq": i, "stamp_ns": time.time_ns()})
            pub_f.put(encode(f))
            pub_d.put(encode(_set(0).model_copy(update={"seq": i, "stamp_ns": f.stamp_ns})))
            i += 1
            stop_feed.wait(0.1)
        pub_f.undeclare()
        pub_d.undeclare()

    feeder = threading.Thread(target=feed)
    feeder.start()
    try:
        stdout, stderr = proc.communicate(timeout=60 + WORKER_START_S)
    finally:
        stop_feed.set()
        feeder.join()
        hub.close()
    assert proc.returncode == 0, stderr
    assert "recorded 3 frames" in stdout
    got, src = _replay(out / "live.mcap")
    assert len(got) == 3 and src.mount is not None


def test_record_mcap_into_an_existing_folder_is_one_line_exit_2(tmp_path: Path) -> None:
    (tmp_path / "taken").mkdir()
    line = one_line_error("record", str(tmp_path / "taken"), "--format", "mcap")
    assert line.startswith("perception record: error:") and "already exists" in line
