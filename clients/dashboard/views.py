"""Pure helpers of the dashboard: frames to JPEG, detections to table rows and map footprints."""

from __future__ import annotations

import math
from typing import Any

import cv2
import numpy as np
from wheelchair_perception.schemas.detections import Detection
from wheelchair_perception.schemas.frames import CameraIntrinsics, CameraMount, RgbdFrame

NO_DEPTH_BGR = (38, 34, 30)
"""Colour of depth pixels without a reading."""

Health = tuple[str, str]
"""(level, reason): level is "ok", "warn" or "bad"."""


def num(value: float | None, digits: int = 3) -> float | None:
    """A JSON-safe number: rounded, None for None, NaN and infinities."""
    if value is None:
        return None
    v = float(value)
    if not math.isfinite(v):
        return None
    return round(v, digits)


def encode_color_jpeg(frame: RgbdFrame, quality: int = 80) -> bytes:
    """The colour image of a frame as JPEG bytes.

    Args:
        frame: the frame; its (H, W, 3) BGR image is encoded as is.
        quality: JPEG quality, 10..100.
    """
    ok, buf = cv2.imencode(".jpg", frame.color_array(), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError(f"cv2.imencode failed on a {frame.color_shape} colour image")
    return bytes(buf)


def colorize_depth(depth: np.ndarray, depth_scale: float, max_m: float) -> np.ndarray:
    """Colour-map a raw depth image: near is red, far is blue, no reading is dark grey.

    Args:
        depth: (H, W) uint16 depth in 1/depth_scale metres; 0 = no reading.
        depth_scale: depth units per metre.
        max_m: depth at the blue end of the map, metres; farther is clipped.

    Returns:
        (H, W, 3) uint8 BGR.
    """
    level = cv2.convertScaleAbs(depth, alpha=255.0 / (max_m * depth_scale))  # saturates
    bgr = _depth_colors(level)
    bgr[depth == 0] = NO_DEPTH_BGR
    return bgr


def _depth_colors(level: np.ndarray) -> np.ndarray:
    # Turbo reversed: near objects warm, the far wall cool.
    return cv2.applyColorMap(255 - level, cv2.COLORMAP_TURBO)


def encode_depth_jpeg(frame: RgbdFrame, max_m: float = 6.0, quality: int = 80) -> bytes:
    """The depth image of a frame, colour-mapped by `colorize_depth`, as JPEG bytes."""
    bgr = colorize_depth(frame.depth_array(), frame.intrinsics.depth_scale, max_m)
    ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError(f"cv2.imencode failed on a {frame.depth_shape} depth image")
    return bytes(buf)


def depth_legend_png(width_px: int = 256) -> bytes:
    """A (1, width_px) PNG strip of the depth colour map, from 0 m (left) to max (right)."""
    ramp = np.linspace(0.0, 255.0, width_px).round().astype(np.uint8)[None, :]
    bgr = _depth_colors(ramp)
    ok, buf = cv2.imencode(".png", bgr)
    if not ok:
        raise ValueError("cv2.imencode failed on the depth legend")
    return bytes(buf)


def health(
    alive: bool | None, metrics_age_s: float | None, *, fresh_s: float = 3.0, dead_s: float = 10.0
) -> Health:
    """The health of a component from its liveliness token and the age of its metrics.

    Args:
        alive: True while its token is declared, False once undeclared, None if never seen.
        metrics_age_s: seconds since its last metrics, None if none ever arrived.
        fresh_s: metrics younger than this are fresh.
        dead_s: metrics older than this mean the component stopped publishing.

    Returns:
        (level, reason) with level "ok" (green), "warn" (amber) or "bad" (red).
    """
    if alive is False:
        if metrics_age_s is not None and metrics_age_s <= fresh_s:
            return "bad", "liveliness lost (metrics still arriving)"
        return "bad", "liveliness lost"
    if alive is True:
        if metrics_age_s is None:
            return "ok", "alive"
        if metrics_age_s <= fresh_s:
            return "ok", "alive"
        return "warn", f"alive, metrics {metrics_age_s:.0f} s old"
    if metrics_age_s is None:
        return "warn", "unknown"
    if metrics_age_s <= fresh_s:
        return "warn", "no liveliness token"
    if metrics_age_s <= dead_s:
        return "warn", f"no token, metrics {metrics_age_s:.0f} s old"
    return "bad", f"no token, metrics stopped {metrics_age_s:.0f} s ago"


def camera_to_base(mount: CameraMount | None) -> np.ndarray | None:
    """The 4x4 camera-to-base transform of a mount, or None without one."""
    return None if mount is None else mount.camera_to_base()


def footprint(
    det: Detection, camera_to_base: np.ndarray | None
) -> tuple[list[list[float]] | None, list[float] | None, str | None]:
    """Where a detection stands on the floor, for the top-down map.

    Prefers the box corners through the camera mount (exact, no yaw convention needed), then
    the service's own base-frame pose, then the camera frame laid flat (+x forward = camera +z,
    +y left = camera -x) when the mount is unknown.

    Args:
        det: the detection.
        camera_to_base: 4x4 camera-to-base transform, or None when no mount is known.

    Returns:
        (polygon, centre, frame): the (4, 2) floor polygon and the (2,) centre, metres, in
        ``frame`` ("base" or "camera"); None for what cannot be placed.
    """
    if det.corners_m is not None and camera_to_base is not None:
        c = np.asarray(det.corners_m, dtype=np.float64)[:4]
        p = c @ camera_to_base[:3, :3].T + camera_to_base[:3, 3]
        centre = p[:, :2].mean(axis=0)
        return _pts(p[:, :2]), _xy(centre), "base"
    if det.base_position_m is not None:
        x, y = float(det.base_position_m[0]), float(det.base_position_m[1])
        if det.size_m is not None and det.base_yaw_deg is not None:
            # The service's base yaw is the heading of the length axis from +x (CCW).
            yaw = math.radians(det.base_yaw_deg)
            ax = np.array([math.cos(yaw), math.sin(yaw)]) * det.size_m[0] / 2.0
            ay = np.array([-math.sin(yaw), math.cos(yaw)]) * det.size_m[1] / 2.0
            c0 = np.array([x, y])
            poly = np.array([c0 - ax - ay, c0 + ax - ay, c0 + ax + ay, c0 - ax + ay])
            return _pts(poly), [x, y], "base"
        return None, [x, y], "base"
    if det.corners_m is not None:
        c = np.asarray(det.corners_m, dtype=np.float64)[:4]
        flat = np.stack([c[:, 2], -c[:, 0]], axis=1)
        centre = flat.mean(axis=0)
        return _pts(flat), _xy(centre), "camera"
    if det.center_m is not None:
        return None, [float(det.center_m[2]), -float(det.center_m[0])], "camera"
    return None, None, None


def _pts(a: np.ndarray) -> list[list[float]]:
    return [[round(float(u), 3), round(float(v), 3)] for u, v in a]


def affordance(det: Detection) -> dict[str, Any] | None:
    """What the chair may do with a detection: kind, verdict and the deciding measurement."""
    if det.door is not None:
        d = det.door
        cmp = "≥" if d.opening_width_m >= d.required_width_m else "<"
        state = "" if d.state == "unknown" else f"{d.state}, "
        why = f" ({d.reason})" if d.reason and d.reason not in ("too_narrow",) else ""
        return {
            "kind": "passable",
            "ok": d.passable,
            "text": f"{state}opening {d.opening_width_m:.2f} {cmp} {d.required_width_m:.2f} m{why}",
            "approach": _pose(d.approach),
        }
    if det.desk is not None:
        k = det.desk
        if k.knee_width_m < k.required_width_m:
            text = f"knee width {k.knee_width_m:.2f} < {k.required_width_m:.2f} m"
        elif k.knee_height_m < k.required_height_m:
            text = f"knee height {k.knee_height_m:.2f} < {k.required_height_m:.2f} m"
        else:
            text = f"knee {k.knee_width_m:.2f} × {k.knee_height_m:.2f} m clear"
        return {"kind": "dockable", "ok": k.dockable, "text": text, "approach": _pose(k.approach)}
    if det.bed is not None:
        b = det.bed
        return {
            "kind": "accostable",
            "ok": b.accostable,
            "text": f"{b.free_side} side, {b.free_space_m:.2f} m free",
            "approach": _pose(b.approach),
        }
    return None


def _pose(p: Any) -> list[float] | None:
    if p is None:
        return None
    return [round(p.x_m, 3), round(p.y_m, 3), round(p.yaw_deg, 1)]


def detection_row(det: Detection, camera_to_base: np.ndarray | None) -> dict[str, Any]:
    """A detection as the page's JSON: table fields, image quadrilateral and map footprint."""
    poly, centre, frame = footprint(det, camera_to_base)
    return {
        "id": det.id,
        "label": det.label,
        "source": det.source,
        "score": num(det.score, 3),
        "corners_px": [[num(u, 1), num(v, 1)] for u, v in det.corners_px],
        "size_m": None if det.size_m is None else [num(s, 3) for s in det.size_m],
        "yaw_deg": num(det.yaw_deg, 1),
        "distance_m": num(det.distance_m, 3),
        "uncertainty_m": num(det.uncertainty_m, 3),
        "center_m": None if det.center_m is None else [num(s, 3) for s in det.center_m],
        "footprint": poly,
        "position": centre,
        "frame": frame,
        "affordance": affordance(det),
        "reason": det.reason,
    }


def camera_view(intrinsics: CameraIntrinsics | None, mount: CameraMount | None) -> dict[str, Any]:
    """The camera on the map: position in the base frame and horizontal field of view."""
    hfov = None
    if intrinsics is not None:
        hfov = math.degrees(2.0 * math.atan(intrinsics.width / (2.0 * intrinsics.fx)))
    if mount is None:
        return {"x_m": 0.0, "y_m": 0.0, "hfov_deg": num(hfov, 1), "mount": None}
    return {
        "x_m": mount.x_m,
        "y_m": mount.y_m,
        "hfov_deg": num(hfov, 1),
        "mount": {"height_m": mount.height_m, "tilt_deg": mount.tilt_deg},
    }


def _xy(p: np.ndarray) -> list[float]:
    return [round(float(p[0]), 3), round(float(p[1]), 3)]
