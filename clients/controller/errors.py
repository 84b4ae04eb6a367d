"""Domain errors of the shared controller."""

from __future__ import annotations


class ControllerError(Exception):
    """Base of the controller's errors."""


class ConfigError(ControllerError, ValueError):
    """A controller configuration that cannot be used; the message names the value and the fix."""


class InputError(ControllerError, ValueError):
    """An input (command, odometry, detection, obstacle points) that must not be acted on."""
