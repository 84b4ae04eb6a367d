"""Enrolment: teach the 2D model a new object from a pass of the chair's own RGB-D camera.

Kept out of the core: it orchestrates both modules (the 3D extraction finds and masks the
object, the 2D tracker follows it, the 2D model learns it), which the core's contract keeps
independent of each other. ``perception enroll`` is :mod:`.cli`.
"""

from __future__ import annotations

from .build import EnrollConfig, EnrollSummary, enroll
from .errors import EnrollError

__all__ = ["EnrollConfig", "EnrollError", "EnrollSummary", "enroll"]
