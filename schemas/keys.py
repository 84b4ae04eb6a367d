"""Every Zenoh key expression of the system, built by functions; nowhere else."""

from __future__ import annotations

import re

ROOT = "wheelchair"
DEFAULT_ROBOT = "jiaolong"

_CHUNK = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")
#: Longest cluster member id: its worker tokens ``serve-<member>-worker-<i>`` stay one chunk of
#: at most 64 characters, and its Metrics' component name within the field's 64.
MAX_MEMBER_ID = 48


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


def _member_id(member_id: str) -> str:
    _chunk(member_id, "member id")
    if len(member_id) > MAX_MEMBER_ID:
        raise ValueError(f"member id {member_id!r}: at most {MAX_MEMBER_ID} characters")
    return member_id


def serve_component(member_id: str | None = None) -> str:
    """The component name of a ``perception serve`` process: its ``alive/…`` token.

    ``serve`` alone; ``serve-<member>`` for a cluster member, so that members on one robot each
    have their own token (one leaving never hides another) and their own Metrics key.
    """
    return "serve" if member_id is None else f"serve-{_member_id(member_id)}"


def serve_worker_component(index: int, member_id: str | None = None) -> str:
    """The token name of serve's worker ``index``: ``serve-worker-<i>``, or
    ``serve-<member>-worker-<i>`` for a cluster member's."""
    return f"{serve_component(member_id)}-worker-{int(index)}"


def member_metrics(robot: str = DEFAULT_ROBOT, member_id: str = "*") -> str:
    """A cluster member's Metrics (component ``serve-<member>``; ``*`` for every member's).

    Matched by :func:`metrics_all`, and named like the member's liveliness token, so that a
    dashboard shows one row per member with both.
    """
    if member_id == "*":
        return f"{robot_prefix(robot)}/serve-$*/metrics"
    return metrics(robot, serve_component(member_id))


def member(robot: str = DEFAULT_ROBOT, member_id: str = "*") -> str:
    """Liveliness token of a live ``perception serve --cluster`` member (``*`` to watch all)."""
    tail = member_id if member_id == "*" else _chunk(member_id, "member id")
    return f"{robot_prefix(robot)}/perception/member/{tail}"


def shard(robot: str = DEFAULT_ROBOT, member_id: str = "*") -> str:
    """One cluster member's untracked DetectionSets, to the sequencer (``*`` for all members)."""
    tail = member_id if member_id == "*" else _chunk(member_id, "member id")
    return f"{robot_prefix(robot)}/perception/shard/{tail}"


def control_reload(robot: str = DEFAULT_ROBOT) -> str:
    """Queryable of ``perception serve``: a ReloadRequest swaps the model, a ReloadReply answers."""
    return f"{robot_prefix(robot)}/perception/control/reload"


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
    (
        "wheelchair/<robot>/serve-<member>/metrics",
        "Metrics",
        "a cluster member's health, 1 Hz (its tokens: alive/serve-<member>[-worker-<i>])",
    ),
    ("wheelchair/<robot>/perception/member/<member>", "liveliness", "a live cluster member"),
    ("wheelchair/<robot>/perception/shard/<member>", "DetectionSet", "a member's raw results"),
    (
        "wheelchair/<robot>/perception/control/reload",
        "ReloadRequest",
        "queryable: swap the model (operator roles only), answered by a ReloadReply",
    ),
    ("wheelchair/<robot>/cmd/user", "UserCommand", "the user's joystick"),
    ("wheelchair/<robot>/cmd/vel", "VelocityCommand", "commands to the motors"),
    ("wheelchair/<robot>/odom", "Odometry", "wheel odometry"),
    ("wheelchair/<robot>/controller/status", "ControllerStatus", "controller mode and message"),
]
