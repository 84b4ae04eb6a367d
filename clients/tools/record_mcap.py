"""``perception record --format mcap``: a rosbag2 recording in MCAP storage (rosbags' writer).

The recording is a rosbag2 folder ``OUT/`` with ``OUT.mcap`` and ``metadata.yaml`` (version 8),
which ``ros2 bag play OUT`` plays and Foxglove opens (the ``.mcap`` file alone), and which
``perception capture replay OUT`` (or ``OUT/OUT.mcap``) reads back. Topics (the ros-bridge's):

- ``/wheelchair/camera/color/image_raw`` ``sensor_msgs/Image`` ``bgr8`` and ``…/camera_info``;
- ``/wheelchair/camera/depth_registered/image_raw``: ``16UC1`` in millimetres when the frames'
  depth scale is 1000, else ``32FC1`` in metres (REP 118; NaN = no reading), and its camera_info;
- ``/tf_static`` ``tf2_msgs/TFMessage``: ``base_link`` → ``camera_optical`` from the frames'
  camera mount, once (when the first frame carries one);
- ``/wheelchair/perception/detections3d`` (``camera_optical``) and ``…/detections3d_base``
  (``base_link``) ``vision_msgs/Detection3DArray``, one per DetectionSet.

Each message is logged at its own stamp. Like the TUM writer, it writes into a temporary folder
beside ``OUT`` and moves it into place on ``close``.
"""

from __future__ import annotations

import contextlib
import os
import shutil
from pathlib import Path
from typing import Any

from wheelchair_perception.plumbing.ros2msgs import (
    CAMERA_INFO,
    DETECTION3D_ARRAY,
    IMAGE,
    TF_MESSAGE,
    camera_info_msg,
    image_msg,
    serialize,
    tf_static_msg,
    typestore,
)
from wheelchair_perception.schemas.detections import DetectionSet
from wheelchair_perception.schemas.frames import RgbdFrame

from ..ros2 import msgs
from .record import RecordingError

TF_STATIC_TOPIC = "/tf_static"


def _latched_qos() -> Any:
    """The QoS of a ROS 2 /tf_static publisher (reliable, transient local, keep last 1): a
    player re-offers it so, and late subscribers still get the transform."""
    from rosbags.interfaces import (
        Qos,
        QosDurability,
        QosHistory,
        QosLiveliness,
        QosReliability,
        QosTime,
    )

    never = QosTime(sec=0, nsec=0)
    return Qos(
        history=QosHistory.KEEP_LAST,
        depth=1,
        reliability=QosReliability.RELIABLE,
        durability=QosDurability.TRANSIENT_LOCAL,
        deadline=never,
        lifespan=never,
        liveliness=QosLiveliness.AUTOMATIC,
        liveliness_lease_duration=never,
        avoid_ros_namespace_conventions=False,
    )


class McapRecordingWriter:
    """Writes frames and detection sets as ROS 2 messages into a rosbag2 MCAP recording.

    Raises:
        FileExistsError: ``out_dir`` exists.
        RecordingError: the recording cannot be created.
    """

    def __init__(self, out_dir: Path) -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer

        self.out_dir = out_dir
        if out_dir.exists():
            raise FileExistsError(f"{out_dir} already exists")
        self.tmp = out_dir.with_name(f".{out_dir.name}.partial-{os.getpid()}")
        self.frames = 0
        self.detection_sets = 0
        self._tf_written = False
        try:
            self.tmp.mkdir(parents=True)
            # The bag folder is named as the final one, so the .mcap file inside is OUT.mcap.
            self._writer = Writer(
                self.tmp / out_dir.name, version=8, storage_plugin=StoragePlugin.MCAP
            )
            self._writer.open()
            self._conns = {name: self._add(topic, kind) for name, topic, kind in self._topics()}
        except Exception as exc:  # OSError, WriterError: nothing was recorded yet
            self.abort()
            raise RecordingError(f"cannot create the recording {out_dir}: {exc}") from exc

    @staticmethod
    def _topics() -> list[tuple[str, str, str]]:
        depth_info = msgs.DEPTH_INFO_TOPIC
        return [
            ("color", msgs.COLOR_TOPIC, IMAGE),
            ("color_info", msgs.COLOR_INFO_TOPIC, CAMERA_INFO),
            ("depth", msgs.DEPTH_TOPIC, IMAGE),
            ("depth_info", depth_info, CAMERA_INFO),
            ("tf_static", TF_STATIC_TOPIC, TF_MESSAGE),
            ("detections", msgs.DETECTIONS_TOPIC, DETECTION3D_ARRAY),
            ("base", msgs.BASE_DETECTIONS_TOPIC, DETECTION3D_ARRAY),
        ]

    def _add(self, topic: str, msgtype: str) -> Any:
        qos = [_latched_qos()] if topic == TF_STATIC_TOPIC else []
        return self._writer.add_connection(
            topic, msgtype, typestore=typestore(), offered_qos_profiles=qos
        )

    def _put(self, name: str, msg: Any, msgtype: str, stamp_ns: int) -> None:
        try:
            self._writer.write(self._conns[name], stamp_ns, serialize(msg, msgtype))
        except OSError as exc:
            raise RecordingError(f"cannot write {self.out_dir}: {exc.strerror or exc}") from exc

    def add_frame(self, frame: RgbdFrame) -> bool:
        """Write one frame's images and CameraInfo (and the mount's /tf_static once).

        Returns:
            True (a rosbag2 recording holds any number of messages at one stamp).

        Raises:
            RecordingError: the write failed.
        """
        t, fid = frame.stamp_ns, frame.frame_id
        if frame.mount is not None and not self._tf_written:
            tf = tf_static_msg(frame.mount, t, msgs.BASE_FRAME, fid)
            self._put("tf_static", tf, TF_MESSAGE, t)
            self._tf_written = True
        info = camera_info_msg(frame.intrinsics, t, fid)
        self._put("color", image_msg(frame.color_array(), "bgr8", t, fid), IMAGE, t)
        self._put("color_info", info, CAMERA_INFO, t)
        if frame.intrinsics.depth_scale == 1000.0:
            depth = image_msg(frame.depth_array(), "16UC1", t, fid)
        else:
            depth = image_msg(frame.depth_m(), "32FC1", t, fid)
        self._put("depth", depth, IMAGE, t)
        self._put("depth_info", info, CAMERA_INFO, t)
        self.frames += 1
        return True

    def add_detections(self, ds: DetectionSet) -> None:
        """Write one DetectionSet as the camera- and base-frame Detection3DArrays.

        Raises:
            RecordingError: the write failed.
        """
        arr, _ = msgs.detection3d_array(ds)
        self._put("detections", arr, DETECTION3D_ARRAY, ds.stamp_ns)
        base, _ = msgs.base_detection3d_array(ds)
        self._put("base", base, DETECTION3D_ARRAY, ds.stamp_ns)
        self.detection_sets += 1

    def abort(self) -> None:
        """Drop the recording (nothing that should be kept was written)."""
        writer = getattr(self, "_writer", None)
        if writer is not None:
            with contextlib.suppress(Exception):
                writer.abort()
        shutil.rmtree(self.tmp, ignore_errors=True)

    def close(self) -> Path:
        """Finish the MCAP file and metadata.yaml and move the recording into place.

        Raises:
            RuntimeError: no frame was recorded (the temporary folder is removed).
            RecordingError: the recording could not be finished or moved into place.
        """
        if self.frames == 0:
            self.abort()
            raise RuntimeError("no frame received: nothing recorded")
        bag = self.tmp / self.out_dir.name
        try:
            self._writer.close()
            bag.rename(self.out_dir)
            self.tmp.rmdir()
        except OSError as exc:
            raise RecordingError(
                f"cannot finish the recording {self.out_dir} ({exc.strerror or exc}); "
                f"its {self.frames} frames are in {bag}"
            ) from exc
        return self.out_dir
