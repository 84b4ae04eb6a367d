"""plumbing.ros2msgs: checked image decoding, CameraInfo, the mount as /tf_static."""

from __future__ import annotations

import numpy as np
import pytest
from wheelchair_perception.plumbing import ros2msgs
from wheelchair_perception.schemas.frames import CameraIntrinsics, CameraMount


def _roundtrip(msg: object, typename: str = ros2msgs.IMAGE) -> object:
    return ros2msgs.deserialize(ros2msgs.serialize(msg, typename), typename)


def test_padded_rows_and_big_endian_depth_decode() -> None:
    h, w = 3, 4
    rows = np.arange(h * w, dtype=">u2").reshape(h, w)  # big-endian millimetres
    padded = np.zeros((h, w * 2 + 6), np.uint8)
    padded[:, : w * 2] = rows.view(np.uint8).reshape(h, w * 2)
    msg = ros2msgs.image_msg(np.zeros((h, w), np.uint16), "16UC1", 1, "cam")
    msg.is_bigendian, msg.step, msg.data = 1, w * 2 + 6, padded.reshape(-1)
    assert np.array_equal(ros2msgs.depth_units(_roundtrip(msg)), rows.astype(np.uint16))
    assert np.array_equal(ros2msgs.depth_units(_roundtrip(msg), 5000.0), rows * 5)


def test_metres_become_units_and_invalid_depth_no_reading() -> None:
    d = np.array([[1.5, np.nan, np.inf, -1.0, 0.0, 70.0, 0.0006]], np.float32)
    msg = _roundtrip(ros2msgs.image_msg(d, "32FC1", 1, "cam"))
    assert ros2msgs.depth_units(msg).tolist() == [[1500, 0, 0, 0, 0, 0, 1]]
    assert ros2msgs.depth_units(msg, 5000.0).tolist() == [[7500, 0, 0, 0, 0, 0, 3]]


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"encoding": "yuv422"}, "encoding 'yuv422'"),
        ({"step": 5}, "step 5 is shorter"),
        ({"height": 5000}, "size 4x5000"),
        ({"width": 0}, "size 0x3"),
    ],
)
def test_malformed_images_are_refused_with_the_field(change: dict, match: str) -> None:
    msg = ros2msgs.image_msg(np.zeros((3, 4, 3), np.uint8), "bgr8", 1, "cam")
    for k, v in change.items():
        setattr(msg, k, v)
    with pytest.raises(ros2msgs.Ros2MessageError, match=match):
        ros2msgs.color_bgr(msg)


def test_short_data_and_wrong_kind_are_refused() -> None:
    msg = ros2msgs.image_msg(np.zeros((3, 4, 3), np.uint8), "rgb8", 1, "cam")
    msg.data = msg.data[:-1]
    with pytest.raises(ros2msgs.Ros2MessageError, match="35 bytes"):
        ros2msgs.color_bgr(msg)
    depth = ros2msgs.image_msg(np.zeros((3, 4), np.uint16), "16UC1", 1, "cam")
    with pytest.raises(ros2msgs.Ros2MessageError, match="expected rgb8 or bgr8"):
        ros2msgs.color_bgr(depth)
    rgb = ros2msgs.image_msg(np.zeros((3, 4, 3), np.uint8), "rgb8", 1, "cam")
    with pytest.raises(ros2msgs.Ros2MessageError, match="expected 16UC1 or 32FC1"):
        ros2msgs.depth_units(rgb)


def test_camera_info_round_trip_and_bad_focal_length() -> None:
    k = CameraIntrinsics(fx=500.0, fy=501.0, cx=319.5, cy=239.5, width=640, height=480)
    info = _roundtrip(ros2msgs.camera_info_msg(k, 7, "cam"), ros2msgs.CAMERA_INFO)
    assert ros2msgs.intrinsics_of(info) == k
    info.k = np.zeros(9)
    with pytest.raises(ros2msgs.Ros2MessageError, match="fx"):
        ros2msgs.intrinsics_of(info)


def test_mount_as_tf_static_and_back() -> None:
    mount = CameraMount(height_m=1.1, tilt_deg=22.0, x_m=0.3, y_m=0.05)
    tf = _roundtrip(
        ros2msgs.tf_static_msg(mount, 5, "base_link", "camera_optical"), ros2msgs.TF_MESSAGE
    )
    back = ros2msgs.mount_of(tf, "base_link", "camera_optical")
    assert back is not None
    assert back.tilt_deg == pytest.approx(22.0) and back.height_m == pytest.approx(1.1)
    assert ros2msgs.mount_of(tf, "base_link", "other_frame") is None
    q = tf.transforms[0].transform.rotation
    # The same camera turned 30 degrees to the left about base z: not a CameraMount.
    s, c = np.sin(np.radians(15.0)), np.cos(np.radians(15.0))
    q.x, q.y, q.z, q.w = (
        c * q.x - s * q.y,
        c * q.y + s * q.x,
        c * q.z + s * q.w,
        c * q.w - s * q.z,
    )
    with pytest.raises(ros2msgs.Ros2MessageError, match="not a pure downward tilt"):
        ros2msgs.mount_of(tf, "base_link", "camera_optical")
    q.x, q.y, q.z, q.w = 0.0, 0.0, 0.0, 1.0  # looking straight up: a tilt out of range
    with pytest.raises(ros2msgs.Ros2MessageError, match=r"not a camera mount \(tilt_deg: "):
        ros2msgs.mount_of(tf, "base_link", "camera_optical")
