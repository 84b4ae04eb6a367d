"""Synthetic RGB-D driver: ray-cast indoor scenes with exact ground truth and Kinect v1 noise."""

from __future__ import annotations

from typing import Any

# Public names -> defining module; imported on first use so that `import drivers.synthetic`
# stays cheap (Open3D is loaded only when a renderer is needed).
_EXPORTS = {
    "Scene": "mesh",
    "SceneObject": "mesh",
    "GroundTruthBox": "mesh",
    "Light": "mesh",
    "TEXTURES": "materials",
    "build_scene": "scene",
    "single_object_scene": "single",
    "clutter_scene": "clutter",
    "people_scene": "clutter",
    "Renderer": "render",
    "RenderResult": "truth",
    "GroundTruthObject": "truth",
    "KinectNoise": "noise",
    "ColorEffects": "noise",
    "camera_path": "paths",
    "SyntheticSource": "source",
    "write_training_views": "views",
    "write_recording": "record",
    "make_montage": "record",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'drivers.synthetic' has no attribute {name!r}")
    from . import _modules

    return getattr(_modules.load(module), name)
