"""Write synthetic sequences as TUM RGB-D folders with ground truth, and preview montages."""

from __future__ import annotations

import json
import logging
import math
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from wheelchair_perception.schemas.frames import CameraIntrinsics, CameraMount

from .noise import ColorEffects
from .source import SyntheticSource

log = logging.getLogger(__name__)

RECORDING_START_NS = 1_767_225_600 * 1_000_000_000
"""Stamp of frame 0 in recordings (2026-01-01T00:00:00Z), fixed so recordings are reproducible."""

_TUM_HEADER = "# {kind} images\n# file: '{name}'\n# timestamp filename\n"


def _stamp_text(stamp_ns: int) -> str:
    """TUM-style seconds with 6 decimals."""
    return f"{stamp_ns // 1_000_000_000}.{(stamp_ns % 1_000_000_000) // 1000:06d}"


def _quaternion(R: np.ndarray) -> tuple[float, float, float, float]:
    """(qx, qy, qz, qw) of a rotation matrix."""
    w = math.sqrt(max(0.0, 1.0 + R[0, 0] + R[1, 1] + R[2, 2])) / 2.0
    x = math.copysign(
        math.sqrt(max(0.0, 1.0 + R[0, 0] - R[1, 1] - R[2, 2])) / 2.0, R[2, 1] - R[1, 2]
    )
    y = math.copysign(
        math.sqrt(max(0.0, 1.0 - R[0, 0] + R[1, 1] - R[2, 2])) / 2.0, R[0, 2] - R[2, 0]
    )
    z = math.copysign(
        math.sqrt(max(0.0, 1.0 - R[0, 0] - R[1, 1] + R[2, 2])) / 2.0, R[1, 0] - R[0, 1]
    )
    return x, y, z, w


def _write_frame(tmp: Path, src: SyntheticSource, seq: int) -> tuple[str, str, str, dict[str, Any]]:
    """Render frame seq and write its images under tmp: its rgb, depth and pose lines, its truth."""
    res = src.render(seq)
    stamp = _stamp_text(src.stamp_ns(seq))
    rgb_rel, depth_rel = f"rgb/{stamp}.png", f"depth/{stamp}.png"
    if not cv2.imwrite(str(tmp / rgb_rel), res.color):
        raise OSError(f"cannot write {tmp / rgb_rel}")
    if not cv2.imwrite(str(tmp / depth_rel), res.depth):
        raise OSError(f"cannot write {tmp / depth_rel}")
    T = res.world_from_camera
    q = _quaternion(T[:3, :3])
    pose_line = (
        f"{stamp} {T[0, 3]:.6f} {T[1, 3]:.6f} {T[2, 3]:.6f} "
        f"{q[0]:.6f} {q[1]:.6f} {q[2]:.6f} {q[3]:.6f}\n"
    )
    x, y, yaw = res.chair_pose
    gt_frame = {
        "seq": seq,
        "stamp": stamp,
        "stamp_ns": src.stamp_ns(seq),
        "rgb": rgb_rel,
        "depth": depth_rel,
        "chair_pose": {"x_m": x, "y_m": y, "yaw_rad": yaw},
        "world_from_camera": T.tolist(),
        "objects": [o.to_dict() for o in res.objects],
    }
    return f"{stamp} {rgb_rel}\n", f"{stamp} {depth_rel}\n", pose_line, gt_frame


def _write_tum_lists(
    tmp: Path,
    name: str,
    rgb_lines: list[str],
    depth_lines: list[str],
    pose_lines: list[str],
    depth_scale: float,
) -> None:
    """rgb.txt, depth.txt and groundtruth.txt in the TUM layout."""
    (tmp / "rgb.txt").write_text(_TUM_HEADER.format(kind="color", name=name) + "".join(rgb_lines))
    # The depth PNGs are at the intrinsics' scale, not TUM's 5000 per metre: say it, so a TUM
    # reader that assumes 5000 can be told.
    scale = f"# depth images: 16-bit PNG, {depth_scale:g} units per metre, 0 = no reading\n"
    (tmp / "depth.txt").write_text(
        _TUM_HEADER.format(kind="depth", name=name) + scale + "".join(depth_lines)
    )
    (tmp / "groundtruth.txt").write_text(
        f"# ground truth trajectory\n# file: '{name}'\n# timestamp tx ty tz qx qy qz qw\n"
        + "".join(pose_lines)
    )


_INTRINSICS_KEYS = ("fx", "fy", "cx", "cy", "width", "height", "depth_scale")


def _write_json(
    tmp: Path, intr: CameraIntrinsics, mount: CameraMount, truth: dict[str, Any]
) -> None:
    """intrinsics.json, mount.json and groundtruth.json."""
    (tmp / "intrinsics.json").write_text(
        json.dumps({k: getattr(intr, k) for k in _INTRINSICS_KEYS}, indent=1)
    )
    (tmp / "mount.json").write_text(json.dumps(mount.model_dump(), indent=1))
    (tmp / "groundtruth.json").write_text(json.dumps(truth))


def _move_into_place(tmp: Path, out: Path) -> None:
    """Rename the finished folder tmp to out, replacing an existing out."""
    if out.exists():
        trash = Path(tempfile.mkdtemp(prefix=f".{out.name}.old.", dir=out.parent))
        os.replace(out, trash / out.name)
        os.replace(tmp, out)
        shutil.rmtree(trash, ignore_errors=True)
    else:
        os.replace(tmp, out)


def _write_sequence(
    tmp: Path,
    src: SyntheticSource,
    frames: int,
    name: str,
    header: dict[str, Any],
    progress: Callable[[int], object] | None = None,
) -> None:
    """Render the frames of src and write the whole recording into the folder tmp."""
    (tmp / "rgb").mkdir()
    (tmp / "depth").mkdir()
    rgb_lines, depth_lines, pose_lines, gt_frames = [], [], [], []
    with src:
        for seq in range(frames):
            rgb_line, depth_line, pose_line, gt_frame = _write_frame(tmp, src, seq)
            rgb_lines.append(rgb_line)
            depth_lines.append(depth_line)
            pose_lines.append(pose_line)
            gt_frames.append(gt_frame)
            if progress is not None:
                progress(1)
        assert src.renderer is not None
        intr = src.renderer.intrinsics
        mount = src.renderer.mount
        meta = src.renderer.scene.metadata
    _write_tum_lists(tmp, name, rgb_lines, depth_lines, pose_lines, intr.depth_scale)
    _write_json(tmp, intr, mount, {**header, "scene_metadata": meta, "frames": gt_frames})


def write_recording(
    out_dir: str | Path,
    scene: str = "room",
    path: str = "room_tour",
    seed: int = 0,
    frames: int = 90,
    noise: bool = True,
    color: ColorEffects | None = None,
    *,
    rate_hz: float = 30.0,
    scene_params: dict[str, Any] | None = None,
    overwrite: bool = False,
    progress: Callable[[int], object] | None = None,
) -> Path:
    """Render a sequence and write it in the TUM RGB-D layout, with ground truth.

    Layout: rgb/<stamp>.png (8-bit BGR), depth/<stamp>.png (16-bit, millimetres), rgb.txt and
    depth.txt (TUM headers, `timestamp filename` lines, stamps 1/rate_hz apart from
    RECORDING_START_NS), groundtruth.txt (TUM camera poses in the world: `timestamp tx ty tz
    qx qy qz qw`), intrinsics.json ({fx, fy, cx, cy, width, height, depth_scale}), mount.json
    (CameraMount fields) and groundtruth.json (per frame: stamp, chair pose, camera pose,
    objects with every GroundTruthObject field as lists). Everything is written to a temporary
    sibling folder that is renamed into place at the end, so out_dir is never half-written.

    Args:
        out_dir: destination folder (must not exist unless overwrite).
        scene: build_scene name.
        path: camera_path name.
        seed: scene, path and noise seed.
        frames: number of frames.
        noise: apply the Kinect depth-noise model.
        color: photometric effects, or None.
        rate_hz: frame rate of the stamps, Hz.
        scene_params: extra build_scene parameters.
        overwrite: replace an existing out_dir.
        progress: called with 1 after each frame is written (e.g. ``tqdm.update``).

    Returns:
        out_dir as a Path.
    """
    out = Path(out_dir)
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} exists (pass overwrite=True to replace it)")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        src = SyntheticSource(
            scene,
            path,
            n_frames=frames,
            rate_hz=rate_hz,
            seed=seed,
            noise=noise,
            color=color,
            scene_params=scene_params,
            start_ns=RECORDING_START_NS,
        )
        header = {"scene": scene, "path": path, "seed": seed, "noise": noise, "rate_hz": rate_hz}
        name = f"synthetic_{scene}_{path}_seed{seed}"
        _write_sequence(tmp, src, frames, name, header, progress)
        _move_into_place(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    log.info(
        "event=recording_written dir=%s scene=%s path=%s frames=%d seed=%d",
        out,
        scene,
        path,
        frames,
        seed,
    )
    return out


# --------------------------------------------------------------------------------------------
# Montage
# --------------------------------------------------------------------------------------------

DEPTH_MIN_M = 0.5
DEPTH_MAX_M = 4.5
_LABEL_BGR = {
    "door": (60, 180, 255),
    "desk": (80, 220, 80),
    "bed": (255, 140, 60),
    "cabinet": (220, 80, 220),
    "box": (60, 220, 220),
    "occluder": (160, 160, 160),
}


def colorize_depth(
    depth_mm: np.ndarray, min_m: float = DEPTH_MIN_M, max_m: float = DEPTH_MAX_M
) -> np.ndarray:
    """(H, W) uint16 mm depth -> (H, W, 3) BGR with the TURBO map; no reading = black."""
    d = depth_mm.astype(np.float32) / 1000.0
    x = np.clip((d - min_m) / (max_m - min_m), 0, 1)
    out = cv2.applyColorMap((x * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    out[depth_mm == 0] = 0
    return out


def _legend(width: int, min_m: float = DEPTH_MIN_M, max_m: float = DEPTH_MAX_M) -> np.ndarray:
    """A horizontal colour bar with metre ticks."""
    h = 56
    img = np.full((h, width, 3), 255, np.uint8)
    x0, x1 = 140, width - 40
    ramp = np.linspace(0, 255, x1 - x0).astype(np.uint8)[None, :].repeat(16, 0)
    img[8:24, x0:x1] = cv2.applyColorMap(ramp, cv2.COLORMAP_TURBO)
    cv2.putText(
        img, "depth [m]", (10, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA
    )
    cv2.putText(
        img,
        "black = no reading",
        (10, 46),
        cv2.FONT_HERSHEY_SIMPLEX,
        0.4,
        (0, 0, 0),
        1,
        cv2.LINE_AA,
    )
    for v in np.arange(min_m, max_m + 1e-6, 0.5):
        x = int(x0 + (v - min_m) / (max_m - min_m) * (x1 - x0 - 1))
        cv2.line(img, (x, 24), (x, 30), (0, 0, 0), 1)
        cv2.putText(
            img, f"{v:.1f}", (x - 11, 44), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA
        )
    return img


def draw_ground_truth(image: np.ndarray, objects: list[dict[str, Any]]) -> np.ndarray:
    """Draw each object's GT 2D rectangle (corners_px), projected 3D box and label."""
    out = image.copy()
    h, w = out.shape[:2]
    edges = [
        (0, 1),
        (1, 2),
        (2, 3),
        (3, 0),
        (4, 5),
        (5, 6),
        (6, 7),
        (7, 4),
        (0, 4),
        (1, 5),
        (2, 6),
        (3, 7),
    ]
    for o in objects:
        if o["label"] == "occluder":
            continue
        col = _LABEL_BGR.get(o["label"], (255, 255, 255))
        if o.get("in_front", True):
            pc = np.asarray(o["projected_corners_px"], np.float64)
            for a, b in edges:
                pa, pb = pc[a], pc[b]
                if np.all(np.abs(np.concatenate([pa, pb])) < 1e5):
                    cv2.line(
                        out,
                        tuple(np.round(pa * 4).astype(int)),
                        tuple(np.round(pb * 4).astype(int)),
                        col,
                        1,
                        cv2.LINE_AA,
                        shift=2,
                    )
        quad = np.asarray(o["corners_px"], np.float64)
        cv2.polylines(
            out,
            [np.round(np.clip(quad, -1e4, 1e4) * 4).astype(np.int32)],
            True,
            col,
            2,
            cv2.LINE_AA,
            shift=2,
        )
        text = f"{o['label']} {o['distance_m']:.1f} m"
        (tw, th), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.5, 1)
        x = int(np.clip(quad[0, 0], 0, w - tw - 6))
        y = int(np.clip(quad[0, 1] - th - 8, 0, h - th - 8))  # label above the box when possible
        cv2.rectangle(out, (x, y), (x + tw + 6, y + th + 8), col, -1)
        cv2.putText(
            out, text, (x + 3, y + th + 3), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA
        )
    return out


def make_montage(
    recording_dir: str | Path, out_png: str | Path, n: int = 4, scale: float = 0.75
) -> Path:
    """A grid of n evenly spaced frames of a recording: colour with GT boxes | coloured depth.

    Args:
        recording_dir: a folder written by write_recording.
        out_png: output PNG path.
        n: frames to show (two colour/depth pairs per row).
        scale: resize factor of each image.

    Returns:
        out_png as a Path.
    """
    rec = Path(recording_dir)
    gt = json.loads((rec / "groundtruth.json").read_text())
    frames = gt["frames"]
    idx = np.linspace(0, len(frames) - 1, min(n, len(frames))).round().astype(int)
    tiles = []
    for i in idx:
        f = frames[int(i)]
        color = cv2.imread(str(rec / f["rgb"]), cv2.IMREAD_COLOR)
        depth = cv2.imread(str(rec / f["depth"]), cv2.IMREAD_UNCHANGED)
        if color is None or depth is None:
            raise OSError(f"{rec}: cannot read frame {f['seq']} ({f['rgb']}, {f['depth']})")
        left = draw_ground_truth(color, f["objects"])
        right = colorize_depth(depth)
        cv2.putText(
            left,
            f"frame {f['seq']}",
            (8, left.shape[0] - 10),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.6,
            (255, 255, 255),
            2,
            cv2.LINE_AA,
        )
        pair = np.hstack([left, np.full((left.shape[0], 6, 3), 255, np.uint8), right])
        if scale != 1.0:
            pair = cv2.resize(pair, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        tiles.append(pair)
    cols = 2 if len(tiles) > 1 else 1
    th = tiles[0].shape[0]
    while len(tiles) % cols:
        tiles.append(np.full_like(tiles[0], 255))
    rows = [
        np.hstack(
            [
                t if k == 0 else np.hstack([np.full((th, 10, 3), 255, np.uint8), t])
                for k, t in enumerate(tiles[r : r + cols])
            ]
        )
        for r in range(0, len(tiles), cols)
    ]
    grid = np.vstack([np.vstack([r, np.full((10, r.shape[1], 3), 255, np.uint8)]) for r in rows])
    grid = np.vstack([grid, _legend(grid.shape[1])])
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), grid)
    log.info("event=montage_written path=%s frames=%d", out, len(idx))
    return out
