"""Training views: each object alone, rendered around its front half-space, cropped to its box."""

from __future__ import annotations

import json
import logging
import math
import shutil
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from wheelchair_perception.schemas.frames import CameraIntrinsics, CameraMount

from .furniture import LABELS, make_object
from .materials import MaterialLibrary
from .mesh import Light, Mesh, Scene
from .noise import ColorEffects
from .render import Renderer
from .truth import GroundTruthObject

log = logging.getLogger(__name__)

DEFAULT_LIGHTS: tuple[Light, ...] = (
    Light((-3.0, 1.5, 2.6), ambient=0.45, diffuse=0.65),
    Light((-2.5, -2.0, 1.0), ambient=0.30, diffuse=0.60),
)
"""Light 0: high, front-left, bright; light 1: low, front-right, dim (object at the origin,
camera on the -x side)."""

BACKGROUND_BGR = (128, 128, 128)


def view_camera(
    center_m: np.ndarray, yaw_deg: float, pitch_deg: float, distance_m: float
) -> np.ndarray:
    """4x4 camera-to-world pose looking at `center_m` so that the object has camera yaw_deg.

    The object's front faces world -x (its length axis along world -y, i.e. along the camera's
    right axis for yaw 0); the camera orbits it at `distance_m`, looking down by pitch_deg.
    """
    # Object heading fixed at -90 deg (front toward -x); GT yaw = -camera heading.
    psi = math.radians(-yaw_deg)
    p = math.radians(pitch_deg)
    fwd = np.array([math.cos(p) * math.cos(psi), math.cos(p) * math.sin(psi), -math.sin(p)])
    right = np.array([math.sin(psi), -math.cos(psi), 0.0])
    down = np.cross(fwd, right)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2] = right, down, fwd
    m[:3, 3] = np.asarray(center_m) - fwd * distance_m
    return m


def _crop_intrinsics(corners_w: np.ndarray, T_wc: np.ndarray, size_px: int) -> CameraIntrinsics:
    """Intrinsics whose image is exactly the bounding rectangle of the projected corners.

    The rectangle's TL maps to pixel (0, 0) and its BR to (W - 1, H - 1); the long side has
    size_px pixels. fx and fy differ by less than half a pixel over the short side so that both
    ends land exactly on pixel centres.
    """
    T_cw = np.linalg.inv(T_wc)
    c = corners_w @ T_cw[:3, :3].T + T_cw[:3, 3]
    if np.any(c[:, 2] <= 0.05):
        raise ValueError("object corner behind or at the camera; increase distance_m")
    xn, yn = c[:, 0] / c[:, 2], c[:, 1] / c[:, 2]
    dx, dy = float(xn.max() - xn.min()), float(yn.max() - yn.min())
    if dx >= dy:
        w = size_px
        fx = (w - 1) / dx
        h = max(2, round(dy * fx) + 1)
        fy = (h - 1) / dy
    else:
        h = size_px
        fy = (h - 1) / dy
        w = max(2, round(dx * fy) + 1)
        fx = (w - 1) / dx
    return CameraIntrinsics(
        fx=fx, fy=fy, cx=-float(xn.min()) * fx, cy=-float(yn.min()) * fy, width=w, height=h
    )


def _view_record(
    label: str,
    name: str,
    yaw: float,
    pitch: float,
    li: int,
    intr: CameraIntrinsics,
    gt: GroundTruthObject | None,
    distance_m: float,
) -> dict[str, Any]:
    """The views.json record of one image."""
    return {
        "file": f"{label}/{name}",
        "label": label,
        "yaw_deg": float(yaw),
        "gt_yaw_deg": float(gt.yaw_deg) if gt else None,
        "pitch_deg": float(pitch),
        "light": li,
        "width": intr.width,
        "height": intr.height,
        "intrinsics": intr.model_dump(),
        "corners_px": gt.corners_px.tolist() if gt else None,
        "distance_m": float(distance_m),
    }


def _views_index(
    labels: Sequence[str], lights: Sequence[Light], records: list[dict[str, Any]]
) -> dict[str, Any]:
    """The content of views.json."""
    return {
        "layout": "caltech",
        "labels": list(labels),
        "background_bgr": list(BACKGROUND_BGR),
        "lights": [
            {
                "index": i,
                "position_m": list(lt.position_m),
                "ambient": lt.ambient,
                "diffuse": lt.diffuse,
            }
            for i, lt in enumerate(lights)
        ],
        "views": records,
    }


def write_training_views(
    out_dir: str | Path,
    labels: Sequence[str] = LABELS,
    yaw_step_deg: float = 15.0,
    yaw_range_deg: float = 75.0,
    pitches_deg: Sequence[float] = (0.0, 15.0, 30.0),
    lights: Sequence[Light] = DEFAULT_LIGHTS,
    size_px: int = 360,
    *,
    distance_m: float = 3.0,
    color: ColorEffects | None = None,
    seed: int = 0,
    overwrite: bool = True,
    progress: Callable[[int], object] | None = None,
) -> list[dict[str, Any]]:
    """Render every object alone from its front half-space, Caltech-style, with views.json.

    Each image is `out_dir/<label>/<label>_yaw+15_pitch00_l0.png`: the object alone on a
    neutral grey background, seen with ground-truth yaw in -yaw_range..+yaw_range (step
    yaw_step_deg; the orbit camera looks down at the box centre by each pitch), under each
    light, cropped exactly to the ground-truth corners_px rectangle: the image corners (0, 0),
    (W-1, 0), (W-1, H-1), (0, H-1) are the view's GT corners_px, so a homography from a view
    maps its corners onto the object's rectangle. views.json lists, per image: file, label,
    yaw_deg, pitch_deg, light, size, intrinsics and the GT corners.

    Args:
        out_dir: output folder (created; replaced when overwrite).
        labels: classes to render.
        yaw_step_deg: yaw spacing, degrees.
        yaw_range_deg: largest |yaw|, degrees.
        pitches_deg: camera elevations, degrees (looking down at the box centre).
        lights: light variants (index l in the file name).
        size_px: long side of each image, pixels.
        distance_m: camera distance to the box centre, metres (only perspective depends on it).
        color: optional photometric effects.
        seed: noise seed for `color`.
        overwrite: replace an existing out_dir.
        progress: called with 1 after each view is written (e.g. ``tqdm.update``).

    Returns:
        The views.json records.
    """
    t0 = time.perf_counter()
    out = Path(out_dir)
    if out.exists():
        if not overwrite:
            raise FileExistsError(f"{out} exists (pass overwrite=True to replace it)")
        shutil.rmtree(out)
    n_yaw = math.floor(yaw_range_deg / yaw_step_deg + 1e-9)
    yaws = [k * yaw_step_deg for k in range(-n_yaw, n_yaw + 1)]
    records: list[dict[str, Any]] = []
    for label in labels:
        (out / label).mkdir(parents=True, exist_ok=True)
        for li, light in enumerate(lights):
            lib = MaterialLibrary(seed=seed)
            obj = make_object(lib, label, 1, 0.0, 0.0, -math.pi / 2)
            scene = Scene(f"view_{label}", Mesh.empty(), [obj], lib, light, BACKGROUND_BGR)
            renderer = Renderer(scene, mount=CameraMount(), noise=None, color=color, seed=seed)
            center = np.asarray(obj.box.center_m)
            corners = obj.box.corners()
            for pitch in pitches_deg:
                for yaw in yaws:
                    T_wc = view_camera(center, yaw, pitch, distance_m)
                    intr = _crop_intrinsics(corners, T_wc, size_px)
                    res = renderer.render_camera(T_wc, intrinsics=intr, frame_index=len(records))
                    gt = res.object(label)
                    name = f"{label}_yaw{round(yaw):+03d}_pitch{round(pitch):02d}_l{li}.png"
                    cv2.imwrite(str(out / label / name), res.color)
                    if progress is not None:
                        progress(1)
                    records.append(_view_record(label, name, yaw, pitch, li, intr, gt, distance_m))
    (out / "views.json").write_text(json.dumps(_views_index(labels, lights, records), indent=1))
    log.info(
        "event=training_views_written dir=%s images=%d labels=%s seconds=%.1f",
        out,
        len(records),
        ",".join(labels),
        time.perf_counter() - t0,
    )
    return records
