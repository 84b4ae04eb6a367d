"""Replay of a ROS 2 bag with sensor_msgs/Image color + depth and CameraInfo (via rosbags)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from wheelchair_perception.drivers.replay import ReplaySource

rosbags = pytest.importorskip("rosbags")


def write_bag(path: Path, n: int = 4) -> None:
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    Image = ts.types["sensor_msgs/msg/Image"]
    Info = ts.types["sensor_msgs/msg/CameraInfo"]
    Header = ts.types["std_msgs/msg/Header"]
    Time = ts.types["builtin_interfaces/msg/Time"]
    Roi = ts.types["sensor_msgs/msg/RegionOfInterest"]
    h, w = 24, 32
    with Writer(path, version=8) as bag:
        c_rgb = bag.add_connection("/camera/color/image_raw", Image.__msgtype__, typestore=ts)
        c_depth = bag.add_connection("/camera/depth/image_raw", Image.__msgtype__, typestore=ts)
        c_info = bag.add_connection("/camera/color/camera_info", Info.__msgtype__, typestore=ts)
        for i in range(n):
            t_ns = 1_000_000_000 + i * 33_333_333
            hdr = Header(stamp=Time(sec=t_ns // 10**9, nanosec=t_ns % 10**9), frame_id="cam")
            rgb = np.zeros((h, w, 3), np.uint8)
            rgb[..., 0] = 200  # red in RGB
            depth = np.full((h, w), np.float32(1.5 + i * 0.1))
            msgs = [
                (
                    c_rgb,
                    Image(
                        header=hdr,
                        height=h,
                        width=w,
                        encoding="rgb8",
                        is_bigendian=0,
                        step=w * 3,
                        data=rgb.reshape(-1),
                    ),
                ),
                (
                    c_depth,
                    Image(
                        header=hdr,
                        height=h,
                        width=w,
                        encoding="32FC1",
                        is_bigendian=0,
                        step=w * 4,
                        data=depth.view(np.uint8).reshape(-1),
                    ),
                ),
            ]
            if i == 0:
                k = np.array([40.0, 0, 15.5, 0, 40.0, 11.5, 0, 0, 1])
                msgs.append(
                    (
                        c_info,
                        Info(
                            header=hdr,
                            height=h,
                            width=w,
                            distortion_model="plumb_bob",
                            d=np.zeros(5),
                            k=k,
                            r=np.eye(3).reshape(-1),
                            p=np.zeros(12),
                            binning_x=0,
                            binning_y=0,
                            roi=Roi(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
                        ),
                    )
                )
            for conn, msg in msgs:
                bag.write(conn, t_ns, ts.serialize_cdr(msg, msg.__msgtype__))


def test_ros2_bag_replays_color_depth_and_intrinsics(tmp_path: Path) -> None:
    bag = tmp_path / "bag"
    write_bag(bag)
    with ReplaySource(bag, realtime=False) as src:
        frames = list(src)
    assert len(frames) == 4
    f = frames[1]
    assert f.intrinsics.fx == 40.0 and f.intrinsics.width == 32
    assert f.color_array()[0, 0].tolist() == [0, 0, 200], "rgb8 becomes bgr8"
    assert int(f.depth_array()[0, 0]) == 1600, "32FC1 metres become millimetres"
