"""Domain errors of the 2D module: bad models, bad datasets, bad images."""

from __future__ import annotations


class Vision2DError(Exception):
    """Base class of every error raised by ``service.vision2d``."""


class ModelError(Vision2DError):
    """A model directory is missing, corrupted, truncated or of an incompatible version."""


class DatasetError(Vision2DError):
    """A training or evaluation dataset is empty, has an empty class or unusable content."""


class ImageError(Vision2DError):
    """An image file cannot be read or an array is not an image."""


class NotFittedError(Vision2DError, ValueError):
    """A model was used before ``fit`` (mirrors scikit-learn's NotFittedError)."""
