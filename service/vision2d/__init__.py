"""2D module: which trained object is in the frame and where its four corners are."""

from __future__ import annotations

from service.vision2d.bof import BagOfFeatures
from service.vision2d.detector import Detection2D, MultiViewDetector, View
from service.vision2d.errors import DatasetError, ImageError, ModelError, Vision2DError
from service.vision2d.features import FeatureConfig, Features, extract_features
from service.vision2d.model import Model2D, Recognizer, TrainingImage, train_recognizer
from service.vision2d.store import load_model, save_model

__all__ = [
    "BagOfFeatures",
    "DatasetError",
    "Detection2D",
    "FeatureConfig",
    "Features",
    "ImageError",
    "Model2D",
    "ModelError",
    "MultiViewDetector",
    "Recognizer",
    "TrainingImage",
    "View",
    "Vision2DError",
    "extract_features",
    "load_model",
    "save_model",
    "train_recognizer",
]
