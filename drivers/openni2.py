"""Kinect / Xtion / Astra through OpenNI2 in an isolated child process, and ``.oni`` playback.

A device runs in a child process (``_device_loop``): the vendor driver can crash or hang without
taking the publisher down. An ``.oni`` recording does not go through OpenNI2's file player:
``drivers/oni.py`` reads it in this process, and the frames are built by the same code as a
device's (pairing window, intrinsics from calibration or the recorded field of view, RgbdFrame).
Why: OpenNI2's player (libOniFile, the same in Debian's 2.2.0.33 build and upstream) drops every
frame of a stream whose recording has no ``xnCropping`` property (``PlayerStream``'s new-data
callback returns early when the source has no cropping property), and its recorder writes
that property only for streams that support cropping, which the Dummy device's do not: its
recordings play nothing, forever. Its seek waits without a timeout on an event the player thread
may never set. The bindings' ``PlaybackSupport.set_speed(-1)`` also sends an int where a float
is read (speed NaN). Depth in a recording is as the device delivered it: registered only if
registration was on while recording.
"""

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
from wheelchair_perception.plumbing.children import stop_child
from wheelchair_perception.schemas.frames import CameraIntrinsics, CameraMount, RgbdFrame

from .base import RgbdSource
from .errors import DeviceNotFound, DriverError, EndOfStream
from .oni import OniFile, OniFrameRef, OniStream, pair_frames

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


def pairing_window_us(fps: int | None) -> float:
    """Largest color/depth stamp difference of a pair in a recording: one period plus 1 ms.

    An ``.oni`` recording pairs each depth frame with its nearest color frame within this.
    """
    return 1e6 / max(fps or 30, 1) + 1000


def live_pairing_window_us(fps: int | None) -> float:
    """Largest difference of a live pair: half a period plus 1 ms (the nearest partner only)."""
    return 0.5e6 / max(fps or 30, 1) + 1000


class StreamClock:
    """One stream's device stamps mapped onto the host's monotonic clock.

    The streams of one device need not share a clock origin: OpenNI2's Dummy device counts each
    stream's stamps from that stream's own start, so a depth and a color stream started 40 ms
    apart differ by 40 ms forever, and raw stamps would never pair on a loaded machine. The offset
    (host arrival minus device stamp) is the smallest seen, the frame that met the least delay,
    allowed to creep up by ``drift_ppm`` so that a device clock slower than the host's is
    followed over hours. Frames of hardware-synchronized streams map to the same host time.
    """

    def __init__(self, drift_ppm: float = 200.0) -> None:
        self.drift = drift_ppm * 1e-6
        self._offset_us: float | None = None
        self._last_host_us = 0.0

    def host_us(self, device_us: float, arrival_us: float) -> float:
        seen = arrival_us - device_us
        if self._offset_us is None:
            self._offset_us = seen
        else:
            crept = self._offset_us + self.drift * max(arrival_us - self._last_host_us, 0.0)
            self._offset_us = min(seen, crept)
        self._last_host_us = arrival_us
        return device_us + self._offset_us


class LivePairer:
    """Pairs the depth and color frames of a live device, both stamped on the host clock.

    Each stream's newest frame is held; a pair is made as soon as the second of two frames
    whose host times lie within ``window_us`` of each other arrives (whichever stream that is),
    and both are used once. With ``window_us`` half a frame period plus jitter, a frame pairs
    only with its nearest partner: never with the previous frame of the other stream.
    """

    def __init__(self, window_us: float) -> None:
        self.window_us = window_us
        self.clocks = {"depth": StreamClock(), "color": StreamClock()}
        self._held: dict[str, tuple[float, Any]] = {}

    def offer(
        self, stream: str, device_us: float, arrival_us: float, data: Any
    ) -> tuple[Any, Any] | None:
        """``(color, depth)`` when this frame completes a pair, else None (the frame is held)."""
        t = self.clocks[stream].host_us(device_us, arrival_us)
        other = self._held.get("color" if stream == "depth" else "depth")
        if other is not None and abs(t - other[0]) <= self.window_us:
            self._held.clear()
            return (data, other[1]) if stream == "color" else (other[1], data)
        self._held[stream] = (t, data)
        return None


def intrinsics_for(
    width: int,
    height: int,
    calibration: dict[str, Any] | None,
    fov_rad: tuple[float, float | None] | None,
    depth_scale: float = 1000.0,
) -> CameraIntrinsics:
    """The calibration file when given, else the device's (or recording's) field of view."""
    if calibration:
        return CameraIntrinsics(**calibration)
    hfov, vfov = fov_rad if fov_rad else (DEFAULT_HFOV_RAD, None)
    return intrinsics_from_fov(width, height, hfov, vfov, depth_scale)


def _put_latest(q: Any, item: Any) -> None:
    # Latest-frame-wins between the child and the parent: never block the device loop.
    try:
        q.put_nowait(item)
    except queue.Full:
        with contextlib.suppress(queue.Empty):
            q.get_nowait()
        with contextlib.suppress(queue.Full):
            q.put_nowait(item)


def _configure(
    openni2: Any, dev: Any, depth: Any, color: Any, width: int, height: int, fps: int, out: Any
) -> None:
    """Ask for the video modes, depth-to-color registration and hardware sync (warn if refused)."""
    for stream, fmt in (
        (depth, openni2.PIXEL_FORMAT_DEPTH_1_MM),
        (color, openni2.PIXEL_FORMAT_RGB888),
    ):
        try:
            stream.set_video_mode(
                openni2.VideoMode(pixelFormat=fmt, resolutionX=width, resolutionY=height, fps=fps)
            )
        except Exception as exc:  # keep the device's own mode
            out.put(("warning", f"video mode {width}x{height}@{fps} refused: {exc}"))
    try:
        if dev.is_image_registration_mode_supported(openni2.IMAGE_REGISTRATION_DEPTH_TO_COLOR):
            dev.set_image_registration_mode(openni2.IMAGE_REGISTRATION_DEPTH_TO_COLOR)
        else:
            out.put(("warning", "depth-to-color registration not supported"))
    except Exception as exc:
        out.put(("warning", f"registration: {exc}"))
    try:
        dev.set_depth_color_sync_enabled(True)
    except Exception as exc:
        out.put(("warning", f"hardware sync unavailable ({exc}); pairing by stamp"))


def _device_loop(
    uri: str | None,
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
        dev = openni2.Device(uri.encode()) if uri else openni2.Device.open_any()
    except Exception as exc:
        out.put(("notfound", f"OpenNI2 could not open {uri or 'any device'}: {exc}"))
        return
    try:
        if not (dev.has_sensor(openni2.SENSOR_DEPTH) and dev.has_sensor(openni2.SENSOR_COLOR)):
            out.put(("error", "the device needs both a depth and a color sensor"))
            return
        depth = dev.create_depth_stream()
        color = dev.create_color_stream()
        _configure(openni2, dev, depth, color, width, height, fps, out)
        depth.start()
        color.start()
        dm, cm = depth.get_video_mode(), color.get_video_mode()
        w, h = dm.resolutionX, dm.resolutionY
        if (cm.resolutionX, cm.resolutionY) != (w, h):
            out.put(("error", f"color {cm.resolutionX}x{cm.resolutionY} != depth {w}x{h}"))
            return
        fov: tuple[float, float | None] | None
        try:
            fov = (color.get_horizontal_fov(), color.get_vertical_fov())
        except Exception:
            fov = None
        intr = intrinsics_for(w, h, calibration, fov)
        out.put(("intrinsics", intr.model_dump()))
        pairer = LivePairer(live_pairing_window_us(dm.fps))
        while not stop.is_set():
            ready = openni2.wait_for_any_stream([depth, color], READ_TIMEOUT_MS / 1000.0)
            if ready is None:
                out.put(("timeout", f"no frame in {READ_TIMEOUT_MS} ms"))
                continue
            f = ready.read_frame()
            arrival_us = time.monotonic_ns() / 1000.0
            if ready is color:
                rgb = np.frombuffer(f.get_buffer_as_uint8(), np.uint8).reshape(h, w, 3)
                pair = pairer.offer("color", f.timestamp, arrival_us, rgb[:, :, ::-1].tobytes())
            else:
                d = np.frombuffer(f.get_buffer_as_uint16(), np.uint16).reshape(h, w)
                pair = pairer.offer("depth", f.timestamp, arrival_us, d.tobytes())
            if pair is not None:
                _put_latest(out, ("frame", time.time_ns(), pair[0], pair[1]))
    except Exception as exc:
        out.put(("error", f"OpenNI2 stream failed: {exc}"))
    finally:
        out.put(("closed", ""))
        # The Dummy driver has been seen to crash on stream stop and unload: don't tidy up,
        # leave it to the process exit; the parent only needs the frames.


class _OniPlayback:
    """Paired frames of an ``.oni`` recording, read in this process (see the module docstring)."""

    def __init__(self, path: str, calibration: dict[str, Any] | None) -> None:
        self.file = OniFile(path)
        try:
            depth, color = self.file.stream("depth"), self.file.stream("color")
            if depth is None or color is None:
                kinds = sorted(f"{s.kind}:{len(s.frames)}" for s in self.file.streams.values())
                raise DriverError(
                    f"{path}: needs a depth and a color stream with frames, has {kinds}"
                )
            self.depth: OniStream = depth
            self.color: OniStream = color
            w, h = depth.width, depth.height
            if (color.width, color.height) != (w, h):
                raise DriverError(
                    f"{path}: color {color.width}x{color.height} != depth {w}x{h} "
                    "(record with depth registered to color at one resolution)"
                )
            self.fps = depth.fps or color.fps or 30
            self.pairs: list[tuple[OniFrameRef, OniFrameRef]] = pair_frames(
                depth.frames, color.frames, pairing_window_us(self.fps)
            )
            if not self.pairs:
                raise DriverError(
                    f"{path}: no depth frame has a color frame within "
                    f"{pairing_window_us(self.fps) / 1000:.1f} ms"
                )
            scale = 10000.0 if depth.pixel_format == 101 else 1000.0
            self.intrinsics = intrinsics_for(
                w, h, calibration, color.fov_rad or depth.fov_rad, depth_scale=scale
            )
        except Exception:
            self.file.close()
            raise

    def read_pair(self, i: int) -> tuple[int, np.ndarray, np.ndarray]:
        """(recorded depth stamp in µs, BGR color, uint16 depth) of pair ``i``."""
        d_ref, c_ref = self.pairs[i]
        color = self.file.read_color(self.color, c_ref)
        depth = self.file.read_depth(self.depth, d_ref)
        return d_ref.timestamp_us, color, depth


class OpenNI2Source(RgbdSource):
    """Frames from an OpenNI2 device in a child process, or from an ``.oni`` recording.

    The device lives in its own process: a crash in the vendor driver cannot take the
    capture's publisher down, and a hung read is detected by a timeout. A recording is read
    by ``drivers/oni.py`` (OpenNI2's own player cannot play every recording: see the module
    docstring) and its frames are built the same way.

    Args:
        uri: device URI (``None`` = the first device; ``"Dummy"`` = OpenNI2's test device).
        oni_file: play this recording instead of a device.
        calibration: a JSON file with ``fx, fy, cx, cy, width, height, depth_scale``; otherwise
            the device's (or the recording's) field of view gives the intrinsics.
        mount: camera-to-base transform to put in every frame.
        realtime: recordings only: reproduce the recorded timing (divided by ``speed``);
            False = as fast as possible.
        loop: recordings only: start again at the end instead of raising EndOfStream.

    Frames of a recording are stamped with the recorded timing: ``stamp_ns`` is the wall
    clock when a pass over the file (a start, a loop, a seek) began plus the recorded time
    since that pass's first frame (never before the previous frame), so stamps are fresh in
    real time and their spacing within a pass is the recorded one in every mode.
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
        realtime: bool = True,
        speed: float = 1.0,
        loop: bool = False,
    ) -> None:
        if not speed > 0:
            raise ValueError(f"playback speed must be > 0, got {speed}")
        self.uri = uri
        self.oni_file = str(oni_file) if oni_file else None
        self.width, self.height, self.fps = width, height, fps
        self.calibration = Path(calibration) if calibration else None
        self.mount = mount
        self.robot = robot
        self.read_timeout_s = read_timeout_s
        self.realtime = realtime
        self.speed = speed
        self.loop = loop
        self.intrinsics: CameraIntrinsics | None = None
        self.recorded_us: int | None = None
        self._proc: Any = None
        self._queue: Any = None
        self._stop: Any = None
        self._seq = 0
        self._oni: _OniPlayback | None = None
        self._i = 0
        self._pass_wall_ns = 0
        self._pass_mono = 0.0
        self._pass_rec_us = 0
        self._last_stamp_ns = 0

    @property
    def rate_hz(self) -> float | None:
        if self._oni is not None:
            return float(self._oni.fps)
        return float(self.fps)

    def __len__(self) -> int:
        """Paired frames in the recording (0 for a device or before connect)."""
        return len(self._oni.pairs) if self._oni is not None else 0

    def __enter__(self) -> OpenNI2Source:
        self.connect()
        return self

    @property
    def recorded_stamps_us(self) -> list[int]:
        """Recordings: the recorded depth stamp of every pair, in playback order, µs."""
        return [d.timestamp_us for d, _ in self._oni.pairs] if self._oni is not None else []

    @property
    def codecs(self) -> tuple[str, str] | None:
        """Recordings: the (depth, color) codecs, e.g. ("16zT", "JPEG")."""
        return (self._oni.depth.codec, self._oni.color.codec) if self._oni is not None else None

    def _load_calibration(self) -> dict[str, Any] | None:
        if self.calibration is None:
            return None
        try:
            calib: dict[str, Any] = json.loads(self.calibration.read_text())
            CameraIntrinsics(**calib)
        except Exception as exc:
            raise DriverError(f"{self.calibration}: bad calibration file ({exc})") from None
        return calib

    def connect(self) -> None:
        calib = self._load_calibration()
        if self.oni_file is not None:
            self._connect_file(calib)
            return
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
            "event=openni2_open uri=%s size=%dx%d",
            self.uri,
            self.intrinsics.width,
            self.intrinsics.height,
        )

    def _connect_file(self, calib: dict[str, Any] | None) -> None:
        assert self.oni_file is not None
        if not Path(self.oni_file).exists():
            raise DeviceNotFound(f"recording {self.oni_file} does not exist")
        self._oni = _OniPlayback(self.oni_file, calib)
        self.intrinsics = self._oni.intrinsics
        self.seek(0)
        log.info(
            "event=oni_open file=%s pairs=%d depth_frames=%d color_frames=%d size=%dx%d "
            "codecs=%s/%s",
            self.oni_file,
            len(self._oni.pairs),
            len(self._oni.depth.frames),
            len(self._oni.color.frames),
            self.intrinsics.width,
            self.intrinsics.height,
            self._oni.depth.codec,
            self._oni.color.codec,
        )

    def seek(self, index: int) -> None:
        """Recordings only: the next read returns pair ``index`` (0-based), timing restarts."""
        if self._oni is None:
            raise DriverError("seek needs an open .oni recording")
        n = len(self._oni.pairs)
        if not 0 <= index < n:
            raise DriverError(f"{self.oni_file}: seek to {index} outside 0..{n - 1}")
        self._i = index
        # A new pass never stamps before the last frame (fast playback runs ahead of the clock).
        after_last = self._last_stamp_ns + int(1e9 / self._oni.fps) if self._last_stamp_ns else 0
        self._pass_wall_ns = max(time.time_ns(), after_last)
        self._pass_mono = time.monotonic()
        self._pass_rec_us = self._oni.pairs[index][0].timestamp_us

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
                log.warning("event=openni2_timeout msg=%r", rest[0])
                continue
            if kind == "closed":
                raise EndOfStream("OpenNI2 stream closed")
            return kind, rest if kind == "frame" else rest[0]

    def _frame(self, stamp_ns: int, color: bytes, depth: bytes) -> RgbdFrame:
        k = self.intrinsics
        assert k is not None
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

    def read(self) -> RgbdFrame:
        if self._oni is not None:
            return self._read_file(self._oni)
        if self._proc is None or self.intrinsics is None:
            raise DriverError("OpenNI2 source is not connected")
        _, (stamp_ns, color, depth) = self._next(self.read_timeout_s)
        return self._frame(stamp_ns, color, depth)

    def _read_file(self, oni: _OniPlayback) -> RgbdFrame:
        if self._i >= len(oni.pairs):
            if not self.loop:
                raise EndOfStream(f"end of {self.oni_file} after {len(oni.pairs)} frames")
            self.seek(0)
        rec_us, color, depth = oni.read_pair(self._i)
        self._i += 1
        since_us = max(rec_us - self._pass_rec_us, 0)
        if self.realtime:
            delay = self._pass_mono + since_us / 1e6 / self.speed - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        self.recorded_us = rec_us
        self._last_stamp_ns = self._pass_wall_ns + since_us * 1000
        return self._frame(self._last_stamp_ns, color.tobytes(), depth.tobytes())

    def disconnect(self) -> None:
        if self._oni is not None:
            self._oni.file.close()
            self._oni = None
        if self._stop is not None:
            self._stop.set()
        if self._proc is not None:  # asked by the stop event; killed if it hangs in OpenNI2
            stop_child(self._proc, signals=(), timeout_s=2.0, kill_timeout_s=2.0)
        self._proc = None
