"""ROS 2 messages on Zenoh: CDR types (rosbags), the zenoh-bridge-ros2dds key layout, images.

A ROS 2 node behind `zenoh-bridge-ros2dds` sees a Zenoh publication as a ROS 2 topic when it is
put on the key the bridge derives from the topic name: the fully qualified name without its
leading ``/``, prefixed with the bridge's ``namespace`` (without its leading ``/``) when one is
configured (``ros2_name_to_key_expr`` in the bridge's source). No domain id and no type name
appear in the key: the bridge serves one ``ROS_DOMAIN_ID`` and takes the type from the ROS 2
reader it discovers. The payload is the CDR-serialized message with its 4-byte encapsulation
header, which is what ``Typestore.serialize_cdr`` returns.

``vision_msgs`` is not in rosbags' stores: its definitions (vision_msgs 4.1, the version of ROS 2
Humble to Kilted; Apache-2.0 interface definitions, comments left out) are registered from
their ``.msg`` text below. ``sensor_msgs``, ``std_msgs`` and ``geometry_msgs`` come from the
Humble store (the messages used here are the same in every ROS 2 distribution since Foxy).

Images follow REP 118: colour ``rgb8``/``bgr8``, depth ``16UC1`` in millimetres or ``32FC1``
in metres (NaN or 0 = no reading).
"""

from __future__ import annotations

import functools
import math
import re
from typing import Any

import cv2
import numpy as np
from pydantic import ValidationError
from wheelchair_perception.schemas.frames import MAX_SIDE_PX, CameraIntrinsics, CameraMount

IMAGE = "sensor_msgs/msg/Image"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
DETECTION3D_ARRAY = "vision_msgs/msg/Detection3DArray"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"

#: vision_msgs 4.1 (ROS 2 Humble..Kilted) definitions of the types Detection3DArray needs.
VISION_MSGS: dict[str, str] = {
    "vision_msgs/msg/ObjectHypothesis": "string class_id\nfloat64 score\n",
    "vision_msgs/msg/ObjectHypothesisWithPose": (
        "ObjectHypothesis hypothesis\ngeometry_msgs/PoseWithCovariance pose\n"
    ),
    "vision_msgs/msg/BoundingBox3D": "geometry_msgs/Pose center\ngeometry_msgs/Vector3 size\n",
    "vision_msgs/msg/Detection3D": (
        "std_msgs/Header header\nObjectHypothesisWithPose[] results\n"
        "BoundingBox3D bbox\nstring id\n"
    ),
    "vision_msgs/msg/Detection3DArray": "std_msgs/Header header\nDetection3D[] detections\n",
}

#: Bytes per pixel of the image encodings read and written here.
_BYTES_PER_PIXEL = {"rgb8": 3, "bgr8": 3, "16UC1": 2, "mono16": 2, "32FC1": 4}
COLOR_ENCODINGS = ("rgb8", "bgr8")
DEPTH_ENCODINGS = ("16UC1", "mono16", "32FC1")

_TOKEN = r"[A-Za-z_][A-Za-z0-9_]*"
_NAME = re.compile(rf"^/?{_TOKEN}(/{_TOKEN})*$")


class Ros2MessageError(ValueError):
    """A ROS 2 message that cannot be used; the message names the field or the problem."""


@functools.lru_cache(maxsize=1)
def typestore() -> Any:
    """The Humble typestore with vision_msgs registered (built once per process)."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    types: dict[str, Any] = {}
    for name, text in VISION_MSGS.items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    return store


def msg_type(name: str) -> Any:
    """The message class of ``name`` (``sensor_msgs/msg/Image``…)."""
    return typestore().types[name]


def _check_name(name: str, what: str) -> str:
    """A fully qualified ROS 2 name (leading ``/`` added); ValueError naming ``what``."""
    if not _NAME.match(name):
        raise ValueError(
            f"{what} {name!r}: expected a ROS 2 name such as /camera/color/image_raw "
            "(letters, digits and '_' in '/'-separated tokens, none starting with a digit)"
        )
    return name if name.startswith("/") else "/" + name


def topic_key(topic: str, namespace: str = "/") -> str:
    """The Zenoh key that zenoh-bridge-ros2dds routes the ROS 2 ``topic`` on.

    Args:
        topic: the topic name (a relative name is taken from the root, as for a node with no
            namespace).
        namespace: the bridge's ``namespace`` setting (``/`` = none).

    Raises:
        ValueError: ``topic`` or ``namespace`` is not a ROS 2 name.
    """
    fq = _check_name(topic, "topic")
    if namespace in ("", "/"):
        return fq[1:]
    return _check_name(namespace.rstrip("/"), "namespace")[1:] + fq


def serialize(msg: Any, typename: str) -> bytes:
    """CDR bytes (little-endian, with the encapsulation header) of ``msg``."""
    return bytes(typestore().serialize_cdr(msg, typename))


def deserialize(data: bytes, typename: str) -> Any:
    """The message of CDR ``data``.

    Raises:
        Ros2MessageError: the bytes are not a ``typename`` (truncated, wrong type, bad header).
    """
    try:
        return typestore().deserialize_cdr(data, typename)
    except Exception as exc:  # untrusted bytes: any failure of the decoder is bad input
        raise Ros2MessageError(f"not a valid CDR {typename}: {exc}") from None


def stamp_of(header: Any) -> int:
    """Nanoseconds since the epoch of a ``std_msgs/Header``'s stamp."""
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def header(stamp_ns: int, frame_id: str) -> Any:
    """A ``std_msgs/Header`` stamped ``stamp_ns`` (ns since the epoch)."""
    time_t = msg_type("builtin_interfaces/msg/Time")
    return msg_type("std_msgs/msg/Header")(
        stamp=time_t(sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000),
        frame_id=frame_id,
    )


def image_msg(array: np.ndarray, encoding: str, stamp_ns: int, frame_id: str) -> Any:
    """A ``sensor_msgs/Image`` of ``array`` (little-endian rows, no padding).

    Args:
        array: (H, W, 3) uint8 for ``rgb8``/``bgr8``, (H, W) uint16 for ``16UC1``, (H, W)
            float32 for ``32FC1``.
        encoding: one of those encodings.
    """
    want = {"rgb8": (np.uint8, 3), "bgr8": (np.uint8, 3), "16UC1": (np.uint16, 2)}.get(
        encoding, (np.float32, 2)
    )
    if encoding not in _BYTES_PER_PIXEL or array.dtype != want[0] or array.ndim != want[1]:
        raise ValueError(f"image_msg: {encoding} does not fit a {array.dtype} {array.shape} array")
    h, w = array.shape[:2]
    data = np.ascontiguousarray(array, dtype=array.dtype.newbyteorder("<"))
    return msg_type(IMAGE)(
        header=header(stamp_ns, frame_id),
        height=h,
        width=w,
        encoding=encoding,
        is_bigendian=0,
        step=w * _BYTES_PER_PIXEL[encoding],
        data=data.view(np.uint8).reshape(-1),
    )


def _pixels(msg: Any) -> tuple[np.ndarray, str]:
    """The pixels of an Image as an (H, W[, 3]) array in native byte order, and its encoding.

    Raises:
        Ros2MessageError: unsupported encoding, sizes out of range, data shorter than its rows.
    """
    enc = str(msg.encoding)
    bpp = _BYTES_PER_PIXEL.get(enc)
    if bpp is None:
        raise Ros2MessageError(f"encoding {enc!r}: expected one of {sorted(_BYTES_PER_PIXEL)}")
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    if not (0 < h <= MAX_SIDE_PX and 0 < w <= MAX_SIDE_PX):
        raise Ros2MessageError(f"size {w}x{h}: expected 1..{MAX_SIDE_PX} pixels a side")
    if step < w * bpp:
        raise Ros2MessageError(f"step {step} is shorter than a row of {w} {enc} pixels")
    data = np.asarray(msg.data, dtype=np.uint8)
    if data.size < step * h:
        raise Ros2MessageError(f"data: {data.size} bytes, {h} rows of {step} need {step * h}")
    rows = data[: step * h].reshape(h, step)[:, : w * bpp]  # drops any row padding
    if enc in COLOR_ENCODINGS:
        return np.ascontiguousarray(rows).reshape(h, w, 3), enc
    order = ">" if msg.is_bigendian else "<"
    dtype = np.dtype(f"{order}f4") if enc == "32FC1" else np.dtype(f"{order}u2")
    native = np.ascontiguousarray(rows).view(dtype).reshape(h, w)
    return native.astype(dtype.newbyteorder("="), copy=False), enc


def color_bgr(msg: Any) -> np.ndarray:
    """An ``rgb8``/``bgr8`` Image as an (H, W, 3) uint8 BGR array (a copy).

    Raises:
        Ros2MessageError: not a colour image of those encodings, or malformed.
    """
    pixels, enc = _pixels(msg)
    if enc not in COLOR_ENCODINGS:
        raise Ros2MessageError(f"colour image encoding {enc!r}: expected rgb8 or bgr8")
    # cv2 swaps the channels several times faster than a reversed-stride copy.
    return cv2.cvtColor(pixels, cv2.COLOR_RGB2BGR) if enc == "rgb8" else pixels


def depth_units(msg: Any, depth_scale: float = 1000.0) -> np.ndarray:
    """A depth Image as (H, W) uint16 in units of 1/``depth_scale`` m; 0 = no reading.

    ``16UC1``/``mono16`` is taken as millimetres (REP 118), ``32FC1`` as metres (NaN,
    infinity, zero or negative = no reading). A depth beyond the uint16 range at this scale is
    no reading either (65.5 m in millimetres).

    Raises:
        Ros2MessageError: not a depth image of those encodings, or malformed.
    """
    pixels, enc = _pixels(msg)
    if enc not in DEPTH_ENCODINGS:
        raise Ros2MessageError(f"depth image encoding {enc!r}: expected 16UC1 or 32FC1")
    if enc != "32FC1" and depth_scale == 1000.0:
        return pixels.astype(np.uint16, copy=False)
    # float32 arithmetic (a 640x480 frame every 33 ms); NaN compares false, so it is excluded.
    per_unit = np.float32(depth_scale / (1.0 if enc == "32FC1" else 1000.0))
    with np.errstate(invalid="ignore", over="ignore"):
        units = pixels.astype(np.float32, copy=False) * per_unit
        units += np.float32(0.5)  # rounds the readings (all positive) on the cast below
        units[~((units >= 1.0) & (units < 65535.5))] = 0.0
    return units.astype(np.uint16)


def camera_info_msg(intrinsics: CameraIntrinsics, stamp_ns: int, frame_id: str) -> Any:
    """A ``sensor_msgs/CameraInfo`` of pinhole ``intrinsics`` (no distortion: registered pairs
    are published rectified)."""
    k = intrinsics
    roi_t = msg_type("sensor_msgs/msg/RegionOfInterest")
    return msg_type(CAMERA_INFO)(
        header=header(stamp_ns, frame_id),
        height=k.height,
        width=k.width,
        distortion_model="plumb_bob",
        d=np.zeros(5),
        k=np.array([k.fx, 0.0, k.cx, 0.0, k.fy, k.cy, 0.0, 0.0, 1.0]),
        r=np.eye(3).reshape(-1),
        p=np.array([k.fx, 0.0, k.cx, 0.0, 0.0, k.fy, k.cy, 0.0, 0.0, 0.0, 1.0, 0.0]),
        binning_x=0,
        binning_y=0,
        roi=roi_t(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
    )


def intrinsics_of(msg: Any, depth_scale: float = 1000.0) -> CameraIntrinsics:
    """The pinhole intrinsics of a ``sensor_msgs/CameraInfo`` (its ``k`` matrix and size).

    Raises:
        Ros2MessageError: a size or focal length out of range, or a ``k`` of the wrong length.
    """
    k = np.asarray(msg.k if hasattr(msg, "k") else msg.K, dtype=np.float64).reshape(-1)  # ROS 1: K
    if k.size != 9:
        raise Ros2MessageError(f"CameraInfo.k: expected 9 values, got {k.size}")
    try:
        return CameraIntrinsics(
            fx=float(k[0]),
            fy=float(k[4]),
            cx=float(k[2]),
            cy=float(k[5]),
            width=int(msg.width),
            height=int(msg.height),
            depth_scale=depth_scale,
        )
    except ValidationError as exc:
        raise Ros2MessageError(f"CameraInfo: {_one_line(exc)}") from None


def _one_line(exc: ValidationError) -> str:
    """pydantic's errors as ``field: message; …`` on one line."""
    return "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in exc.errors())


def quaternion(r: np.ndarray) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a 3x3 rotation matrix (Shepperd's method: stable for every angle)."""
    m = np.asarray(r, dtype=np.float64)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(1.0 + tr)
        q = ((m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, s / 4)
    elif m[0, 0] >= m[1, 1] and m[0, 0] >= m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = (s / 4, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s)
    elif m[1, 1] >= m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = ((m[0, 1] + m[1, 0]) / s, s / 4, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = ((m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, s / 4, (m[1, 0] - m[0, 1]) / s)
    x, y, z, w = (float(v) for v in q)
    return (x, y, z, w) if w >= 0 else (-x, -y, -z, -w)


def tf_static_msg(mount: CameraMount, stamp_ns: int, parent: str, child: str) -> Any:
    """A ``tf2_msgs/TFMessage`` of the camera mount: ``child`` (the optical frame) in ``parent``
    (the base frame), as ``/tf_static`` carries it."""
    m = mount.camera_to_base()
    x, y, z, w = quaternion(m[:3, :3])
    tf = msg_type("geometry_msgs/msg/TransformStamped")(
        header=header(stamp_ns, parent),
        child_frame_id=child,
        transform=msg_type("geometry_msgs/msg/Transform")(
            translation=msg_type("geometry_msgs/msg/Vector3")(
                x=float(m[0, 3]), y=float(m[1, 3]), z=float(m[2, 3])
            ),
            rotation=msg_type("geometry_msgs/msg/Quaternion")(x=x, y=y, z=z, w=w),
        ),
    )
    return msg_type(TF_MESSAGE)(transforms=[tf])


def mount_of(msg: Any, parent: str, child: str) -> CameraMount | None:
    """The CameraMount in a TFMessage's ``parent`` → ``child`` transform, None when it has none.

    Raises:
        Ros2MessageError: the transform is not a mount (the camera rolled or turned sideways:
            ``CameraMount`` holds a height, a downward tilt and offsets only), or out of range.
    """
    for tf in msg.transforms:
        if tf.header.frame_id != parent or tf.child_frame_id != child:
            continue
        q, t = tf.transform.rotation, tf.transform.translation
        x, y, z, w = q.x, q.y, q.z, q.w
        # The camera's forward axis (third column of the rotation) is (cos t, 0, -sin t) in
        # the base frame for a downward tilt t.
        fwd_x, fwd_z = 2 * (x * z + y * w), 1 - 2 * (x * x + y * y)
        tilt = math.degrees(math.atan2(-fwd_z, fwd_x))
        try:
            mount = CameraMount(height_m=t.z, tilt_deg=tilt, x_m=t.x, y_m=t.y)
        except ValidationError as exc:
            raise Ros2MessageError(
                f"{parent} -> {child}: not a camera mount ({_one_line(exc)})"
            ) from None
        want = np.array(quaternion(mount.camera_to_base()[:3, :3]))
        got = np.array([q.x, q.y, q.z, q.w])
        if min(np.abs(want - got).max(), np.abs(want + got).max()) > 1e-3:
            raise Ros2MessageError(
                f"{parent} -> {child}: the rotation is not a pure downward tilt of the camera"
            )
        return mount
    return None
