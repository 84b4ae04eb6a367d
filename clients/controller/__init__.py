"""The wheelchair's shared controller: shared control, target behaviours, node and simulation."""

from __future__ import annotations

from .config import (
    BehaviourConfig,
    ChairConfig,
    ControllerConfig,
    SharedControlConfig,
)
from .core import Controller, ControlOutput, TickInfo

__all__ = [
    "BehaviourConfig",
    "ChairConfig",
    "ControlOutput",
    "Controller",
    "ControllerConfig",
    "SharedControlConfig",
    "TickInfo",
]
