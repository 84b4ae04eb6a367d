"""Domain errors of the 3D module; `locate` turns each into a Detection's `reason`."""

from __future__ import annotations

from typing import Any

import numpy as np


class Vision3DError(Exception):
    """Base class of every 3D-stage failure; its message becomes a Detection's `reason`."""

    reason: str = "error"

    def __init__(self, message: str, *, reason: str | None = None) -> None:
        super().__init__(message)
        if reason is not None:
            self.reason = reason


class BadInputError(Vision3DError):
    """The frame or the quadrilateral cannot be used (shape, NaN corners, degenerate quad)."""

    reason = "bad_input"


def as_numbers(value: Any, name: str, reason: str) -> np.ndarray:
    """``value`` as a float64 array.

    Raises:
        BadInputError: it is not numbers (the message names ``name``; ``reason`` its code).
    """
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise BadInputError(f"{name}: not numbers ({exc})", reason=reason) from None


class ExtractionError(Vision3DError):
    """No object cloud could be extracted (no depth in the region, too few points, no cluster)."""

    reason = "extraction_failed"


class GeometryError(Vision3DError):
    """The object cloud does not define a box (flat, too few points, degenerate footprint)."""

    reason = "geometry_failed"
