"""Surface materials of the synthetic scenes: bundled photos, procedural textures, mip pyramids."""

from __future__ import annotations

import math
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from ..errors import DriverError

TEXTURE_SIZE_PX = 512
"""Side of every material's level-0 texture (square; photos are cropped to the face aspect)."""

MIP_LEVELS = 4
"""Levels in every material's pyramid (512, 256, 128, 64 texels)."""


# Which bundled skimage.data photograph covers which face. Every class has its own images so a
# recognizer trained on one class never matches another; floor, walls and frames are procedural.
TEXTURES: dict[str, tuple[str, str]] = {
    "door_front": ("astronaut", "door leaf, front (room) side: full-height poster"),
    "door_back": ("rocket", "door leaf, far side: full-height poster"),
    "desk_top": ("coffee", "desk top: printed desk mat"),
    "desk_drawers": ("coins", "desk pedestal front: three drawer fronts (seams painted)"),
    "desk_modesty": ("stereo_motorcycle", "desk modesty panel, side facing the user"),
    "bed_cover": ("immunohistochemistry", "bed cover (tiled 0.9 m): mattress, valance, foot"),
    "bed_headboard": ("hubble_deep_field", "bed headboard, both faces"),
    "cabinet_doors": ("chelsea", "cabinet front: two doors (seam and handles painted)"),
    "cabinet_sides": ("grass", "cabinet side panels"),
    "box_front": ("camera", "box front and back"),
    "box_sides": ("gravel", "box left and right sides"),
    "box_top": ("text", "box top"),
    # Clutter (drivers/synthetic/clutter.py): never on a furniture class (page and brick are
    # photo classes of bench pipeline's 10-class model, whose room has no clutter).
    "clutter_books": ("page", "clutter: printed box on a shelf"),
    "clutter_poster": ("moon", "clutter: a poster on the wall behind"),
    "clutter_print": ("cat", "clutter: printed box / bench cushion"),
    "clutter_board": ("brick", "clutter: textured shelf back / furniture panel"),
    "clutter_clock": ("clock", "clutter: printed box"),
}

# Procedural low-texture materials: BGR base colour, noise amplitude (8-bit DN), noise blob
# size (texels). Mild, blurred noise gives the shading a real-world look without corners that
# SIFT would lock on to.
PROCEDURAL: dict[str, tuple[tuple[int, int, int], float, float]] = {
    "wall": ((205, 212, 218), 3.0, 24.0),
    "floor": ((118, 146, 172), 4.0, 16.0),
    "ceiling": ((232, 234, 235), 2.0, 32.0),
    "frame": ((226, 228, 230), 2.0, 16.0),
    "wood": ((62, 96, 138), 5.0, 10.0),
    "metal": ((150, 150, 146), 3.0, 12.0),
    "fabric": ((222, 224, 226), 3.0, 6.0),
    "neutral": ((128, 128, 128), 3.0, 20.0),
    # Clutter materials (only scenes with clutter use them).
    "shelf": ((160, 170, 178), 3.0, 14.0),
    "cardboard": ((92, 140, 176), 6.0, 8.0),
    "leaf": ((46, 112, 54), 14.0, 3.0),
    "pot": ((52, 78, 150), 4.0, 10.0),
    "skin": ((125, 155, 205), 4.0, 12.0),
    "shirt": ((150, 110, 80), 6.0, 6.0),
    "denim": ((110, 72, 45), 8.0, 3.0),
    "dark_fabric": ((26, 24, 28), 3.0, 5.0),
    "dark_plastic": ((30, 30, 34), 2.0, 16.0),
    "glossy_black": ((18, 18, 20), 2.0, 30.0),
}

SPECULAR: frozenset[str] = frozenset({"glossy_black", "metal"})
"""Materials that reflect the projector's pattern away (KinectNoise.specular_dropout_prob)."""


# --------------------------------------------------------------------------------------------
# Materials
# --------------------------------------------------------------------------------------------


@lru_cache(maxsize=32)
def load_photo(image_name: str) -> np.ndarray:
    """Load a bundled skimage.data photograph as (H, W, 3) uint8 BGR (read-only, cached).

    Args:
        image_name: function name in `skimage.data` (e.g. "astronaut").

    Returns:
        (H, W, 3) uint8 BGR array.

    Raises:
        DriverError: scikit-image (the bench extra) is not installed.
    """
    try:
        import skimage.data
    except ModuleNotFoundError as exc:  # not in the chair's install: the bench extra
        raise DriverError(
            "the synthetic driver's photo textures need scikit-image, which this install lacks: "
            "pip install 'wheelchair-perception[bench]'"
        ) from exc

    raw = getattr(skimage.data, image_name)()
    img = np.asarray(raw[0] if isinstance(raw, tuple) else raw)  # stereo pairs: left image
    if img.dtype == np.bool_:
        img = img.astype(np.uint8) * 255
    elif img.dtype != np.uint8:
        img = np.clip(img * (255.0 if img.max() <= 1.0 else 1.0), 0, 255).astype(np.uint8)
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    img = np.ascontiguousarray(img[:, :, 2::-1])  # RGB(A) -> BGR
    img.setflags(write=False)
    return img


def _crop_to_aspect(img: np.ndarray, aspect: float) -> np.ndarray:
    """Centre-crop an image to width/height = aspect."""
    h, w = img.shape[:2]
    if w / h > aspect:
        nw = max(1, round(h * aspect))
        x0 = (w - nw) // 2
        return img[:, x0 : x0 + nw]
    nh = max(1, round(w / aspect))
    y0 = (h - nh) // 2
    return img[y0 : y0 + nh, :]


def _tileable_noise(size: int, blob_px: float, rng: np.random.Generator) -> np.ndarray:
    """Periodic (tileable) smooth noise, zero mean, unit std, shape (size, size)."""
    white = rng.standard_normal((size, size))
    f = np.fft.fftfreq(size)
    fx, fy = np.meshgrid(f, f)
    kernel = np.exp(-2.0 * (math.pi * blob_px) ** 2 * (fx**2 + fy**2))
    smooth = np.real(np.fft.ifft2(np.fft.fft2(white) * kernel))
    return (smooth - smooth.mean()) / (smooth.std() + 1e-12)


def _paint_drawers(img: np.ndarray) -> np.ndarray:
    """Paint three drawer fronts (dark seams and a metal pull each) onto a pedestal texture."""
    out = img.copy()
    s = out.shape[0]
    for k in (1, 2):
        y = s * k // 3
        out[y - 3 : y + 3] = (40, 40, 40)
    for k in range(3):
        yc = int(s * (k + 0.5) / 3)
        cv2.rectangle(out, (s // 2 - 50, yc - 8), (s // 2 + 50, yc + 8), (180, 180, 175), -1)
        cv2.rectangle(out, (s // 2 - 50, yc - 8), (s // 2 + 50, yc + 8), (60, 60, 60), 2)
    return out


def _paint_cabinet_doors(img: np.ndarray) -> np.ndarray:
    """Paint the seam between two cabinet doors and their two vertical handles."""
    out = img.copy()
    s = out.shape[0]
    out[:, s // 2 - 3 : s // 2 + 3] = (35, 35, 35)
    for x in (s // 2 - 30, s // 2 + 22):
        cv2.rectangle(out, (x, s // 2 - 60), (x + 8, s // 2 + 60), (190, 190, 185), -1)
        cv2.rectangle(out, (x, s // 2 - 60), (x + 8, s // 2 + 60), (50, 50, 50), 2)
    return out


_PAINT: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "desk_drawers": _paint_drawers,
    "cabinet_doors": _paint_cabinet_doors,
}


@dataclass
class Material:
    """One texture with its mip pyramid.

    Attributes:
        name: unique key, e.g. "door_front@0.44" (photo, face aspect) or "wall" (procedural).
        levels: mip pyramid; level k is (S/2^k, S/2^k, 3) uint8 BGR, S = TEXTURE_SIZE_PX.
        photo: the skimage.data image it comes from, or None for a procedural material.
        packed: the same levels as flat BGRA uint32 arrays (what the renderer samples), when
            known.
        specular: the surface is shiny (in SPECULAR): the depth sensor may lose it.
    """

    name: str
    levels: list[np.ndarray]
    photo: str | None = None
    packed: list[np.ndarray] | None = None
    specular: bool = False


class MaterialLibrary:
    """The materials of one scene, addressed by integer index (what triangles store)."""

    def __init__(self, seed: int = 0, size_px: int = TEXTURE_SIZE_PX) -> None:
        self.size_px = size_px
        self.materials: list[Material] = []
        self._index: dict[str, int] = {}
        self._seed = seed

    def __len__(self) -> int:
        return len(self.materials)

    def get(self, key: str, aspect: float = 1.0) -> int:
        """Index of a material, creating it on first use.

        Args:
            key: a TEXTURES key (photo, cropped to `aspect`) or a PROCEDURAL key (tiled).
            aspect: width/height of the face the photo covers (ignored for procedural ones).

        Returns:
            Index into `materials`.
        """
        name = f"{key}@{aspect:.2f}" if key in TEXTURES else key
        idx = self._index.get(name)
        if idx is not None:
            return idx
        if key not in TEXTURES and key not in PROCEDURAL:
            raise KeyError(f"material {key!r}: not in TEXTURES or PROCEDURAL")
        seed = 0 if key in TEXTURES else self._seed  # photos do not depend on the seed
        levels, packed = _material_levels(key, round(aspect, 2), self.size_px, seed)
        photo = TEXTURES[key][0] if key in TEXTURES else None
        self.materials.append(
            Material(name, list(levels), photo, list(packed), specular=key in SPECULAR)
        )
        self._index[name] = len(self.materials) - 1
        return self._index[name]


def texture_atlas(mats: Sequence[Material], n_levels: int) -> tuple[np.ndarray, np.ndarray]:
    """Every material's mip levels packed as BGRA uint32 into one flat array.

    Level k of material m starts at level_offset[k] + m * (S >> k)^2. Returns the atlas and
    the int32 level offsets.
    """
    chunks, level_offset, pos = [], [], 0
    for k in range(n_levels):
        level_offset.append(pos)
        for mt in mats:
            if mt.packed is not None:
                chunks.append(mt.packed[k])
            else:
                lv = mt.levels[k]
                bgra = np.zeros((lv.shape[0] * lv.shape[1], 4), np.uint8)
                bgra[:, :3] = lv.reshape(-1, 3)
                chunks.append(bgra.view(np.uint32).reshape(-1))
            pos += chunks[-1].size
    atlas = np.concatenate(chunks) if chunks else np.zeros(1, np.uint32)
    return atlas, np.asarray(level_offset, np.int32)


@lru_cache(maxsize=32)
def _procedural_base(key: str, size_px: int) -> np.ndarray:
    """(S, S, 3) uint8 tileable low-texture image of a PROCEDURAL material."""
    bgr, amp, blob = PROCEDURAL[key]
    rng = np.random.default_rng([zlib.crc32(key.encode()), 7])
    n = (_tileable_noise(size_px, blob, rng) + 0.5 * _tileable_noise(size_px, blob * 6, rng)) * amp
    base = np.clip(np.asarray(bgr, np.float64)[None, None, :] + n[:, :, None], 0, 255)
    return base.astype(np.uint8)


@lru_cache(maxsize=256)
def _material_levels(
    key: str, aspect: float, size_px: int, seed: int
) -> tuple[tuple[np.ndarray, ...], tuple[np.ndarray, ...]]:
    """Mip pyramid of one material, as BGR images and as packed BGRA (cached, read-only)."""
    s = size_px
    if key in TEXTURES:
        img = _crop_to_aspect(load_photo(TEXTURES[key][0]), aspect)
        interp = cv2.INTER_AREA if min(img.shape[:2]) >= s else cv2.INTER_CUBIC
        base = cv2.resize(img, (s, s), interpolation=interp)
        if key in _PAINT:
            base = _PAINT[key](base)
    else:
        # Each seed gets its own circular shift and flip of one tileable noise field: a
        # different realisation at no extra FFT cost.
        base = _procedural_base(key, s)
        rng = np.random.default_rng([seed, zlib.crc32(key.encode())])
        dy, dx = (int(v) for v in rng.integers(0, s, size=2))
        base = np.roll(base, (dy, dx), axis=(0, 1))
        if rng.integers(2):
            base = base[:, ::-1]
        if rng.integers(2):
            base = base.transpose(1, 0, 2)
    levels = [np.ascontiguousarray(base)]
    for _ in range(1, MIP_LEVELS):
        prev = levels[-1]
        levels.append(
            cv2.resize(prev, (prev.shape[1] // 2, prev.shape[0] // 2), interpolation=cv2.INTER_AREA)
        )
    packed = []
    for lv in levels:
        lv.setflags(write=False)
        bgra = np.zeros((lv.shape[0] * lv.shape[1], 4), np.uint8)
        bgra[:, :3] = lv.reshape(-1, 3)
        flat = bgra.view(np.uint32).reshape(-1)
        flat.setflags(write=False)
        packed.append(flat)
    return tuple(levels), tuple(packed)
