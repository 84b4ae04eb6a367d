"""Kinect / Xtion / Astra through OpenNI2, and .oni playback, in an isolated child process."""

from __future__ import annotations

import contextlib
import json
import logging
import math
import multiprocessing as mp
import queue
import time
from pathlib import Path
from typing import Any

import numpy as np

from drivers.base import RgbdSource
from drivers.errors import DeviceNotFound, DriverError, EndOfStream
from schemas.frames import CameraIntrinsics, CameraMount, RgbdFrame

log = logging.getLogger(__name__)

OPENNI2_LIB_DIRS = ("/usr/lib/x86_64-linux-gnu", "/usr/lib/aarch64-linux-gnu", "/usr/lib")
# Kinect v1 / Xtion field of view when the device does not report one.
DEFAULT_HFOV_RAD = math.radians(62.7)
READ_TIMEOUT_MS = 2000


def find_openni2_lib() -> str:
    """The directory holding ``libOpenNI2.so`` (Debian's libopenni2-dev provides it)."""
    for d in OPENNI2_LIB_DIRS:
        if (Path(d) / "libOpenNI2.so").exists():
            return d
    raise DeviceNotFound(
        "libOpenNI2.so not found: install Debian's libopenni2-0 and libopenni2-dev"
    )


def intrinsics_from_fov(
    width: int, height: int, hfov_rad: float, vfov_rad: float | None, depth_scale: float = 1000.0
) -> CameraIntrinsics:
    """Pinhole intrinsics from the field of view the device reports."""
    fx = width / (2.0 * math.tan(hfov_rad / 2.0))
    fy = height / (2.0 * math.tan(vfov_rad / 2.0)) if vfov_rad else fx
    return CameraIntrinsics(
        fx=fx,
        fy=fy,
        cx=(width - 1) / 2.0,
        cy=(height - 1) / 2.0,
        width=width,
        height=height,
        depth_scale=depth_scale,
    )


def _put_latest(q: Any, item: Any) -> None:
    # Latest-frame-wins between the child and the parent: never block the device loop.
    try:
        q.put_nowait(item)
    except queue.Full:
        with contextlib.suppress(queue.Empty):
            q.get_nowait()
        with contextlib.suppress(queue.Full):
            q.put_nowait(item)


def _device_loop(
    uri: str | None,
    oni_file: str | None,
    width: int,
    height: int,
    fps: int,
    calibration: dict[str, Any] | None,
    out: Any,
    stop: Any,
) -> None:
    """Child process: open the device, stream registered, synchronized pairs into ``out``."""
    try:
        from openni import openni2
    except ImportError as exc:
        out.put(("error", f"the PyPI 'openni' bindings are missing: {exc}"))
        return
    try:
        openni2.initialize(find_openni2_lib())
        if oni_file:
            dev = openni2.Device.open_file(oni_file.encode())
        elif uri:
            dev = openni2.Device(uri.encode())
        else:
            dev = openni2.Device.open_any()
    except Exception as exc:
        out.put(("notfound", f"OpenNI2 could not open {oni_file or uri or 'any device'}: {exc}"))
        return
    try:
        if not (dev.has_sensor(openni2.SENSOR_DEPTH) and dev.has_sensor(openni2.SENSOR_COLOR)):
            out.put(("error", "the device needs both a depth and a color sensor"))
            return
        depth = dev.create_depth_stream()
        color = dev.create_color_stream()
        if not oni_file:
            for stream, fmt in (
                (depth, openni2.PIXEL_FORMAT_DEPTH_1_MM),
                (color, openni2.PIXEL_FORMAT_RGB888),
            ):
                try:
                    stream.set_video_mode(
                        openni2.VideoMode(
                            pixelFormat=fmt, resolutionX=width, resolutionY=height, fps=fps
                        )
                    )
                except Exception as exc:  # keep the device's own mode
                    out.put(("warning", f"video mode {width}x{height}@{fps} refused: {exc}"))
            try:
                if dev.is_image_registration_mode_supported(
                    openni2.IMAGE_REGISTRATION_DEPTH_TO_COLOR
                ):
                    dev.set_image_registration_mode(openni2.IMAGE_REGISTRATION_DEPTH_TO_COLOR)
                else:
                    out.put(("warning", "depth-to-color registration not supported"))
            except Exception as exc:
                out.put(("warning", f"registration: {exc}"))
            try:
                dev.set_depth_color_sync_enabled(True)
            except Exception as exc:
                out.put(("warning", f"hardware sync unavailable ({exc}); pairing by stamp"))
        depth.start()
        color.start()
        dm, cm = depth.get_video_mode(), color.get_video_mode()
        w, h = dm.resolutionX, dm.resolutionY
        if (cm.resolutionX, cm.resolutionY) != (w, h):
            out.put(("error", f"color {cm.resolutionX}x{cm.resolutionY} != depth {w}x{h}"))
            return
        if calibration:
            intr = CameraIntrinsics(**calibration)
        else:
            try:
                hfov, vfov = color.get_horizontal_fov(), color.get_vertical_fov()
            except Exception:
                hfov, vfov = DEFAULT_HFOV_RAD, None
            intr = intrinsics_from_fov(w, h, hfov, vfov)
        out.put(("intrinsics", intr.model_dump()))
        last_color: tuple[int, np.ndarray] | None = None
        delivered = 0
        # Without hardware sync, a color frame pairs with the depth frame within one period.
        max_skew_us = 1e6 / max(dm.fps or 30, 1) + 1000
        while not stop.is_set():
            ready = openni2.wait_for_any_stream([depth, color], READ_TIMEOUT_MS / 1000.0)
            if ready is None:
                if oni_file and not delivered:
                    out.put(("error", f"{oni_file}: OpenNI2's file player delivered no frame "
                             f"in {READ_TIMEOUT_MS} ms"))
                    return
                out.put(("timeout", f"no frame in {READ_TIMEOUT_MS} ms"))
                if oni_file:
                    return
                continue
            if ready is color:
                f = color.read_frame()
                rgb = np.frombuffer(f.get_buffer_as_uint8(), np.uint8).reshape(h, w, 3)
                last_color = (f.timestamp, rgb[:, :, ::-1].copy())
                continue
            f = depth.read_frame()
            if last_color is None or abs(f.timestamp - last_color[0]) > max_skew_us:
                continue
            d = np.frombuffer(f.get_buffer_as_uint16(), np.uint16).reshape(h, w).copy()
            _put_latest(out, ("frame", time.time_ns(), last_color[1].tobytes(), d.tobytes()))
            delivered += 1
            last_color = None
    except Exception as exc:
        out.put(("error", f"OpenNI2 stream failed: {exc}"))
    finally:
        out.put(("closed", ""))
        # The Dummy driver has been seen to crash on stream stop and unload: don't tidy up,
        # leave it to the process exit; the parent only needs the frames.


class OpenNI2Source(RgbdSource):
    """Frames from an OpenNI2 device (or an ``.oni`` file) running in a child process.

    The device lives in its own process: a crash in the vendor driver cannot take the
    capture's publisher down, and a hung read is detected by a timeout.

    Args:
        uri: device URI (``None`` = the first device; ``"Dummy"`` = OpenNI2's test device).
        oni_file: play a recording through the same path instead of a device.
        calibration: a JSON file with ``fx, fy, cx, cy, width, height, depth_scale``; otherwise
            the device's field of view gives the intrinsics.
        mount: camera-to-base transform to put in every frame.
    """

    def __init__(
        self,
        uri: str | None = None,
        *,
        oni_file: Path | str | None = None,
        width: int = 640,
        height: int = 480,
        fps: int = 30,
        calibration: Path | str | None = None,
        mount: CameraMount | None = None,
        robot: str = "jiaolong",
        read_timeout_s: float = 3.0,
    ) -> None:
        self.uri = uri
        self.oni_file = str(oni_file) if oni_file else None
        self.width, self.height, self.fps = width, height, fps
        self.calibration = Path(calibration) if calibration else None
        self.mount = mount
        self.robot = robot
        self.read_timeout_s = read_timeout_s
        self.intrinsics: CameraIntrinsics | None = None
        self._proc: Any = None
        self._queue: Any = None
        self._stop: Any = None
        self._seq = 0

    @property
    def rate_hz(self) -> float | None:
        return float(self.fps)

    def connect(self) -> None:
        calib = None
        if self.calibration is not None:
            try:
                calib = json.loads(self.calibration.read_text())
                CameraIntrinsics(**calib)
            except Exception as exc:
                raise DriverError(f"{self.calibration}: bad calibration file ({exc})") from None
        find_openni2_lib()
        ctx = mp.get_context("spawn")
        self._queue = ctx.Queue(maxsize=4)
        self._stop = ctx.Event()
        self._proc = ctx.Process(
            target=_device_loop,
            name="openni2-device",
            daemon=True,
            args=(
                self.uri,
                self.oni_file,
                self.width,
                self.height,
                self.fps,
                calib,
                self._queue,
                self._stop,
            ),
        )
        self._proc.start()
        while self.intrinsics is None:
            kind, payload = self._next(timeout_s=max(self.read_timeout_s, 10.0))
            if kind == "intrinsics":
                self.intrinsics = CameraIntrinsics(**payload)
        log.info(
            "event=openni2_open uri=%s file=%s size=%dx%d",
            self.uri,
            self.oni_file,
            self.intrinsics.width,
            self.intrinsics.height,
        )

    def _next(self, timeout_s: float) -> tuple[str, Any]:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                kind, *rest = self._queue.get(timeout=max(0.05, deadline - time.monotonic()))
            except queue.Empty:
                if self._proc is not None and not self._proc.is_alive():
                    raise DriverError(
                        f"OpenNI2 device process died (exit {self._proc.exitcode})"
                    ) from None
                if time.monotonic() >= deadline:
                    raise DriverError(f"no frame from OpenNI2 in {timeout_s:.1f} s") from None
                continue
            if kind == "notfound":
                self.disconnect()
                raise DeviceNotFound(rest[0])
            if kind == "error":
                self.disconnect()
                raise DriverError(rest[0])
            if kind == "warning":
                log.warning("event=openni2_warning msg=%r", rest[0])
                continue
            if kind == "timeout":
                if self.oni_file:
                    raise EndOfStream(f"end of {self.oni_file}")
                log.warning("event=openni2_timeout msg=%r", rest[0])
                continue
            if kind == "closed":
                raise EndOfStream("OpenNI2 stream closed")
            return kind, rest if kind == "frame" else rest[0]

    def read(self) -> RgbdFrame:
        if self._proc is None or self.intrinsics is None:
            raise DriverError("OpenNI2 source is not connected")
        _, (stamp_ns, color, depth) = self._next(self.read_timeout_s)
        k = self.intrinsics
        frame = RgbdFrame(
            robot=self.robot,
            seq=self._seq,
            stamp_ns=stamp_ns,
            intrinsics=k,
            color_shape=(k.height, k.width, 3),
            color=color,
            depth_shape=(k.height, k.width),
            depth=depth,
            mount=self.mount,
        )
        self._seq += 1
        return frame

    def disconnect(self) -> None:
        if self._stop is not None:
            self._stop.set()
        if self._proc is not None:
            self._proc.join(timeout=2.0)
            if self._proc.is_alive():
                self._proc.kill()
                self._proc.join(timeout=2.0)
        self._proc = None
