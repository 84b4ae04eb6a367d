"""The wire contract shared by every process: typed messages, key expressions and encoding."""

from __future__ import annotations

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
from schemas.control import (
    ControllerStatus,
    ControlMode,
    Odometry,
    UserCommand,
    VelocityCommand,
)
from schemas.frames import CameraIntrinsics, CameraMount, RgbdFrame
from schemas.wire import WireError, decode, encode

__all__ = [
    "ControlMode",
    "ControllerStatus",
    "Odometry",
    "UserCommand",
    "VelocityCommand",
    "BedInfo",
    "CameraIntrinsics",
    "CameraMount",
    "DeskInfo",
    "Detection",
    "DetectionSet",
    "DoorInfo",
    "Metrics",
    "Pose2D",
    "RgbdFrame",
    "StageStats",
    "WireError",
    "decode",
    "encode",
]
