"""2D module: which trained object is in the frame and where its four corners are.

Public names are imported on first use, so that ``service.vision2d.quadtrack`` (what the
tracking worker needs) does not load scikit-learn and SciPy into every process.
"""

from __future__ import annotations

from typing import Any

_EXPORTS = {
    "BagOfFeatures": "bof",
    "DatasetError": "errors",
    "Detection2D": "detector",
    "FeatureConfig": "features",
    "Features": "features",
    "ImageError": "errors",
    "Model2D": "model",
    "ModelError": "errors",
    "MultiViewDetector": "detector",
    "Recognizer": "model",
    "TrainingImage": "model",
    "View": "detector",
    "Vision2DError": "errors",
    "extract_features": "features",
    "load_model": "store",
    "save_model": "store",
    "train_recognizer": "model",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'service.vision2d' has no attribute {name!r}")
    from . import _modules

    return getattr(_modules.load(module), name)
