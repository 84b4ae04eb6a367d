"""Every Zenoh key expression of the system, built by functions; nowhere else."""

from __future__ import annotations

import re

ROOT = "wheelchair"
DEFAULT_ROBOT = "jiaolong"

_CHUNK = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")


def _chunk(value: str, what: str) -> str:
    if not _CHUNK.match(value):
        raise ValueError(
            f"{what} {value!r}: use 1-64 letters, digits, '_', '-' or '.' (no '/', '*', '$', '?')"
        )
    return value


def robot_prefix(robot: str = DEFAULT_ROBOT) -> str:
    """``wheelchair/<robot>``."""
    return f"{ROOT}/{_chunk(robot, 'robot id')}"


def camera_rgbd(robot: str = DEFAULT_ROBOT) -> str:
    """RgbdFrame stream from the capture process."""
    return f"{robot_prefix(robot)}/camera/rgbd"


def detections(robot: str = DEFAULT_ROBOT) -> str:
    """A DetectionSet for every processed frame."""
    return f"{robot_prefix(robot)}/perception/detections"


def latest(robot: str = DEFAULT_ROBOT, label: str = "**") -> str:
    """Queryable: the latest Detection of ``label`` (``**`` for all labels)."""
    tail = label if label == "**" else _chunk(label, "label")
    return f"{robot_prefix(robot)}/perception/latest/{tail}"


def latest_label(key: str) -> str:
    """The label at the end of a ``…/perception/latest/<label>`` key."""
    return key.rsplit("/", 1)[-1]


def metrics(robot: str = DEFAULT_ROBOT, component: str = "perception") -> str:
    """Metrics of a component, about once a second (``perception/metrics`` for the service)."""
    return f"{robot_prefix(robot)}/{_chunk(component, 'component')}/metrics"


def metrics_all(robot: str = DEFAULT_ROBOT) -> str:
    """Metrics of every component (``wheelchair/<robot>/*/metrics``)."""
    return f"{robot_prefix(robot)}/*/metrics"


def alive(robot: str = DEFAULT_ROBOT, component: str = "**") -> str:
    """Liveliness token of a component process (``**`` to watch all)."""
    tail = component if component == "**" else _chunk(component, "component")
    return f"{robot_prefix(robot)}/alive/{tail}"


def member(robot: str = DEFAULT_ROBOT, member_id: str = "*") -> str:
    """Liveliness token of a live ``perception serve --cluster`` member (``*`` to watch all)."""
    tail = member_id if member_id == "*" else _chunk(member_id, "member id")
    return f"{robot_prefix(robot)}/perception/member/{tail}"


def shard(robot: str = DEFAULT_ROBOT, member_id: str = "*") -> str:
    """One cluster member's untracked DetectionSets, to the sequencer (``*`` for all members)."""
    tail = member_id if member_id == "*" else _chunk(member_id, "member id")
    return f"{robot_prefix(robot)}/perception/shard/{tail}"


def cmd_user(robot: str = DEFAULT_ROBOT) -> str:
    """UserCommand: the user's joystick."""
    return f"{robot_prefix(robot)}/cmd/user"


def cmd_vel(robot: str = DEFAULT_ROBOT) -> str:
    """VelocityCommand to the motor controller."""
    return f"{robot_prefix(robot)}/cmd/vel"


def odom(robot: str = DEFAULT_ROBOT) -> str:
    """Odometry from the wheel encoders."""
    return f"{robot_prefix(robot)}/odom"


def controller_status(robot: str = DEFAULT_ROBOT) -> str:
    """ControllerStatus: mode, target and the sentence for the user."""
    return f"{robot_prefix(robot)}/controller/status"


# The public layout, for the README table and the dashboard: (key pattern, message, meaning).
LAYOUT: list[tuple[str, str, str]] = [
    ("wheelchair/<robot>/camera/rgbd", "RgbdFrame", "color + registered depth from the capture"),
    ("wheelchair/<robot>/perception/detections", "DetectionSet", "one per processed frame"),
    ("wheelchair/<robot>/perception/latest/<label>", "Detection", "queryable, latest per label"),
    ("wheelchair/<robot>/perception/metrics", "Metrics", "service health, 1 Hz"),
    ("wheelchair/<robot>/alive/<component>", "liveliness", "one token per running process"),
    ("wheelchair/<robot>/perception/member/<member>", "liveliness", "a live cluster member"),
    ("wheelchair/<robot>/perception/shard/<member>", "DetectionSet", "a member's raw results"),
    ("wheelchair/<robot>/cmd/user", "UserCommand", "the user's joystick"),
    ("wheelchair/<robot>/cmd/vel", "VelocityCommand", "commands to the motors"),
    ("wheelchair/<robot>/odom", "Odometry", "wheel odometry"),
    ("wheelchair/<robot>/controller/status", "ControllerStatus", "controller mode and message"),
]
