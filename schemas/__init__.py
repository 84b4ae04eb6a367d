"""The wire contract shared by every process: typed messages, key expressions and encoding."""

from __future__ import annotations

from .control import (
    ControllerStatus,
    ControlMode,
    Odometry,
    ReloadReply,
    ReloadRequest,
    UserCommand,
    VelocityCommand,
)
from .detections import (
    BedInfo,
    DeskInfo,
    Detection,
    DetectionSet,
    DoorInfo,
    Metrics,
    Pose2D,
    StageStats,
)
from .frames import CameraIntrinsics, CameraMount, RgbdFrame
from .wire import WireError, decode, encode

__all__ = [
    "BedInfo",
    "CameraIntrinsics",
    "CameraMount",
    "ControlMode",
    "ControllerStatus",
    "DeskInfo",
    "Detection",
    "DetectionSet",
    "DoorInfo",
    "Metrics",
    "Odometry",
    "Pose2D",
    "ReloadReply",
    "ReloadRequest",
    "RgbdFrame",
    "StageStats",
    "UserCommand",
    "VelocityCommand",
    "WireError",
    "decode",
    "encode",
]
