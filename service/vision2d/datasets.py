"""Datasets: Caltech-style folders and the real-photo benchmark built from skimage's photos."""

from __future__ import annotations

import hashlib
import json
import logging
import warnings
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np
from wheelchair_perception.schemas.images import ImageHeaderError, ImageTooLarge, check_image_pixels

from .augment import apply_blur, apply_illumination, plane_rotation_homography
from .errors import DatasetError, ImageError
from .geometry import rect_corners

logger = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")

#: The 10 benchmark objects: skimage.data photos with many, distinct keypoints (all bundled).
#: ``rocket`` was tried and dropped: ≈ 120 SIFT keypoints at 400 px (sky and a thin tower) made it
#: the benchmark's weakest object and the BoF's attractor class (docs/RESULTS.md).
BENCHMARK_OBJECTS: tuple[str, ...] = (
    "astronaut",
    "chelsea",
    "coffee",
    "hubble_deep_field",
    "camera",
    "coins",
    "page",
    "text",
    "motorcycle",
    "logo",
)

#: Background sources: other bundled skimage photos, never one of the objects (nor ``cat``,
#: which is ``chelsea``, nor ``motorcycle_right``, which is the motorcycle scene).
BACKGROUND_SOURCES: tuple[str, ...] = (
    "brick",
    "grass",
    "gravel",
    "moon",
    "cell",
    "retina",
    "rocket",
    "immunohistochemistry",
    "colorwheel",
    "microaneurysms",
    "checkerboard",
    "shepp_logan_phantom",
    "horse",
)

#: Kinect-like camera used to render benchmark scenes (f in pixels at 640 × 480).
SCENE_FOCAL_PX = 525.0
SCENE_SIZE = (640, 480)


# ---------------------------------------------------------------------------- image files
def read_image(path: str | Path, *, max_pixels: int | None = None) -> np.ndarray:
    """Read an image file as BGR uint8, its size checked from the header before decoding.

    Args:
        path: a PNG or JPEG file.
        max_pixels: the pixel cap (default: :func:`schemas.images.max_image_pixels`, 50 MP).

    Raises:
        ImageError: the file is missing, not a decodable PNG/JPEG, or has more pixels than the
            cap (the message names the file).
    """
    p = Path(path)
    try:
        with p.open("rb") as fh:
            # The header first: a small file can claim a size whose decoding exhausts memory.
            check_image_pixels(fh, max_pixels=max_pixels)
            data = np.fromfile(fh, dtype=np.uint8)
    except ImageTooLarge as exc:
        raise ImageError(f"image {p} is too large: {exc}") from exc
    except ImageHeaderError as exc:
        raise ImageError(f"cannot decode image {p}: {exc}; replace it") from exc
    except OSError as exc:
        raise ImageError(f"cannot read image {p}: {exc.strerror or exc}") from exc
    img = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
    if img is None:
        raise ImageError(f"cannot decode image {p}: not a PNG/JPEG file or truncated; replace it")
    return np.asarray(img)


@dataclass
class Sample:
    """One labelled image of a dataset.

    Attributes:
        path: the image file.
        label: its class (the folder name).
        corners_px: (4, 2) object corners from a ``<image>.json`` side file, or None.
        image: the BGR image, when loaded.
    """

    path: Path
    label: str
    corners_px: np.ndarray | None = None
    image: np.ndarray | None = field(default=None, repr=False)

    def load(self) -> np.ndarray:
        """The image (read on first use)."""
        if self.image is None:
            self.image = read_image(self.path)
        return self.image


def _read_sidecar(path: Path) -> np.ndarray | None:
    side = path.with_suffix(".json")
    if not side.is_file():
        return None
    try:
        doc = json.loads(side.read_text(encoding="utf-8"))
        corners = np.asarray(doc["corners_px"], dtype=np.float32)
        if corners.shape != (4, 2) or not np.all(np.isfinite(corners)):
            raise ValueError(f"corners_px has shape {corners.shape}, expected 4 × [u, v]")
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise DatasetError(
            f'bad corner file {side}: {exc}; write {{"corners_px": [[u, v], ×4]}} or delete it'
        ) from exc
    return corners


def load_caltech(root: str | Path, *, load: bool = True) -> list[Sample]:
    """Scan a Caltech-style dataset ``ROOT/<label>/*.png|jpg|jpeg``.

    An image may come with a side file ``<image stem>.json`` holding ``{"corners_px": [[u, v] ×
    4]}`` (TL, TR, BR, BL): where the object is; without it the whole image is the object.

    Args:
        root: the dataset folder.
        load: read every image now (so an unreadable file fails here, naming it).

    Returns:
        Samples sorted by label then file name.

    Raises:
        DatasetError: missing folder, no class folders with images, an empty class folder.
        ImageError: an unreadable image (with ``load``).
    """
    base = Path(root)
    if not base.is_dir():
        raise DatasetError(f"dataset folder {base} does not exist or is not a folder")
    samples: list[Sample] = []
    class_dirs = sorted(p for p in base.iterdir() if p.is_dir() and not p.name.startswith("."))
    if not class_dirs:
        raise DatasetError(
            f"empty dataset {base}: expected one folder per class, {base}/<label>/*.png|jpg|jpeg"
        )
    for cdir in class_dirs:
        files = sorted(
            p
            for p in cdir.iterdir()
            if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith(".")
        )
        if not files:
            raise DatasetError(
                f"empty class {cdir.name!r}: no .png/.jpg/.jpeg images in {cdir}; add some or "
                f"remove the folder"
            )
        for f in files:
            samples.append(Sample(path=f, label=cdir.name, corners_px=_read_sidecar(f)))
    if load:
        for s in samples:
            s.load()
    logger.info(
        "event=dataset_loaded root=%s classes=%d images=%d", base, len(class_dirs), len(samples)
    )
    return samples


def dataset_sha256(paths: Iterable[str | Path], root: str | Path | None = None) -> str:
    """SHA-256 over the sorted file names (relative to ``root``) and their bytes.

    Side files ``<image>.json`` are included when present.
    """
    files: list[Path] = []
    for p in paths:
        q = Path(p)
        files.append(q)
        side = q.with_suffix(".json")
        if side.is_file():
            files.append(side)
    base = Path(root) if root is not None else None

    def name(p: Path) -> str:
        return str(p.relative_to(base)) if base is not None else p.name

    digest = hashlib.sha256()
    for p in sorted(set(files), key=name):
        digest.update(name(p).encode("utf-8") + b"\0")
        digest.update(p.read_bytes())
        digest.update(b"\0")
    return digest.hexdigest()


# ---------------------------------------------------------------------------- skimage photos
def _to_bgr(img: np.ndarray) -> np.ndarray:
    a = np.asarray(img)
    if a.dtype == np.bool_:
        a = a.astype(np.uint8) * 255
    elif a.dtype != np.uint8:
        f = a.astype(np.float64)
        f = (f - f.min()) / max(float(f.max() - f.min()), 1e-12) * 255.0
        a = f.astype(np.uint8)
    if a.ndim == 2:
        return np.asarray(cv2.cvtColor(a, cv2.COLOR_GRAY2BGR))
    if a.shape[2] == 4:
        rgb = a[:, :, :3].astype(np.float32)
        alpha = a[:, :, 3:4].astype(np.float32) / 255.0
        a = (rgb * alpha + 255.0 * (1.0 - alpha)).astype(np.uint8)
    return np.asarray(cv2.cvtColor(a[:, :, :3], cv2.COLOR_RGB2BGR))


@lru_cache(maxsize=64)
def skimage_photo(name: str) -> np.ndarray:
    """A bundled skimage.data photo as BGR uint8 (``motorcycle`` = left stereo image).

    Raises:
        DatasetError: the photo is not bundled with this scikit-image (it would need a download).
    """
    try:
        from skimage import data
    except ModuleNotFoundError as exc:  # not in the chair's install: the bench extra
        raise DatasetError(
            "skimage photos need scikit-image, which this install lacks: "
            "pip install 'wheelchair-perception[bench]'"
        ) from exc
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            img = data.stereo_motorcycle()[0] if name == "motorcycle" else getattr(data, name)()
    except (AttributeError, ModuleNotFoundError, OSError, ValueError) as exc:
        raise DatasetError(
            f"skimage photo {name!r} is not available offline ({exc}); pick a bundled one"
        ) from exc
    out = _to_bgr(img)
    out.setflags(write=False)
    return out


def benchmark_objects(max_side_px: int = 400) -> dict[str, np.ndarray]:
    """The 10 benchmark objects as 'photos' (BGR, longer side ``max_side_px``)."""
    out: dict[str, np.ndarray] = {}
    for name in BENCHMARK_OBJECTS:
        img = skimage_photo(name)
        s = max_side_px / max(img.shape[:2])
        out[name] = np.asarray(
            cv2.resize(
                img, None, fx=s, fy=s, interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR
            )
        )
    return out


def _random_patch(rng: np.random.Generator, size: tuple[int, int]) -> np.ndarray:
    """A (h, w) BGR crop of a random background photo, randomly scaled and flipped."""
    w, h = size
    src = skimage_photo(str(rng.choice(BACKGROUND_SOURCES)))
    scale = rng.uniform(0.6, 2.0) * max(w / src.shape[1], h / src.shape[0])
    img = cv2.resize(src, None, fx=scale, fy=scale, interpolation=cv2.INTER_LINEAR)
    if img.shape[0] < h or img.shape[1] < w:
        img = cv2.resize(img, (max(w, img.shape[1]), max(h, img.shape[0])))
    y = int(rng.integers(0, img.shape[0] - h + 1))
    x = int(rng.integers(0, img.shape[1] - w + 1))
    patch = img[y : y + h, x : x + w]
    if rng.random() < 0.5:
        patch = patch[:, ::-1]
    return np.ascontiguousarray(patch)


def make_background(rng: np.random.Generator, size: tuple[int, int] = SCENE_SIZE) -> np.ndarray:
    """A cluttered background: a photo crop overlaid with 3–7 rotated patches of other photos.

    Args:
        rng: random generator (deterministic output for a given state).
        size: (width, height) pixels.

    Returns:
        (height, width, 3) BGR uint8.
    """
    w, h = size
    canvas = _random_patch(rng, size).astype(np.uint8)
    for _ in range(int(rng.integers(3, 8))):
        pw = int(rng.uniform(0.15, 0.6) * w)
        ph = int(rng.uniform(0.15, 0.6) * h)
        patch = _random_patch(rng, (pw, ph))
        angle = rng.uniform(-30, 30)
        cx, cy = rng.uniform(0, w), rng.uniform(0, h)
        M = cv2.getRotationMatrix2D((pw / 2, ph / 2), angle, 1.0)
        M[:, 2] += np.array([cx - pw / 2, cy - ph / 2])
        warped = cv2.warpAffine(patch, M, (w, h), flags=cv2.INTER_LINEAR)
        mask = cv2.warpAffine(np.full((ph, pw), 255, np.uint8), M, (w, h)) > 127
        canvas[mask] = warped[mask]
    return canvas


@dataclass(frozen=True)
class Scene:
    """One rendered benchmark frame.

    Attributes:
        image: (480, 640, 3) BGR frame.
        label: object in it (None for a background-only frame).
        corners_px: (4, 2) float32 ground-truth corners TL, TR, BR, BL (None when no object).
        pitch_deg: object pitch.
        yaw_deg: object yaw.
        beta: frame illumination parameter.
        sigma_px: frame blur.
        occlusion: fraction of the object's bounding box covered by an occluder.
    """

    image: np.ndarray
    label: str | None
    corners_px: np.ndarray | None
    pitch_deg: float = 0.0
    yaw_deg: float = 0.0
    beta: float = 0.0
    sigma_px: float = 0.0
    occlusion: float = 0.0


def _occlude(frame: np.ndarray, corners: np.ndarray, occ: float, rng: np.random.Generator) -> None:
    """Cover ``occ`` of the object's bounding box with a patch of another photo, in place."""
    h, w = frame.shape[:2]
    lo, hi = corners.min(axis=0), corners.max(axis=0)
    bw, bh = hi - lo
    aspect = rng.uniform(0.5, 2.0)
    area = occ * bw * bh
    pw = int(np.clip(np.sqrt(area * aspect), 8, w))
    ph = int(np.clip(area / max(pw, 1), 8, h))
    # Enter from a random side of the object so the occluder overlaps it.
    px = int(np.clip(rng.uniform(lo[0] - pw / 2, hi[0] - pw / 2), 0, w - pw))
    py = int(np.clip(rng.uniform(lo[1] - ph / 2, hi[1] - ph / 2), 0, h - ph))
    frame[py : py + ph, px : px + pw] = _random_patch(rng, (pw, ph))


def _placement(
    ow: int,
    oh: int,
    rng: np.random.Generator,
    side_px: tuple[float, float],
    max_roll_deg: float,
    size: tuple[int, int],
) -> tuple[np.ndarray, float, float]:
    """Random scale, roll and centre of an ``ow`` × ``oh`` object: (similarity, cx, cy)."""
    w, h = size
    s = rng.uniform(*side_px) / max(oh, ow)
    roll = rng.uniform(-max_roll_deg, max_roll_deg)
    half = 0.5 * s * np.array([ow, oh])
    margin = 0.35 * half  # up to ~1/3 of the half-extent may leave the frame
    cx = rng.uniform(min(half[0] - margin[0], w / 2), max(w - half[0] + margin[0], w / 2))
    cy = rng.uniform(min(half[1] - margin[1], h / 2), max(h - half[1] + margin[1], h / 2))
    c, sn = np.cos(np.radians(roll)) * s, np.sin(np.radians(roll)) * s
    ocx, ocy = (ow - 1) / 2, (oh - 1) / 2
    S = np.array(
        [[c, -sn, cx - c * ocx + sn * ocy], [sn, c, cy - sn * ocx - c * ocy], [0.0, 0.0, 1.0]]
    )
    return S, cx, cy


def render_scene(
    obj: np.ndarray,
    label: str,
    rng: np.random.Generator,
    *,
    pitch_deg: float | None = None,
    yaw_deg: float | None = None,
    max_angle_deg: float = 45.0,
    beta: float = 0.0,
    sigma_px: float = 0.0,
    side_px: tuple[float, float] = (200.0, 340.0),
    max_roll_deg: float = 15.0,
    occlusion: tuple[float, float] = (0.0, 0.2),
    occlusion_prob: float = 0.5,
    noise: float = 2.0,
    background: np.ndarray | None = None,
    size: tuple[int, int] = SCENE_SIZE,
) -> Scene:
    """Paste a planar object into a cluttered frame by a random perspective homography.

    The object is scaled (longer side uniform in ``side_px``), rolled, centred at a random point,
    then turned by (pitch, yaw) about its centre with the exact pinhole plane homography
    (f = 525 px, Kinect-like). Optionally an occluding patch of another photo covers part of it;
    then frame-wide illumination, blur and sensor noise.

    Args:
        obj: BGR object photo.
        label: its class.
        rng: random generator.
        pitch_deg: fixed pitch, or None for uniform in ±``max_angle_deg``.
        yaw_deg: fixed yaw, or None for uniform in ±``max_angle_deg``.
        max_angle_deg: range of random angles.
        beta: illumination (see :func:`apply_illumination`).
        sigma_px: blur standard deviation.
        side_px: range of the object's longer side before rotation, pixels.
        max_roll_deg: in-plane rotation range.
        occlusion: range of the occluded fraction of the object's bounding box.
        occlusion_prob: probability that an occluder is added.
        noise: standard deviation of additive Gaussian noise, grey levels.
        background: frame to paste onto (default :func:`make_background`).
        size: (width, height) of the frame.

    Returns:
        The :class:`Scene` with ground-truth corners.
    """
    w, h = size
    frame = (make_background(rng, size) if background is None else background.copy()).astype(
        np.uint8
    )
    pitch = float(rng.uniform(-max_angle_deg, max_angle_deg)) if pitch_deg is None else pitch_deg
    yaw = float(rng.uniform(-max_angle_deg, max_angle_deg)) if yaw_deg is None else yaw_deg
    oh, ow = obj.shape[:2]
    S, cx, cy = _placement(ow, oh, rng, side_px, max_roll_deg, size)
    H = plane_rotation_homography(pitch, yaw, (cx, cy), SCENE_FOCAL_PX) @ S
    warped = cv2.warpPerspective(obj, H, (w, h), flags=cv2.INTER_LINEAR)
    alpha = cv2.warpPerspective(np.ones((oh, ow), np.float32), H, (w, h), flags=cv2.INTER_LINEAR)
    a3 = alpha[:, :, None]
    frame = (warped.astype(np.float32) * a3 + frame.astype(np.float32) * (1 - a3)).astype(np.uint8)
    corners = cv2.perspectiveTransform(rect_corners(ow, oh).reshape(-1, 1, 2).astype(np.float64), H)
    corners = corners.reshape(4, 2).astype(np.float32)
    occ = 0.0
    if rng.random() < occlusion_prob and occlusion[1] > 0:
        occ = float(rng.uniform(*occlusion))
        _occlude(frame, corners, occ, rng)
    if beta:
        frame = apply_illumination(frame, beta)
    if sigma_px > 0:
        frame = apply_blur(frame, sigma_px)
    if noise > 0:
        frame = np.clip(frame + rng.normal(0, noise, frame.shape), 0, 255).astype(np.uint8)
    return Scene(frame, label, corners, pitch, yaw, beta, sigma_px, occ)


def background_scene(
    rng: np.random.Generator, *, noise: float = 2.0, size: tuple[int, int] = SCENE_SIZE
) -> Scene:
    """A frame with none of the objects (negative set)."""
    frame = make_background(rng, size)
    if noise > 0:
        frame = np.clip(frame + rng.normal(0, noise, frame.shape), 0, 255).astype(np.uint8)
    return Scene(frame, None, None)


def benchmark_scenes(
    seed: int,
    per_class: int,
    *,
    objects: dict[str, np.ndarray] | None = None,
    labels: Sequence[str] | None = None,
    **render: object,
) -> Iterator[Scene]:
    """Deterministic stream of benchmark frames: ``per_class`` per object, classes interleaved.

    Args:
        seed: random seed (same seed, same frames).
        per_class: frames per object.
        objects: object photos (default :func:`benchmark_objects`).
        labels: subset of objects.
        **render: forwarded to :func:`render_scene` (fixed angles, β, σ, …); photometric
            defaults for the recognition set are a mild random β in ±0.3 and σ in [0, 1] px.

    Yields:
        Scenes.
    """
    objs = objects if objects is not None else benchmark_objects()
    names = list(labels) if labels is not None else list(objs)
    rng = np.random.default_rng(seed)
    for _ in range(per_class):
        for name in names:
            kw = dict(render)
            if "beta" not in kw:
                kw["beta"] = float(rng.uniform(-0.3, 0.3))
            if "sigma_px" not in kw:
                kw["sigma_px"] = float(rng.uniform(0.0, 1.0))
            yield render_scene(objs[name], name, rng, **kw)  # type: ignore[arg-type]


def negative_scenes(seed: int, n: int) -> Iterator[Scene]:
    """``n`` deterministic background-only frames."""
    rng = np.random.default_rng(seed)
    for _ in range(n):
        yield background_scene(rng)


def write_scenes(scenes: Iterable[Scene], out_dir: str | Path, *, prefix: str = "img") -> int:
    """Write scenes as a Caltech-style folder ``OUT/<label>/<prefix>_NNNN.png`` + corner files.

    Background-only scenes are skipped. Returns the number of images written.
    """
    out = Path(out_dir)
    count: dict[str, int] = {}
    for sc in scenes:
        if sc.label is None or sc.corners_px is None:
            continue
        d = out / sc.label
        d.mkdir(parents=True, exist_ok=True)
        i = count.get(sc.label, 0)
        count[sc.label] = i + 1
        stem = d / f"{prefix}_{i:04d}"
        cv2.imwrite(str(stem.with_suffix(".png")), sc.image)
        stem.with_suffix(".json").write_text(
            json.dumps({"corners_px": sc.corners_px.round(2).tolist()}), encoding="utf-8"
        )
    return sum(count.values())


def write_object_photos(out_dir: str | Path, *, max_side_px: int = 400) -> int:
    """Write each benchmark object's clean photo as ``OUT/<label>/photo.png`` (whole image)."""
    out = Path(out_dir)
    objs = benchmark_objects(max_side_px)
    for name, img in objs.items():
        (out / name).mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(out / name / "photo.png"), img)
    return len(objs)
