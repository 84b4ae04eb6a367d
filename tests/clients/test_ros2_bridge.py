"""``perception ros-bridge``: DetectionSets and frames as CDR ROS 2 messages on the bridge layout.

The end-to-end test runs the bridge as a child process on a real loopback Zenoh session and
decodes what it published in a separate Python process that knows nothing of ours: its own
vision_msgs text (as a ROS 2 node has from the installed package) and rosbags' deserializer.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from wheelchair_perception.clients.ros2 import msgs
from wheelchair_perception.clients.ros2.bridge import Ros2Bridge
from wheelchair_perception.plumbing import ros2msgs
from wheelchair_perception.schemas import keys
from wheelchair_perception.schemas.detections import Detection, DetectionSet
from wheelchair_perception.schemas.frames import CameraIntrinsics, CameraMount, RgbdFrame
from wheelchair_perception.schemas.wire import encode

from tests.helpers import (
    REPO,
    WORKER_START_S,
    Listener,
    free_port,
    one_line_error,
    perception,
    stop,
)

QUAD = [(10.0, 10.0), (50.0, 10.0), (50.0, 40.0), (10.0, 40.0)]


def _box(center: np.ndarray, yaw_deg: float, lwh: tuple[float, float, float]) -> list:
    """The 8 corners of a level box in the camera frame (y down), bottom then top, CCW from
    above: −L−W, +L−W, +L+W, −L+W."""
    t = math.radians(yaw_deg)
    length, up = np.array([math.cos(t), 0.0, math.sin(t)]), np.array([0.0, -1.0, 0.0])
    width = np.cross(up, length)
    L, W, H = lwh
    bottom = [
        center + sx * length * L / 2 + sy * width * W / 2 - up * H / 2
        for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))
    ]
    return [tuple(map(float, p)) for p in bottom] + [tuple(map(float, p + up * H)) for p in bottom]


def _desk(track: int = 7) -> Detection:
    center = np.array([0.3, 0.2, 2.5])
    return Detection(
        id=track,
        label="desk",
        score=0.875,
        corners_px=QUAD,
        center_m=tuple(center),
        size_m=(1.2, 0.6, 0.74),
        yaw_deg=30.0,
        corners_m=_box(center, 30.0, (1.2, 0.6, 0.74)),
        uncertainty_m=0.02,
        base_position_m=(2.5, -0.3, 0.37),
        base_yaw_deg=-60.0,
    )


def _rotation(q: tuple[float, float, float, float]) -> np.ndarray:
    x, y, z, w = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def test_detection3d_array_carries_the_box_label_track_and_covariance() -> None:
    no_box = Detection(label="door", score=0.5, corners_px=QUAD, reason="no_depth")
    ds = DetectionSet(seq=3, stamp_ns=1_700_000_000_123_456_789, detections=[_desk(), no_box])
    arr, skipped = msgs.detection3d_array(ds)
    assert skipped == 1 and len(arr.detections) == 1
    assert (arr.header.stamp.sec, arr.header.stamp.nanosec) == (1_700_000_000, 123_456_789)
    assert arr.header.frame_id == "camera_optical"
    det = arr.detections[0]
    assert det.id == "7" and det.results[0].hypothesis.class_id == "desk"
    assert det.results[0].hypothesis.score == pytest.approx(0.875)
    assert (det.bbox.size.x, det.bbox.size.y, det.bbox.size.z) == pytest.approx((1.2, 0.6, 0.74))
    c = det.bbox.center
    assert (c.position.x, c.position.y, c.position.z) == pytest.approx((0.3, 0.2, 2.5))
    # The orientation's x axis is the length axis, its z axis the camera's up (−y).
    o = c.orientation
    r = _rotation((o.x, o.y, o.z, o.w))
    t = math.radians(30.0)
    assert r[:, 0] == pytest.approx([math.cos(t), 0.0, math.sin(t)], abs=1e-9)
    assert r[:, 2] == pytest.approx([0.0, -1.0, 0.0], abs=1e-9)
    cov = np.asarray(det.results[0].pose.covariance).reshape(6, 6)
    assert np.diag(cov)[:3] == pytest.approx([0.02**2] * 3)
    # Heading (about the camera's y) over the length, the tilts over the height.
    assert cov[4, 4] == pytest.approx(math.atan2(math.sqrt(2) * 0.02, 1.2) ** 2)
    assert cov[3, 3] == cov[5, 5] == pytest.approx(math.atan2(math.sqrt(2) * 0.02, 0.74) ** 2)
    assert np.count_nonzero(cov - np.diag(np.diag(cov))) == 0

    base, no_base = msgs.base_detection3d_array(ds)
    assert no_base == 1 and base.header.frame_id == "base_link"
    b = base.detections[0].bbox.center
    assert (b.position.x, b.position.y, b.position.z) == pytest.approx((2.5, -0.3, 0.37))
    rb = _rotation((b.orientation.x, b.orientation.y, b.orientation.z, b.orientation.w))
    assert rb[:, 0] == pytest.approx([math.cos(-t * 2), math.sin(-t * 2), 0.0], abs=1e-9)


def test_untracked_detection_has_an_empty_id_and_unknown_covariance_without_sigma() -> None:
    det = _desk(track=0).model_copy(update={"uncertainty_m": None, "corners_m": None})
    arr, _ = msgs.detection3d_array(DetectionSet(seq=0, stamp_ns=5, detections=[det]))
    d = arr.detections[0]
    assert d.id == "" and d.results[0].pose.covariance[0] == -1.0
    o = d.bbox.center.orientation  # from yaw_deg alone: the same heading about −y
    r = _rotation((o.x, o.y, o.z, o.w))
    t = math.radians(30.0)
    assert r[:, 0] == pytest.approx([math.cos(t), 0.0, math.sin(t)], abs=1e-9)


def test_topic_keys_follow_the_ros2dds_bridge() -> None:
    assert ros2msgs.topic_key("/wheelchair/perception/detections3d") == (
        "wheelchair/perception/detections3d"
    )
    assert ros2msgs.topic_key("chatter") == "chatter"
    assert ros2msgs.topic_key("/chatter", namespace="/bot1") == "bot1/chatter"
    for bad in ("/a//b", "/1abc", "/a/*", "/a b", ""):
        with pytest.raises(ValueError, match="ROS 2 name"):
            ros2msgs.topic_key(bad)


def test_a_bad_topic_name_is_one_line_exit_2() -> None:
    line = one_line_error("ros-bridge", "--detections-topic", "/bad topic", "--duration", "1")
    assert line.startswith("perception ros-bridge: error: topic '/bad topic'")


# The decoder of the separate process: rosbags and its own copy of the vision_msgs
# definitions (vision_msgs 4.1), nothing of ours.
DECODER = textwrap.dedent(
    """
    import json, sys
    from pathlib import Path
    import numpy as np
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    defs = {
        "vision_msgs/msg/ObjectHypothesis": "string class_id\\nfloat64 score\\n",
        "vision_msgs/msg/ObjectHypothesisWithPose":
            "vision_msgs/ObjectHypothesis hypothesis\\ngeometry_msgs/PoseWithCovariance pose\\n",
        "vision_msgs/msg/BoundingBox3D":
            "geometry_msgs/Pose center\\ngeometry_msgs/Vector3 size\\n",
        "vision_msgs/msg/Detection3D":
            "std_msgs/Header header\\nvision_msgs/ObjectHypothesisWithPose[] results\\n"
            "vision_msgs/BoundingBox3D bbox\\nstring id\\n",
        "vision_msgs/msg/Detection3DArray":
            "std_msgs/Header header\\nvision_msgs/Detection3D[] detections\\n",
    }
    store = get_typestore(Stores.ROS2_JAZZY)
    types = {}
    for name, text in defs.items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    folder = Path(sys.argv[1])
    arr = store.deserialize_cdr((folder / "detections").read_bytes(),
                                "vision_msgs/msg/Detection3DArray")
    d = arr.detections[0]
    c = d.bbox.center
    out = {
        "frame_id": arr.header.frame_id,
        "stamp": [arr.header.stamp.sec, arr.header.stamp.nanosec],
        "n": len(arr.detections),
        "id": d.id,
        "class_id": d.results[0].hypothesis.class_id,
        "score": d.results[0].hypothesis.score,
        "center": [c.position.x, c.position.y, c.position.z],
        "size": [d.bbox.size.x, d.bbox.size.y, d.bbox.size.z],
        "cov_diag": np.diag(np.asarray(d.results[0].pose.covariance).reshape(6, 6)).tolist(),
    }
    img = store.deserialize_cdr((folder / "color").read_bytes(), "sensor_msgs/msg/Image")
    dep = store.deserialize_cdr((folder / "depth").read_bytes(), "sensor_msgs/msg/Image")
    info = store.deserialize_cdr((folder / "info").read_bytes(), "sensor_msgs/msg/CameraInfo")
    out["color"] = [img.encoding, img.height, img.width, int(np.asarray(img.data)[:3].sum())]
    depth = np.asarray(dep.data, dtype=np.uint8).view("<u2").reshape(dep.height, dep.width)
    out["depth"] = [dep.encoding, int(depth[0, 0]), int(depth[-1, -1])]
    out["k"] = np.asarray(info.k).tolist()
    out["info_frame"] = info.header.frame_id
    print(json.dumps(out))
    """
)


def _frame(stamp_ns: int) -> RgbdFrame:
    h, w = 24, 32
    color = np.zeros((h, w, 3), np.uint8)
    color[..., 2] = 200  # red, BGR
    depth = np.full((h, w), 1500, np.uint16)
    depth[-1, -1] = 2345
    intr = CameraIntrinsics(fx=40.0, fy=41.0, cx=15.5, cy=11.5, width=w, height=h)
    return RgbdFrame.from_arrays(
        color, depth, intr, seq=1, stamp_ns=stamp_ns, mount=CameraMount(height_m=0.9)
    )


def test_bridge_process_republishes_what_a_ros2_decoder_reads(tmp_path: Path) -> None:
    hub = Listener(free_port())
    got: dict[str, bytes] = {}
    lock = threading.Lock()
    streams = {
        "detections": msgs.DETECTIONS_TOPIC,
        "color": msgs.COLOR_TOPIC,
        "depth": msgs.DEPTH_TOPIC,
        "info": msgs.COLOR_INFO_TOPIC,
    }

    def keep(name: str):  # type: ignore[no-untyped-def]
        def cb(sample: zenoh.Sample) -> None:
            with lock:
                got.setdefault(name, bytes(sample.payload.to_bytes()))

        return cb

    subs = [
        hub.session.declare_subscriber(ros2msgs.topic_key(t), keep(n)) for n, t in streams.items()
    ]
    log = tmp_path / "bridge.log"
    proc = perception("ros-bridge", "--frames", "--connect", hub.endpoint, log=log)
    try:
        pub_sets = hub.session.declare_publisher(keys.detections())
        pub_frames = hub.session.declare_publisher(keys.camera_rgbd())
        # The bridge's subscribers exist only once it has started: publish until all arrive.
        deadline = time.monotonic() + WORKER_START_S  # the harness's bound for a start
        while time.monotonic() < deadline and len(got) < len(streams):
            assert proc.poll() is None, log.read_text()
            now = time.time_ns()
            pub_sets.put(encode(DetectionSet(seq=1, stamp_ns=now, detections=[_desk()])))
            pub_frames.put(encode(_frame(now)))
            time.sleep(0.2)
        assert len(got) == len(streams), f"got only {sorted(got)}; log: {log.read_text()}"
        pub_sets.undeclare()
        pub_frames.undeclare()
    finally:
        assert stop(proc, 2) == 0, log.read_text()
        for s in subs:
            s.undeclare()
        hub.close()
    assert "bridged" in log.read_text()
    for name, payload in got.items():
        (tmp_path / name).write_bytes(payload)
    r = subprocess.run(
        [sys.executable, "-c", DECODER, str(tmp_path)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["frame_id"] == "camera_optical" and out["n"] == 1
    assert out["id"] == "7" and out["class_id"] == "desk" and out["score"] == 0.875
    assert out["center"] == pytest.approx([0.3, 0.2, 2.5])
    assert out["size"] == pytest.approx([1.2, 0.6, 0.74])
    assert out["cov_diag"][:3] == pytest.approx([0.0004] * 3)
    assert out["color"] == ["bgr8", 24, 32, 200]
    assert out["depth"] == ["16UC1", 1500, 2345]
    assert out["k"] == [40.0, 0.0, 15.5, 0.0, 41.0, 11.5, 0.0, 0.0, 1.0]
    assert out["info_frame"] == "camera_optical"


class _Pub:
    def __init__(self) -> None:
        self.sent: list[bytes] = []

    def put(self, data: bytes) -> None:
        self.sent.append(data)


def test_bad_input_is_counted_and_good_input_still_flows() -> None:
    bridge = Ros2Bridge(session=None)
    pubs = {name: _Pub() for name in bridge.keys}
    bridge._pubs = pubs  # the publishers, without a session
    bridge._handle(b"\x93not a message", "detections")
    future = DetectionSet(seq=1, stamp_ns=time.time_ns() + 60 * 10**9, detections=[_desk()])
    bridge._handle(encode(future), "detections")
    bridge._handle(
        encode(DetectionSet(seq=2, stamp_ns=time.time_ns(), detections=[])), "detections"
    )
    assert bridge.bad.counts == {"detections.wire": 1, "detections.future_stamp": 1}
    assert bridge.sets_out == 1 and len(pubs["detections"].sent) == 1
    empty = ros2msgs.deserialize(pubs["detections"].sent[0], ros2msgs.DETECTION3D_ARRAY)
    assert empty.detections == []
    with pytest.raises(ros2msgs.Ros2MessageError, match="Detection3DArray"):
        ros2msgs.deserialize(b"\x00\x01\x00\x00\x05", ros2msgs.DETECTION3D_ARRAY)
