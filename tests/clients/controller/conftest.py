"""Builders shared by the controller tests: detections in front of the chair, fresh inputs."""

from __future__ import annotations

import math
import socket

import pytest
from wheelchair_perception.clients.controller.config import ControllerConfig
from wheelchair_perception.clients.controller.core import Controller
from wheelchair_perception.schemas.control import Odometry, UserCommand
from wheelchair_perception.schemas.detections import (
    DeskInfo,
    Detection,
    DetectionSet,
    DoorInfo,
    Pose2D,
)

T0_NS = 1_700_000_000_000_000_000


def free_port() -> int:
    """A free TCP port on 127.0.0.1."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def door_detection(
    distance_m: float = 3.0,
    opening_m: float = 1.2,
    lateral_m: float = 0.0,
    chair_width_m: float = 0.90,
) -> Detection:
    """A door straight ahead (base frame): its plane across the chair's path."""
    length = opening_m + 0.12
    need = chair_width_m + 0.10
    return Detection(
        id=1,
        label="door",
        score=0.9,
        corners_px=[(0, 0), (10, 0), (10, 10), (0, 10)],
        size_m=(length, 0.14, 2.05),
        base_position_m=(distance_m, lateral_m, 1.0),
        base_yaw_deg=90.0,
        distance_m=distance_m,
        door=DoorInfo(
            opening_width_m=opening_m,
            required_width_m=need,
            passable=opening_m >= need,
            approach=Pose2D(x_m=distance_m - 1.0, y_m=lateral_m, yaw_deg=0.0),
        ),
    )


def desk_detection(
    distance_m: float = 3.0, knee_height_m: float = 0.71, knee_width_m: float = 1.1
) -> Detection:
    """A desk ahead, its front edge distance_m away (base frame)."""
    return Detection(
        id=2,
        label="desk",
        score=0.9,
        corners_px=[(0, 0), (10, 0), (10, 10), (0, 10)],
        size_m=(1.2, 0.6, 0.74),
        base_position_m=(distance_m + 0.3, 0.0, 0.37),
        base_yaw_deg=90.0,
        distance_m=distance_m,
        desk=DeskInfo(
            knee_height_m=knee_height_m,
            knee_width_m=knee_width_m,
            required_height_m=0.65,
            required_width_m=1.0,
            dockable=knee_height_m >= 0.65 and knee_width_m >= 1.0,
            approach=Pose2D(x_m=distance_m - 0.6, y_m=0.0, yaw_deg=0.0),
        ),
    )


class Feeder:
    """Feeds a Controller with fresh inputs on a simulated clock (the chair does not move)."""

    def __init__(self, config: ControllerConfig | None = None) -> None:
        self.cfg = config or ControllerConfig()
        self.ctrl = Controller(self.cfg)
        self.t_ns = T0_NS
        self.seq = 0

    def tick(
        self,
        v: float = 0.5,
        omega: float = 0.0,
        detections: list[Detection] | None = None,
        user: bool = True,
        dets: bool = True,
        odom: bool = True,
        dt_s: float = 0.05,
    ):
        self.t_ns += round(dt_s * 1e9)
        if odom:
            self.ctrl.on_odom(Odometry(stamp_ns=self.t_ns, x_m=0.0, y_m=0.0, yaw_rad=0.0))
        if user:
            self.ctrl.on_user(UserCommand(stamp_ns=self.t_ns, v_mps=v, omega_radps=omega))
        if dets:
            self.ctrl.on_detections(
                DetectionSet(seq=self.seq, stamp_ns=self.t_ns, detections=detections or [])
            )
            self.seq += 1
        return self.ctrl.step(self.t_ns)


@pytest.fixture
def feeder() -> Feeder:
    return Feeder()


def deg(x: float) -> float:
    return math.radians(x)
