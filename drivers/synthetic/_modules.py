"""Explicit, lazy imports of this package's modules for its ``__getattr__`` exports."""

from __future__ import annotations

from types import ModuleType


def load(name: str) -> ModuleType:
    """The submodule ``name``, imported on first use."""
    if name == "clutter":
        from . import clutter

        return clutter
    if name == "furniture":
        from . import furniture

        return furniture
    if name == "materials":
        from . import materials

        return materials
    if name == "mesh":
        from . import mesh

        return mesh
    if name == "noise":
        from . import noise

        return noise
    if name == "paths":
        from . import paths

        return paths
    if name == "record":
        from . import record

        return record
    if name == "render":
        from . import render

        return render
    if name == "scene":
        from . import scene

        return scene
    if name == "single":
        from . import single

        return single
    if name == "source":
        from . import source

        return source
    if name == "truth":
        from . import truth

        return truth
    if name == "views":
        from . import views

        return views
    raise AttributeError(f"no submodule {name!r}")
