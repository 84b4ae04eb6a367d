"""Doorways, desks and beds found by their geometry in the depth image alone (no 2D model)."""

from __future__ import annotations

from .detect import StructuresConfig, detect_structures

__all__ = ["StructuresConfig", "detect_structures"]
