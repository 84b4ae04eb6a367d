"""Explicit, lazy imports of this package's modules for its ``__getattr__`` exports."""

from __future__ import annotations

from types import ModuleType


def load(name: str) -> ModuleType:
    """The submodule ``name``, imported on first use."""
    if name == "bof":
        from . import bof

        return bof
    if name == "detector":
        from . import detector

        return detector
    if name == "errors":
        from . import errors

        return errors
    if name == "features":
        from . import features

        return features
    if name == "model":
        from . import model

        return model
    if name == "store":
        from . import store

        return store
    raise AttributeError(f"no submodule {name!r}")
