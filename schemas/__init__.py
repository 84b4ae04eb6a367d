"""The wire contract shared by every process: typed messages, key expressions and encoding."""

from __future__ import annotations

from schemas.control import (
    ControllerStatus,
    ControlMode,
    Odometry,
    UserCommand,
    VelocityCommand,
)
from schemas.detections import (
    BedInfo,
    DeskInfo,
    Detection,
    DetectionSet,
    DoorInfo,
    Metrics,
    Pose2D,
    StageStats,
)
from schemas.frames import CameraIntrinsics, CameraMount, RgbdFrame
from schemas.wire import WireError, decode, encode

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
    "RgbdFrame",
    "StageStats",
    "UserCommand",
    "VelocityCommand",
    "WireError",
    "decode",
    "encode",
]
