"""Control messages: the user's joystick, odometry, velocity commands, controller status, and
the service's model reload request and reply."""

from __future__ import annotations

from enum import Enum
from typing import ClassVar

from pydantic import Field

from .base import WireModel


class ControlMode(str, Enum):
    """What the shared controller is doing."""

    UNKNOWN = "unknown"
    STOP = "stop"
    SHARED = "shared"
    DOOR = "door"
    DESK = "desk"
    BED = "bed"


class UserCommand(WireModel):
    """The user's joystick command."""

    robot: str = Field(default="jiaolong", min_length=1, max_length=64, description="Robot id.")
    stamp_ns: int = Field(ge=0, description="When the command was read, ns since epoch.")
    v_mps: float = Field(ge=-3, le=3, description="Requested forward speed, m/s.")
    omega_radps: float = Field(ge=-6, le=6, description="Requested turn rate, rad/s, CCW > 0.")


class Odometry(WireModel):
    """The chair's pose and velocity from wheel encoders, in the odometry frame."""

    robot: str = Field(default="jiaolong", min_length=1, max_length=64, description="Robot id.")
    stamp_ns: int = Field(ge=0, description="Measurement time, ns since epoch.")
    x_m: float = Field(description="Position x, metres.")
    y_m: float = Field(description="Position y, metres.")
    yaw_rad: float = Field(description="Heading, radians, CCW from +x.")
    v_mps: float = Field(default=0.0, description="Forward speed, m/s.")
    omega_radps: float = Field(default=0.0, description="Turn rate, rad/s.")


class VelocityCommand(WireModel):
    """The command sent to the motor controller."""

    robot: str = Field(default="jiaolong", min_length=1, max_length=64, description="Robot id.")
    stamp_ns: int = Field(ge=0, description="When the command was computed, ns since epoch.")
    v_mps: float = Field(ge=-3, le=3, description="Forward speed, m/s.")
    omega_radps: float = Field(ge=-6, le=6, description="Turn rate, rad/s, CCW > 0.")
    mode: ControlMode = Field(default=ControlMode.UNKNOWN, description="Controller mode.")
    user_weight: float = Field(
        default=1.0, ge=0, le=1, description="k: weight of the user's command (1 = all user)."
    )


class ControllerStatus(WireModel):
    """What the controller is doing and what it tells the user."""

    robot: str = Field(default="jiaolong", min_length=1, max_length=64, description="Robot id.")
    stamp_ns: int = Field(ge=0, description="Status time, ns since epoch.")
    mode: ControlMode = Field(default=ControlMode.UNKNOWN, description="Controller mode.")
    target_id: int = Field(default=0, ge=0, description="Track id of the target, 0 = none.")
    target_label: str | None = Field(default=None, max_length=64, description="Target class.")
    message: str = Field(default="", max_length=512, description="Sentence for the user.")
    refused: str | None = Field(
        default=None, max_length=512, description="Why a target behaviour was refused."
    )
    safety: float = Field(default=0.0, ge=0, le=1, description="Safety indicator.")
    comfort: float = Field(default=0.0, ge=0, le=1, description="Comfort indicator.")
    obedience: float = Field(default=0.0, ge=0, le=1, description="Obedience indicator.")
    user_weight: float = Field(default=1.0, ge=0, le=1, description="k, the user's weight.")
    stale_inputs: list[str] = Field(
        default_factory=list, max_length=16, description="Inputs too old to trust."
    )
    samples_missed: int = Field(
        default=0,
        ge=0,
        description="Detection sets the controller missed since it started: gaps in the "
        "service's sequence that its cache could no longer fill (left out of the payload "
        "while 0).",
    )

    #: Fields added after wire version 2 shipped: left out of the payload while at their
    #: default, so that a reader without them (unknown fields are refused) still decodes it.
    WIRE_OMIT_AT_DEFAULT: ClassVar[tuple[str, ...]] = ("samples_missed",)


class ReloadRequest(WireModel):
    """A query on ``…/perception/control/reload``: load a model and switch to it.

    ``model_dir`` names the folder to load; it must lie under the service's configured allowed
    root (``ServeConfig.reload_root``), else the reply is a refusal. None reloads the service's
    own model folder (the same swap as a change seen by the folder watch).
    """

    model_dir: str | None = Field(
        default=None,
        min_length=1,
        max_length=4096,
        description="Model folder to load, under the service's allowed root; None = its own.",
    )
    requested_by: str = Field(
        default="", max_length=64, description="Who asks (a user or node name), for the log."
    )


class ReloadReply(WireModel):
    """The service's answer to a ReloadRequest, sent after the switch or the failure."""

    ok: bool = Field(description="True when the new model serves every recognizer now.")
    model_id: str | None = Field(
        max_length=256,
        description="The model now serving ('<folder>@<first 12 hex of manifest sha256>'); "
        "after a failure, the old one that keeps running.",
    )
    error: str | None = Field(
        max_length=2048, description="Why the request was refused or the load failed; None if ok."
    )
    switched_ns: int | None = Field(
        ge=0, description="Wall clock of the switch, ns since epoch; None when nothing switched."
    )
