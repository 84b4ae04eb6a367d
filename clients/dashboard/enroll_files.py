"""Files of an enrolment from the page: the recorded pass, thumbnails, the model put in place."""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import re
import shutil
import tempfile
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from wheelchair_perception.schemas.frames import RgbdFrame

log = logging.getLogger(__name__)

MANIFEST = "manifest.json"
"""The file that makes a folder a model (service/vision2d/store.py writes it last)."""

MODEL_FILES = frozenset({MANIFEST, "bof.npz", "detector.npz"})
"""Everything a model folder holds; a folder with more is not replaced (its files would go)."""

THUMB_PX = 160
"""Longest side of a thumbnail, pixels."""


class ModelFolderError(Exception):
    """The model folder cannot take the new model (the message says why)."""


def is_model(path: Path) -> bool:
    """True when ``path`` is a folder holding a model's manifest."""
    return (path / MANIFEST).is_file()


def folder_stamp(path: Path) -> tuple[int, int, int] | None:
    """(inode, size, mtime ns) of a model folder's manifest, None without one.

    The service's folder watch compares the same stamp: a different one is another model.
    """
    try:
        st = (path / MANIFEST).stat()
    except OSError:
        return None
    return st.st_ino, st.st_size, st.st_mtime_ns


def model_id(path: Path) -> str | None:
    """``<folder>@<first 12 hex of the manifest's SHA-256>`` (the service's model id), or None."""
    try:
        digest = hashlib.sha256((path / MANIFEST).read_bytes()).hexdigest()
    except OSError:
        return None
    return f"{path.name}@{digest[:12]}"


def manifest_classes(path: Path) -> list[str]:
    """The classes a model's manifest lists ([] when it cannot be read)."""
    try:
        doc = json.loads((path / MANIFEST).read_text())
    except (OSError, ValueError):
        return []
    classes = doc.get("classes") if isinstance(doc, dict) else None
    return [str(c) for c in classes] if isinstance(classes, list) else []


def check_destination(dest: Path) -> None:
    """Refuse a model folder that holds anything but a model.

    Raises:
        ModelFolderError: ``dest`` is a file, or a folder with other files than a model's.
    """
    if not (dest.exists() or dest.is_symlink()):
        return
    if not dest.is_dir():
        raise ModelFolderError(f"{dest} exists and is not a folder: refusing to replace it")
    entries = sorted(p.name for p in dest.iterdir())
    if entries and not is_model(dest):
        raise ModelFolderError(f"{dest} is not a model (no {MANIFEST}): refusing to replace it")
    extra = [e for e in entries if e not in MODEL_FILES]
    if extra:
        raise ModelFolderError(
            f"{dest} also holds {', '.join(extra[:3])}, which replacing it would delete: "
            "refusing to replace it"
        )


def work_dir(dest: Path, job: int) -> Path:
    """A fresh folder beside the model folder (same file system: the final step is a rename)."""
    return Path(
        tempfile.mkdtemp(prefix=f".{dest.name}.enroll-{os.getpid()}-{job}-", dir=dest.parent)
    )


def remove_stale_work(dest: Path) -> list[Path]:
    """Remove the work folders that dashboards which are gone left beside ``dest``.

    A dashboard killed during an enrolment cannot remove its recording (up to a few hundred
    MB); the folder names its process id (`work_dir`), so a later start removes those whose
    process no longer runs.

    Returns:
        The folders removed.
    """
    removed = []
    pattern = re.compile(rf"\.{re.escape(dest.name)}\.enroll-(\d+)-\d+-")
    with contextlib.suppress(OSError):
        for path in dest.parent.iterdir():
            m = pattern.match(path.name)
            if m is None or not path.is_dir() or _running(int(m.group(1))):
                continue
            shutil.rmtree(path, ignore_errors=True)
            removed.append(path)
            log.info("event=enroll_stale_removed dir=%s", path)
    return removed


def _running(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # another user's process: not ours to judge
    return True


def swap_in(staged: Path, dest: Path, work: Path) -> None:
    """Put the complete model ``staged`` in place of ``dest``: the old one aside, then removed.

    The same two renames as the enroll command's ``save_model``: a reader (the service's
    folder watch) sees the old model or the new one, never half of one; a failure puts the
    old one back.

    Raises:
        ModelFolderError: ``dest`` is not a model folder, or a rename failed.
    """
    check_destination(dest)
    old: Path | None = None
    try:
        if dest.exists() or dest.is_symlink():
            old = work / "previous-model"
            os.replace(dest, old)
        try:
            os.replace(staged, dest)
        except BaseException:
            if old is not None:
                os.replace(old, dest)  # the old model back
            raise
    except OSError as exc:
        raise ModelFolderError(f"cannot put the model into {dest}: {exc.strerror or exc}") from exc
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def thumbnail(color_png: Path, view: dict[str, Any], quality: int = 85) -> bytes | None:
    """A kept view as a small JPEG: its crop of the recorded frame, the view's corners drawn.

    Args:
        color_png: the recorded colour image of the view's frame.
        view: one entry of the enroll summary's ``kept`` (``box_px``, ``corners_px``).
        quality: JPEG quality.

    Returns:
        The JPEG bytes, or None when the image or the box cannot be used.
    """
    img = cv2.imread(str(color_png), cv2.IMREAD_COLOR)
    box = view.get("box_px")
    if img is None or not isinstance(box, list) or len(box) != 4:
        return None
    h, w = img.shape[:2]
    u0, v0 = max(0, int(box[0])), max(0, int(box[1]))
    u1, v1 = min(w, int(box[2])), min(h, int(box[3]))
    if u1 - u0 < 2 or v1 - v0 < 2:
        return None
    crop = img[v0:v1, u0:u1].copy()
    corners = view.get("corners_px")
    if isinstance(corners, list) and len(corners) == 4:
        quad = (np.asarray(corners, np.float64) - [u0, v0]).round().astype(np.int32)
        cv2.polylines(crop, [quad], True, (36, 165, 245), 2)
    scale = THUMB_PX / max(crop.shape[:2])
    if scale < 1:
        size = (max(1, round(crop.shape[1] * scale)), max(1, round(crop.shape[0] * scale)))
        crop = cv2.resize(crop, size, interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".jpg", crop, [cv2.IMWRITE_JPEG_QUALITY, quality])
    return bytes(buf) if ok else None


def frame_size(frame: RgbdFrame | None) -> tuple[int, int] | None:
    """(width, height) of a frame's images, pixels, or None."""
    if frame is None:
        return None
    return frame.intrinsics.width, frame.intrinsics.height
