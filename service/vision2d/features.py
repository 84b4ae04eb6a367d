"""Local features (keypoints + descriptors) computed once per frame and shared by every stage."""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass
from typing import Any, Literal

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from .errors import ImageError

logger = logging.getLogger(__name__)

Descriptor = Literal["sift", "rootsift", "orb", "akaze"]
DESCRIPTORS: tuple[str, ...] = ("sift", "rootsift", "orb", "akaze")

#: Per descriptor: (descriptor length, dtype name). AKAZE is OpenCV's full-size MLDB (486 bits).
DESCRIPTOR_SHAPES: dict[str, tuple[int, str]] = {
    "sift": (128, "float32"),
    "rootsift": (128, "float32"),
    "orb": (32, "uint8"),
    "akaze": (61, "uint8"),
}


def is_binary_descriptor(descriptor: str) -> bool:
    """True for descriptors compared by Hamming distance (ORB, AKAZE)."""
    return DESCRIPTOR_SHAPES[descriptor][1] == "uint8"


class FeatureConfig(BaseModel):
    """How keypoints and descriptors are computed (one per model; hashable, so detectors cache)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    descriptor: Descriptor = Field(
        default="rootsift",
        description="Keypoint detector + descriptor (rootsift: best in `perception bench 2d`).",
    )
    max_features: int = Field(
        default=1000, ge=16, le=20000, description="Keep at most this many keypoints, strongest."
    )
    working_width_px: int | None = Field(
        default=640,
        ge=64,
        description="Downscale wider images to this width before detection (None: never).",
    )
    sift_contrast_threshold: float = Field(
        default=0.01,
        gt=0,
        description="SIFT DoG contrast threshold (OpenCV's default 0.04 loses the blurred, "
        "low-contrast keypoints: recall at σ = 3 px blur 0.68 → 0.95, docs/RESULTS.md).",
    )
    sift_edge_threshold: float = Field(default=10.0, gt=0, description="SIFT edge rejection.")
    sift_octave_layers: int = Field(
        default=3, ge=1, le=8, description="SIFT scale levels per octave (Lowe: 3)."
    )
    sift_sigma: float = Field(
        default=1.6,
        gt=0.0,
        le=8.0,
        description="SIFT blur of each octave's base, in pixels of that octave (Lowe: 1.6). "
        "OpenCV doubles the image first, so the finest scale is sift_sigma / (2 × "
        "pyramid_scale) full-resolution pixels: 1.6 × pyramid_scale keeps today's 0.8 px.",
    )
    pyramid_scale: float = Field(
        default=1.0,
        gt=0.0,
        le=1.0,
        description="Further downscale factor after working_width_px (0.5: detect on the next "
        "pyramid level, about 4× fewer pixels; positions are mapped back to full resolution).",
    )
    keypoint_grid: tuple[int, int] | None = Field(
        default=None,
        description="(columns, rows): spread the max_features budget over this grid, the "
        "strongest keypoints of each cell first (None: the strongest over the whole image).",
    )
    grid_oversample: float = Field(
        default=2.0,
        ge=1.0,
        le=8.0,
        description="With keypoint_grid: the detector keeps this many times max_features "
        "strongest candidates before the per-cell selection.",
    )
    describe_selected: bool = Field(
        default=False,
        description="With keypoint_grid (SIFT, RootSIFT): detect the candidates first, select "
        "the budget, then compute descriptors only for the kept ones (False: descriptors for "
        "every candidate, then the selection). OpenCV's SIFT builds its Gaussian pyramid again "
        "for the descriptors, so this costs more than it saves (docs/PERFORMANCE.md, speed2d).",
    )
    orb_fast_threshold: int = Field(default=20, ge=1, description="ORB FAST threshold.")
    akaze_threshold: float = Field(default=0.001, gt=0, description="AKAZE detector threshold.")


@dataclass(frozen=True)
class Features:
    """Keypoints and descriptors of one image.

    Attributes:
        xy: (N, 2) float32 keypoint positions (u, v) in full-resolution pixels.
        descriptors: (N, D) float32 (SIFT, RootSIFT) or uint8 (ORB, AKAZE, packed bits).
        sizes: (N,) float32 keypoint diameters in full-resolution pixels.
        angles: (N,) float32 keypoint orientations in degrees.
        image_size: (width, height) of the full-resolution image in pixels.
        descriptor: which descriptor produced ``descriptors``.
    """

    xy: np.ndarray
    descriptors: np.ndarray
    sizes: np.ndarray
    angles: np.ndarray
    image_size: tuple[int, int]
    descriptor: str = "sift"

    def __len__(self) -> int:
        return int(self.xy.shape[0])

    @property
    def is_binary(self) -> bool:
        """True when descriptors are packed bits (Hamming distance)."""
        return self.descriptors.dtype == np.uint8

    def select(self, index: np.ndarray) -> Features:
        """Return the subset of keypoints given by a boolean mask or an index array."""
        return Features(
            xy=self.xy[index],
            descriptors=self.descriptors[index],
            sizes=self.sizes[index],
            angles=self.angles[index],
            image_size=self.image_size,
            descriptor=self.descriptor,
        )

    @classmethod
    def empty(cls, descriptor: str, image_size: tuple[int, int] = (0, 0)) -> Features:
        """A keypoint-free result with correctly shaped, typed arrays."""
        dim, dtype = DESCRIPTOR_SHAPES[descriptor]
        return cls(
            xy=np.zeros((0, 2), np.float32),
            descriptors=np.zeros((0, dim), dtype),
            sizes=np.zeros(0, np.float32),
            angles=np.zeros(0, np.float32),
            image_size=image_size,
            descriptor=descriptor,
        )


def to_gray(image: np.ndarray) -> np.ndarray:
    """Convert an image to 8-bit grayscale.

    Args:
        image: (H, W) gray, (H, W, 3) BGR or (H, W, 4) BGRA; uint8, uint16, bool or float in [0, 1].

    Returns:
        (H, W) uint8.

    Raises:
        ImageError: when the array is not an image.
    """
    if not isinstance(image, np.ndarray) or image.ndim not in (2, 3) or image.size == 0:
        shape = getattr(image, "shape", None)
        raise ImageError(f"not an image: shape={shape}; expected (H, W) or (H, W, 3|4)")
    img = image
    if img.dtype == np.bool_:
        img = img.astype(np.uint8) * 255
    elif img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    elif img.dtype != np.uint8:
        f = np.asarray(img, dtype=np.float32)
        if float(np.nanmax(f)) <= 1.0:
            f = f * 255.0
        img = np.clip(np.nan_to_num(f), 0, 255).astype(np.uint8)
    if img.ndim == 3:
        channels = img.shape[2]
        if channels == 1:
            img = img[:, :, 0]
        elif channels == 3:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        elif channels == 4:
            img = cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY)
        else:
            raise ImageError(f"not an image: {channels} channels; expected 1, 3 or 4")
    return np.ascontiguousarray(img)


_local = threading.local()


def _detector(config: FeatureConfig) -> Any:
    """One cv2 detector per config and per thread (cv2 Feature2D objects are not re-entrant)."""
    cache: dict[FeatureConfig, Any] | None = getattr(_local, "detectors", None)
    if cache is None:
        cache = {}
        _local.detectors = cache
    det = cache.get(config)
    if det is None:
        if config.descriptor in ("sift", "rootsift"):
            det = cv2.SIFT.create(
                nfeatures=_candidates(config),
                nOctaveLayers=config.sift_octave_layers,
                contrastThreshold=config.sift_contrast_threshold,
                edgeThreshold=config.sift_edge_threshold,
                sigma=config.sift_sigma,
            )
        elif config.descriptor == "orb":
            det = cv2.ORB.create(
                nfeatures=_candidates(config), fastThreshold=config.orb_fast_threshold
            )
        else:
            det = cv2.xfeatures2d.AKAZE.create(threshold=config.akaze_threshold)
        cache[config] = det
        logger.debug("event=detector_created descriptor=%s", config.descriptor)
    return det


def _candidates(config: FeatureConfig) -> int:
    """Keypoints the cv2 detector keeps: the budget, or more when a grid selects among them."""
    if config.keypoint_grid is None:
        return config.max_features
    return round(config.max_features * config.grid_oversample)


def grid_select(
    xy: np.ndarray,
    response: np.ndarray,
    budget: int,
    grid: tuple[int, int],
    image_size: tuple[int, int],
) -> np.ndarray:
    """Indices of at most ``budget`` keypoints spread over a grid, strongest per cell first.

    Each of the ``cols × rows`` cells gets an equal quota (``budget // cells``, at least 1); the
    budget the sparse cells leave unused goes to the strongest remaining keypoints anywhere, so
    textured regions still get more than plain quotas would allow.

    Args:
        xy: (N, 2) keypoint positions (u, v), pixels of the image that was searched.
        response: (N,) detector response (larger: stronger).
        budget: keypoints to keep.
        grid: (columns, rows) of the grid, each ≥ 1.
        image_size: (width, height) of that image, pixels.

    Returns:
        (M,) int64 indices into the keypoints, M = min(N, budget), strongest first.
    """
    n = int(xy.shape[0])
    if n <= budget:
        return np.argsort(-response, kind="stable").astype(np.int64)
    cols, rows = max(int(grid[0]), 1), max(int(grid[1]), 1)
    w, h = max(image_size[0], 1), max(image_size[1], 1)
    cu = np.clip((xy[:, 0] * cols / w).astype(np.int64), 0, cols - 1)
    cv = np.clip((xy[:, 1] * rows / h).astype(np.int64), 0, rows - 1)
    cell = cv * cols + cu
    order = np.argsort(-response, kind="stable")
    # Rank of each keypoint among its cell's, strongest = 0 (a stable sort by cell keeps the
    # response order inside each cell).
    by_cell = order[np.argsort(cell[order], kind="stable")]
    sorted_cells = cell[by_cell]
    first = np.searchsorted(sorted_cells, sorted_cells, side="left")
    rank = np.empty(n, np.int64)
    rank[by_cell] = np.arange(n) - first
    quota = max(budget // (cols * rows), 1)
    keep = rank < quota
    if int(keep.sum()) > budget:
        keep[:] = False
        keep[order[rank[order] < quota][:budget]] = True
    spare = budget - int(keep.sum())
    if spare > 0:
        rest = order[~keep[order]][:spare]
        keep[rest] = True
    chosen = order[keep[order]]
    return np.asarray(chosen, np.int64)


def root_sift(descriptors: np.ndarray) -> np.ndarray:
    """RootSIFT (Arandjelović & Zisserman 2012): L1-normalise, then element-wise square root.

    Args:
        descriptors: (N, 128) SIFT descriptors, non-negative.

    Returns:
        (N, 128) float32, each row of unit L2 norm (Hellinger kernel becomes a dot product).
    """
    d = descriptors.astype(np.float32)
    d /= d.sum(axis=1, keepdims=True) + 1e-7
    return np.sqrt(d, out=d)


#: RootSIFT components lie in [0, 1]; model databases keep them on a 1/255 grid (8 bits).
ROOTSIFT_LEVELS = 255


def quantize_rootsift(descriptors: np.ndarray) -> np.ndarray:
    """RootSIFT descriptors rounded to multiples of 1/255 (float32, storable as uint8 exactly).

    Model views are quantized so a model file holds one byte per value (4× smaller) and a
    reloaded model matches bit for bit; the 1/255 step is far below descriptor noise.
    """
    q = np.round(np.asarray(descriptors, np.float32) * ROOTSIFT_LEVELS).astype(np.uint8)
    return np.asarray(q.astype(np.float32) / np.float32(ROOTSIFT_LEVELS))


def extract_features(image: np.ndarray, config: FeatureConfig | None = None) -> Features:
    """Detect keypoints and compute descriptors.

    The image is converted to grayscale and, when wider than ``config.working_width_px``,
    downscaled first; keypoint positions and sizes are mapped back to full-resolution pixels.

    Args:
        image: (H, W) gray or (H, W, 3) BGR image (see :func:`to_gray` for accepted dtypes).
        config: feature settings; ``FeatureConfig()`` (RootSIFT, 1000 keypoints) when None.

    Returns:
        The :class:`Features` of the image (possibly empty).
    """
    cfg = config or FeatureConfig()
    gray = to_gray(image)
    h, w = gray.shape
    scale = cfg.pyramid_scale
    if cfg.working_width_px is not None and w > cfg.working_width_px:
        scale *= cfg.working_width_px / w
    if scale != 1.0:
        size = (max(1, round(w * scale)), max(1, round(h * scale)))
        gray = cv2.resize(gray, size, interpolation=cv2.INTER_AREA)
        # The exact factor of the resized image (rounding), so positions map back exactly.
        scale = size[0] / w
    if (
        cfg.describe_selected
        and cfg.keypoint_grid is not None
        and not is_binary_descriptor(cfg.descriptor)
    ):
        keypoints, desc = _detect_select_describe(gray, cfg)
    else:
        keypoints, desc = _describe_then_select(gray, cfg)
    if desc is None or len(keypoints) == 0:
        return Features.empty(cfg.descriptor, (w, h))
    xy = np.asarray(cv2.KeyPoint.convert(keypoints), np.float32).reshape(-1, 2)
    sizes = np.array([k.size for k in keypoints], np.float32)
    angles = np.array([k.angle for k in keypoints], np.float32)
    if scale != 1.0:
        # Pixel centres: u_full + 0.5 = (u_small + 0.5) / scale.
        xy = (xy + 0.5) / scale - 0.5
        sizes /= scale
    if cfg.descriptor == "rootsift":
        desc = root_sift(desc)
    elif cfg.descriptor == "sift":
        desc = desc.astype(np.float32, copy=False)
    return Features(
        xy=np.ascontiguousarray(xy, np.float32),
        descriptors=np.ascontiguousarray(desc),
        sizes=sizes,
        angles=angles,
        image_size=(w, h),
        descriptor=cfg.descriptor,
    )


def _describe_then_select(gray: np.ndarray, cfg: FeatureConfig) -> tuple[Any, np.ndarray | None]:
    """Descriptors for every candidate in one pass (one pyramid), then the budget selection."""
    keypoints, desc = _detector(cfg).detectAndCompute(gray, None)
    if desc is None or len(keypoints) == 0:
        return [], None
    if cfg.keypoint_grid is not None or (
        cfg.descriptor == "akaze" and len(keypoints) > cfg.max_features
    ):
        order = _select(keypoints, gray, cfg)
        keypoints = [keypoints[i] for i in order]
        desc = desc[order]
    return keypoints, desc


def _detect_select_describe(gray: np.ndarray, cfg: FeatureConfig) -> tuple[Any, np.ndarray | None]:
    """Detect the candidates, select the budget, then describe only the kept keypoints."""
    det = _detector(cfg)
    candidates = det.detect(gray, None)
    if len(candidates) == 0:
        return [], None
    kept = [candidates[i] for i in _select(candidates, gray, cfg)]
    # compute() may drop keypoints it cannot describe: use the keypoints it returns.
    keypoints, desc = det.compute(gray, kept)
    if desc is None or len(keypoints) == 0:
        return [], None
    return list(keypoints), desc


def _select(keypoints: Any, gray: np.ndarray, cfg: FeatureConfig) -> np.ndarray:
    """Indices of the kept keypoints: grid-spread (``keypoint_grid``) or the strongest."""
    response = np.array([k.response for k in keypoints], np.float32)
    if cfg.keypoint_grid is None:
        return np.argsort(-response, kind="stable")[: cfg.max_features]
    xy = np.asarray(cv2.KeyPoint.convert(keypoints), np.float32).reshape(-1, 2)
    small = (gray.shape[1], gray.shape[0])
    return grid_select(xy, response, cfg.max_features, cfg.keypoint_grid, small)
