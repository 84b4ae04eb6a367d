"""Domain errors shared by every capture driver."""

from __future__ import annotations


class DriverError(Exception):
    """Base class for every capture-driver failure."""


class EndOfStream(DriverError):  # noqa: N818 (name fixed by the driver API)
    """The source has no more frames (end of a recording or of a finite synthetic path)."""


class DeviceNotFound(DriverError):  # noqa: N818
    """No camera (or recording) could be opened at the requested address."""


class StaleFrame(DriverError):  # noqa: N818
    """The newest frame is older than the caller's maximum age."""
