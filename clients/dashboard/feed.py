"""A synthetic perception stream on Zenoh (frames, detections, metrics, controller) for demos.

Published as the real processes publish: detections, metrics and the controller's status on
advanced publishers (`plumbing.bus.declare_advanced_publisher`), frames and velocity commands
plain.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

import cv2
import numpy as np
from wheelchair_perception.plumbing.bus import declare_advanced_publisher
from wheelchair_perception.schemas import DeskInfo, DoorInfo, Pose2D, keys
from wheelchair_perception.schemas.control import ControllerStatus, ControlMode, VelocityCommand
from wheelchair_perception.schemas.detections import Detection, DetectionSet, Metrics, StageStats
from wheelchair_perception.schemas.frames import CameraIntrinsics, CameraMount, RgbdFrame
from wheelchair_perception.schemas.wire import encode

log = logging.getLogger(__name__)

FrameMaker = Callable[[int], RgbdFrame]
"""seq -> the frame to publish."""
DetectionMaker = Callable[[int, RgbdFrame], DetectionSet]
"""(seq, frame) -> the detection set to publish for it."""

MOUNT = CameraMount()
INTRINSICS = CameraIntrinsics.kinect_v1()

# Typical per-stage costs of the thesis pipeline on two cores (docs/PERFORMANCE.md), ms.
STAGES_MS = {
    "2d.features": 21.0,
    "2d.match": 14.0,
    "2d.homography": 3.0,
    "3d.prepare": 9.0,
    "3d.extract": 18.0,
    "3d.box": 6.0,
}


def wrap_axis_deg(angle_deg: float) -> float:
    """The heading of an undirected axis wrapped to (-90, 90] degrees."""
    return float(90.0 - ((90.0 - angle_deg) % 180.0))


def box_detection(
    label: str,
    track_id: int,
    center_base_xy: tuple[float, float],
    size_lwh: tuple[float, float, float],
    base_yaw_deg: float,
    *,
    mount: CameraMount = MOUNT,
    intrinsics: CameraIntrinsics = INTRINSICS,
    score: float = 0.9,
    **extra: Any,
) -> Detection:
    """A Detection of a box standing on the floor, consistent in base, camera and pixels.

    Args:
        label: class name.
        track_id: track id.
        center_base_xy: box centre on the floor, base frame (x forward, y left), metres.
        size_lwh: length, width, height, metres.
        base_yaw_deg: heading of the length axis from base +x, degrees, CCW.
        mount: camera mount.
        intrinsics: camera intrinsics.
        score: confidence.
        **extra: more Detection fields (door=…, desk=…).
    """
    length, width, height = size_lwh
    yaw = math.radians(base_yaw_deg)
    ax = np.array([math.cos(yaw), math.sin(yaw), 0.0]) * length / 2
    ay = np.array([-math.sin(yaw), math.cos(yaw), 0.0]) * width / 2
    c = np.array([center_base_xy[0], center_base_xy[1], 0.0])
    bottom = [c - ax - ay, c + ax - ay, c + ax + ay, c - ax + ay]
    top = [p + np.array([0.0, 0.0, height]) for p in bottom]
    base = np.array([*bottom, *top])
    b2c = np.linalg.inv(mount.camera_to_base())
    cam = base @ b2c[:3, :3].T + b2c[:3, 3]
    uv = cam[:, :2] / cam[:, 2:3] * [intrinsics.fx, intrinsics.fy] + [intrinsics.cx, intrinsics.cy]
    u0, v0 = uv.min(axis=0)
    u1, v1 = uv.max(axis=0)
    centre_cam = cam.mean(axis=0)
    right = b2c[:3, :3] @ ax  # length axis in the camera frame
    return Detection(
        id=track_id,
        label=label,
        score=score,
        corners_px=[(u0, v0), (u1, v0), (u1, v1), (u0, v1)],
        inliers=42,
        center_m=tuple(float(v) for v in centre_cam),  # type: ignore[arg-type]
        size_m=(length, width, height),
        yaw_deg=wrap_axis_deg(math.degrees(math.atan2(right[2], right[0]))),
        distance_m=float(np.linalg.norm(cam, axis=1).min()),
        corners_m=[tuple(float(v) for v in p) for p in cam],  # type: ignore[misc]
        base_position_m=(float(c[0]), float(c[1]), height / 2),
        base_yaw_deg=base_yaw_deg,
        n_points=5200,
        uncertainty_m=0.0028 * float(np.linalg.norm(centre_cam)) ** 2,
        **extra,
    )


def demo_detections(seq: int, frame: RgbdFrame) -> DetectionSet:
    """A door (passable) and a desk (too narrow to dock) ahead of the chair, drifting slowly."""
    drift = 0.05 * math.sin(seq / 30.0)
    door = box_detection(
        "door",
        3,
        (4.2 + drift, 0.9),
        (1.22, 0.14, 2.05),
        87.0,
        score=0.93,
        door=DoorInfo(
            opening_width_m=1.10,
            required_width_m=1.00,
            passable=True,
            approach=Pose2D(x_m=3.2 + drift, y_m=0.9, yaw_deg=0.0),
        ),
    )
    desk = box_detection(
        "desk",
        7,
        (3.6 + drift, -1.4),
        (1.20, 0.60, 0.74),
        -86.0,
        score=0.88,
        desk=DeskInfo(
            knee_height_m=0.71,
            knee_width_m=0.75,
            required_height_m=0.68,
            required_width_m=1.00,
            dockable=False,
            approach=Pose2D(x_m=2.7 + drift, y_m=-1.4, yaw_deg=0.0),
        ),
    )
    now = time.time_ns()
    stages = {
        k: v * (1 + 0.1 * math.sin(seq / 7.0 + i)) for i, (k, v) in enumerate(STAGES_MS.items())
    }
    stages["total"] = sum(stages.values())
    return DetectionSet(
        robot=frame.robot,
        seq=frame.seq,
        stamp_ns=frame.stamp_ns,
        published_ns=max(now, frame.stamp_ns + int(stages["total"] * 1e6)),
        detections=[door, desk],
        timings_ms={k: round(v, 3) for k, v in stages.items()},
    )


def numpy_frame(seq: int, *, robot: str = keys.DEFAULT_ROBOT) -> RgbdFrame:
    """A 640x480 frame drawn with numpy/OpenCV: a floor, a wall, and a bright box moving."""
    h, w = INTRINSICS.height, INTRINSICS.width
    color = np.empty((h, w, 3), np.uint8)
    rows = np.linspace(0, 1, h, dtype=np.float32)[:, None]
    color[..., 0] = (90 + 60 * rows).astype(np.uint8)
    color[..., 1] = (80 + 50 * rows).astype(np.uint8)
    color[..., 2] = (70 + 40 * rows).astype(np.uint8)
    color[300:] = (60, 90, 120)
    x = 60 + (seq * 7) % (w - 220)
    cv2.rectangle(color, (x, 120), (x + 150, 330), (40, 170, 240), -1)
    cv2.putText(color, f"#{seq}", (12, 28), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (255, 255, 255), 2)
    depth = np.full((h, w), 4000, np.uint16)
    depth[300:] = np.linspace(3500, 1200, h - 300, dtype=np.float32)[:, None].astype(np.uint16)
    depth[120:330, x : x + 150] = 2500
    depth[:8] = 0
    return RgbdFrame.from_arrays(
        color, depth, INTRINSICS, seq=seq, stamp_ns=time.time_ns(), robot=robot, mount=MOUNT
    )


class Feed:
    """Publishes a synthetic stream at a steady rate from a background thread.

    Args:
        session: an open Zenoh session (the caller closes it, after `close`).
        robot: robot id.
        rate_hz: frames, detection sets and controller messages per second.
        metrics_hz: metrics messages per second per component.
        make_frame: seq -> RgbdFrame (default `numpy_frame`).
        make_detections: (seq, frame) -> DetectionSet (default `demo_detections`).
        components: components whose Metrics are published.
        tokens: liveliness tokens declared at start.
    """

    def __init__(
        self,
        session: Any,
        *,
        robot: str = keys.DEFAULT_ROBOT,
        rate_hz: float = 15.0,
        metrics_hz: float = 1.0,
        make_frame: FrameMaker | None = None,
        make_detections: DetectionMaker | None = demo_detections,
        components: Sequence[str] = ("capture", "perception", "controller"),
        tokens: Sequence[str] = ("capture", "serve", "controller"),
    ) -> None:
        self.session = session
        self.robot = robot
        self.rate_hz = rate_hz
        self.metrics_hz = metrics_hz
        self.make_frame = make_frame or (lambda seq: numpy_frame(seq, robot=robot))
        self.make_detections = make_detections
        self.components = list(components)
        self._token_names = list(tokens)
        self.tokens: dict[str, Any] = {}
        self.seq = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._pubs: dict[str, Any] = {}
        self._t0 = time.monotonic()

    def start(self) -> Feed:
        """Declare the publishers and tokens and start publishing."""
        r = self.robot
        # As the real processes publish them: frames and velocity commands plain, the
        # state-like keys advanced (cached: a dashboard opened late shows them at once).
        for name, key in (("frame", keys.camera_rgbd(r)), ("vel", keys.cmd_vel(r))):
            self._pubs[name] = self.session.declare_publisher(key)
        advanced = {"dets": keys.detections(r), "status": keys.controller_status(r)}
        advanced.update({f"metrics:{c}": keys.metrics(r, c) for c in self.components})
        for name, key in advanced.items():
            self._pubs[name] = declare_advanced_publisher(self.session, key)
        for t in self._token_names:
            self.declare_token(t)
        self._thread = threading.Thread(target=self._run, name="dashboard-feed", daemon=True)
        self._thread.start()
        return self

    def declare_token(self, name: str) -> None:
        """Declare the liveliness token of component ``name``."""
        self.tokens[name] = self.session.liveliness().declare_token(keys.alive(self.robot, name))

    def undeclare_token(self, name: str) -> None:
        """Undeclare the liveliness token of component ``name`` (it 'dies')."""
        self.tokens.pop(name).undeclare()

    def put_raw(self, key: str, payload: bytes) -> None:
        """Publish arbitrary bytes on a key (e.g. a malformed message)."""
        self.session.put(key, payload)

    def _run(self) -> None:
        period = 1.0 / self.rate_hz
        metrics_period = 1.0 / self.metrics_hz
        next_t = next_metrics = time.monotonic()
        while not self._stop.is_set():
            try:
                self._tick()
                now = time.monotonic()
                if now >= next_metrics:
                    self._publish_metrics(now)
                    next_metrics += metrics_period
            except Exception:  # a demo feed keeps going; the log says why
                log.exception("event=feed_error seq=%d", self.seq)
            next_t += period
            self._stop.wait(max(0.0, next_t - time.monotonic()))

    def _tick(self) -> None:
        self.seq += 1
        seq = self.seq
        frame = self.make_frame(seq)
        self._pubs["frame"].put(encode(frame))
        if self.make_detections is not None:
            self._pubs["dets"].put(encode(self.make_detections(seq, frame)))
        now_ns = time.time_ns()
        wobble = math.sin(seq / 20.0)
        self._pubs["status"].put(
            encode(
                ControllerStatus(
                    robot=self.robot,
                    stamp_ns=now_ns,
                    mode=ControlMode.DOOR,
                    target_id=3,
                    target_label="door",
                    message="Door ahead is wide enough — guiding you through it.",
                    safety=0.92,
                    comfort=0.81 + 0.03 * wobble,
                    obedience=0.74,
                    user_weight=0.62,
                )
            )
        )
        self._pubs["vel"].put(
            encode(
                VelocityCommand(
                    robot=self.robot,
                    stamp_ns=now_ns,
                    v_mps=0.42 + 0.03 * wobble,
                    omega_radps=0.06 * wobble,
                    mode=ControlMode.DOOR,
                    user_weight=0.62,
                )
            )
        )

    def _publish_metrics(self, now: float) -> None:
        up = now - self._t0
        for i, c in enumerate(self.components):
            w = math.sin(up / 4.0 + i)
            fps = self.rate_hz * (0.97 + 0.03 * w)
            stages: dict[str, StageStats] = {}
            latency = None
            if c == "perception":
                for k, (name, ms) in enumerate(STAGES_MS.items()):
                    p50 = ms * (1 + 0.12 * math.sin(up / 3.0 + k))
                    stages[name] = StageStats(p50_ms=p50, p95_ms=p50 * 1.4, count=int(fps))
                total = sum(s.p50_ms for s in stages.values())
                stages["total"] = StageStats(p50_ms=total, p95_ms=total * 1.3, count=int(fps))
                latency = StageStats(p50_ms=total + 9, p95_ms=total * 1.35 + 12, count=int(fps))
            self._pubs[f"metrics:{c}"].put(
                encode(
                    Metrics(
                        robot=self.robot,
                        component=c,
                        stamp_ns=time.time_ns(),
                        uptime_s=up,
                        fps_in=fps * (1.0 if c != "perception" else 1.03),
                        fps_out=fps if c != "controller" else 20.0,
                        frames_in=self.seq,
                        frames_out=self.seq,
                        dropped=self.seq // 40,
                        queue_depth=0,
                        latency_ms=latency,
                        stages=stages,
                        rss_mb={"perception": 412.0, "capture": 236.0}.get(c, 88.0) + 2 * w,
                        cpu_percent={"perception": 118.0, "capture": 34.0}.get(c, 6.0) + 5 * w,
                    )
                )
            )

    def close(self) -> None:
        """Stop publishing and undeclare everything (the session stays open)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        for name in list(self.tokens):
            self.undeclare_token(name)
        for p in self._pubs.values():
            p.undeclare()
        self._pubs.clear()

    def __enter__(self) -> Feed:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()
