"""Render a realistic dashboard screenshot: synthetic room, live Zenoh feed, headless Chromium."""

from __future__ import annotations

import argparse
import logging
import math
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from wheelchair_perception.clients.dashboard import feed as feedmod
from wheelchair_perception.clients.dashboard.config import DashboardConfig
from wheelchair_perception.clients.dashboard.server import Dashboard
from wheelchair_perception.plumbing.logs import setup_logging
from wheelchair_perception.schemas.detections import (
    DeskInfo,
    Detection,
    DetectionSet,
    DoorInfo,
    Pose2D,
)
from wheelchair_perception.schemas.frames import RgbdFrame

log = logging.getLogger(__name__)

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--disable-quic",
]
"""Flags that let Playwright drive Debian's Chromium offline (see docs / GUIDE.md)."""

CHAIR_POSE = (1.4, -0.5, math.radians(2.0))
"""Where the chair stands in scene "room" for the screenshot: door and desk ahead."""

REQUIRED_WIDTH_M = 1.00
"""Chair width 0.90 m plus 0.05 m each side (clients.controller ChairConfig defaults)."""
KNEE_HEIGHT_M = 0.68


def _face_quad(projected: np.ndarray, corners_cam: np.ndarray) -> list[tuple[float, float]]:
    """TL, TR, BR, BL pixels of the box face nearest to the camera (front or back)."""
    faces = ([0, 1, 5, 4], [3, 2, 6, 7])
    face = min(faces, key=lambda f: float(np.linalg.norm(corners_cam[f].mean(axis=0))))
    pts = projected[face]
    top = sorted(pts[np.argsort(pts[:, 1])[:2]].tolist())
    bottom = sorted(pts[np.argsort(pts[:, 1])[2:]].tolist())
    return [tuple(top[0]), tuple(top[1]), tuple(bottom[1]), tuple(bottom[0])]


def _approach(centre: np.ndarray, axis: np.ndarray, standoff_m: float) -> Pose2D:
    """A pose ``standoff_m`` in front of ``centre`` (on the chair's side), facing it."""
    n = np.array([-axis[1], axis[0]])
    if np.dot(n, -centre) < 0:
        n = -n
    p = centre + standoff_m * n
    return Pose2D(x_m=float(p[0]), y_m=float(p[1]), yaw_deg=math.degrees(math.atan2(-n[1], -n[0])))


def synthetic_stream() -> tuple[feedmod.FrameMaker, feedmod.DetectionMaker] | None:
    """Frames and detections from `drivers.synthetic` (None when it cannot be imported)."""
    try:
        from wheelchair_perception.drivers.synthetic import Renderer, build_scene
    except Exception as exc:  # Open3D missing or the driver not there yet
        log.warning("event=no_synthetic error=%r", exc)
        return None
    scene = build_scene("room", door_width_m=1.10)
    renderer = Renderer(scene)
    renders = [renderer.render(CHAIR_POSE, frame_index=i) for i in range(4)]
    rng = np.random.default_rng(7)

    def make_frame(seq: int) -> RgbdFrame:
        return renders[seq % len(renders)].frame(seq=seq, stamp_ns=time.time_ns())

    def make_detections(seq: int, frame: RgbdFrame) -> DetectionSet:
        res = renders[seq % len(renders)]
        dets: list[Detection] = []
        ids = {"door": 3, "desk": 7, "box": 12, "bed": 9, "cabinet": 5}
        for o in res.objects:
            if o.visible_fraction < 0.5 or not o.in_front or o.label not in ids:
                continue
            jitter = rng.normal(0.0, 0.004, 3)
            size = tuple(float(s + j) for s, j in zip(o.size_lwh, jitter, strict=True))
            quad = _face_quad(o.projected_corners_px, o.corners_cam)
            w, h = res.intrinsics.width - 1, res.intrinsics.height - 1
            quad = [(min(max(u, 0.0), w), min(max(v, 0.0), h)) for u, v in quad]
            base = o.center_base
            c2b = res.mount.camera_to_base()
            bottom = o.corners_cam[:4] @ c2b[:3, :3].T + c2b[:3, 3]
            axis = bottom[1, :2] - bottom[0, :2]
            axis = axis / np.linalg.norm(axis)
            extra: dict[str, Any] = {}
            if o.label == "door":
                width = float(o.affordance["opening_width_m"]) + float(jitter[0])
                extra["door"] = DoorInfo(
                    opening_width_m=width,
                    required_width_m=REQUIRED_WIDTH_M,
                    passable=width >= REQUIRED_WIDTH_M,
                    approach=_approach(base[:2], axis, 1.0),
                )
            elif o.label == "desk":
                kw = float(o.affordance["knee_width_m"])
                kh = float(o.affordance["knee_height_m"])
                extra["desk"] = DeskInfo(
                    knee_height_m=kh,
                    knee_width_m=kw,
                    required_height_m=KNEE_HEIGHT_M,
                    required_width_m=REQUIRED_WIDTH_M,
                    dockable=kw >= REQUIRED_WIDTH_M and kh >= KNEE_HEIGHT_M,
                    approach=_approach(base[:2], axis, 0.95),
                )
            dets.append(
                Detection(
                    id=ids[o.label],
                    label=o.label,
                    score=float(
                        np.clip(0.55 + 0.45 * o.visible_fraction - 0.02 * o.distance_m, 0, 1)
                    ),
                    corners_px=quad,
                    inliers=int(40 + 30 * o.visible_fraction),
                    center_m=tuple(float(v) for v in o.center_cam),  # type: ignore[arg-type]
                    size_m=size,  # type: ignore[arg-type]
                    yaw_deg=float(o.yaw_deg),
                    distance_m=float(o.distance_m),
                    corners_m=[tuple(float(v) for v in c) for c in o.corners_cam],  # type: ignore[misc]
                    base_position_m=tuple(float(v) for v in base),  # type: ignore[arg-type]
                    base_yaw_deg=feedmod.wrap_axis_deg(math.degrees(math.atan2(axis[1], axis[0]))),
                    n_points=int(o.visible_px * 0.25),
                    uncertainty_m=0.0028 * float(o.distance_m) ** 2,
                    **extra,
                )
            )
        base_set = feedmod.demo_detections(seq, frame)
        return base_set.model_copy(update={"detections": dets})

    return make_frame, make_detections


def take_screenshot(
    out: Path, *, seconds: float = 25.0, width: int = 1600, height: int = 1010
) -> dict[str, Any]:
    """Run a dashboard and a synthetic feed on loopback and save a screenshot of the page.

    Args:
        out: PNG path to write.
        seconds: how long to feed before the shot (the charts fill up meanwhile).
        width: viewport width, CSS pixels.
        height: viewport height, CSS pixels.

    Returns:
        Figures of the run (the page's update rate, the frame shown, …).
    """
    import zenoh
    from playwright.sync_api import sync_playwright
    from wheelchair_perception.plumbing.bus import zenoh_config

    stream = synthetic_stream()
    make_frame, make_dets = stream if stream else (None, feedmod.demo_detections)
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    zenoh.init_log_from_env_or("error")
    dash_session = zenoh.open(zenoh_config(listen=[endpoint]))
    feed_session = zenoh.open(zenoh_config(connect=[endpoint]))
    figures: dict[str, Any] = {"synthetic": stream is not None}
    try:
        dash = Dashboard(DashboardConfig(port=0), dash_session).start()
        feed = feedmod.Feed(
            feed_session,
            rate_hz=15.0,
            metrics_hz=4.0,
            make_frame=make_frame,
            make_detections=make_dets,
            tokens=("capture", "serve", "serve-worker-0", "serve-worker-1", "controller"),
        ).start()
        try:
            time.sleep(seconds)
            with sync_playwright() as p, tempfile.TemporaryDirectory() as profile:
                ctx = p.chromium.launch_persistent_context(
                    profile,
                    executable_path=CHROMIUM,
                    args=CHROMIUM_ARGS,
                    headless=True,
                    viewport={"width": width, "height": height},
                    device_scale_factor=1,
                    bypass_csp=True,  # Playwright evaluates its waits with eval()
                )
                try:
                    page = ctx.pages[0] if ctx.pages else ctx.new_page()
                    page.goto(dash.url)
                    page.wait_for_function(
                        "window.dashboard && dashboard.images > 10 && dashboard.history",
                        timeout=20_000,
                    )
                    page.wait_for_timeout(2500)
                    figures.update(
                        page.evaluate(
                            "({update_hz: +dashboard.updateHz.toFixed(1),"
                            " image_hz: +dashboard.imageHz.toFixed(1),"
                            " frame_seq: dashboard.frameSeq})"
                        )
                    )
                    out.parent.mkdir(parents=True, exist_ok=True)
                    page.screenshot(path=str(out), full_page=True)
                finally:
                    ctx.close()
        finally:
            feed.close()
            dash.close()
    finally:
        feed_session.close()
        dash_session.close()
    return figures


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def main(argv: list[str] | None = None) -> int:
    """``python -m bench.screenshot --out docs/dashboard.png``."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", type=Path, default=Path("docs/dashboard.png"))
    ap.add_argument("--seconds", type=float, default=25.0, help="feed time before the shot")
    ap.add_argument("--width", type=int, default=1600)
    ap.add_argument("--height", type=int, default=1010)
    ap.add_argument("--log-level", default="WARNING")
    args = ap.parse_args(argv)
    setup_logging(args.log_level)
    figures = take_screenshot(args.out, seconds=args.seconds, width=args.width, height=args.height)
    print(f"wrote {args.out}: " + " ".join(f"{k}={v}" for k, v in figures.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
