"""SyntheticSource: an RgbdSource that renders a scene along a camera path, with ground truth."""

from __future__ import annotations

import logging
import time
from collections import OrderedDict
from typing import Any

from wheelchair_perception.schemas.frames import CameraIntrinsics, CameraMount, RgbdFrame

from ..base import RgbdSource
from ..errors import DriverError, EndOfStream
from .noise import ColorEffects, KinectNoise
from .paths import ChairPose, camera_path
from .render import KINECT_V1, Renderer
from .scene import build_scene
from .truth import GroundTruthObject, RenderResult

log = logging.getLogger(__name__)

GT_CACHE_FRAMES = 256


class SyntheticSource(RgbdSource):
    """Frames rendered from a named scene along a named chair path.

    Frame `seq` is rendered at pose `path[seq % n_frames]` with noise realisation `seq`, so a
    source is reproducible from (scene_name, path, n_frames, seed). Stamps: `start_ns + seq /
    rate_hz` when start_ns is given (recordings, tests), otherwise the wall clock at render time
    (live use, so that `read_latest(max_age_ms)` measures real age).

    Args:
        scene_name: a build_scene name ("room", "door", "desk", "bed", "flat_wall").
        path: a camera_path name (paths.PATH_NAMES).
        n_frames: frames in the path (one pass).
        rate_hz: nominal frame rate, Hz.
        seed: seed of the scene's procedural textures, the path wobble and the noise.
        loop: start the path again at its end instead of raising EndOfStream.
        noise: apply the Kinect v1 depth-noise model (False: exact depth in mm).
        realtime: sleep so that frames come no faster than rate_hz.
        color: photometric effects of the colour image, or None.
        scene_params: extra build_scene parameters (e.g. {"door_open_deg": 30}).
        intrinsics: camera intrinsics (default Kinect v1 640x480).
        mount: camera mount (default 1.0 m, 10 deg down).
        start_ns: stamp of frame 0, ns since the epoch; None = wall clock.
        robot: robot id written in the frames.
    """

    def __init__(
        self,
        scene_name: str = "room",
        path: str = "room_tour",
        n_frames: int = 300,
        rate_hz: float = 30.0,
        seed: int = 0,
        loop: bool = False,
        noise: bool = True,
        realtime: bool = False,
        *,
        color: ColorEffects | None = None,
        scene_params: dict[str, Any] | None = None,
        intrinsics: CameraIntrinsics = KINECT_V1,
        mount: CameraMount | None = None,
        start_ns: int | None = None,
        robot: str = "jiaolong",
    ) -> None:
        if n_frames < 1:
            raise ValueError(f"n_frames={n_frames}: expected >= 1")
        if rate_hz <= 0:
            raise ValueError(f"rate_hz={rate_hz}: expected > 0")
        self.scene_name = scene_name
        self.path = path
        self.n_frames = n_frames
        self._rate_hz = float(rate_hz)
        self.seed = seed
        self.loop = loop
        self.noise = noise
        self.realtime = realtime
        self.color = color
        self.scene_params = dict(scene_params or {})
        self.intrinsics = intrinsics
        self.mount = mount or CameraMount()
        self.start_ns = start_ns
        self.robot = robot
        self.renderer: Renderer | None = None
        self.poses: list[ChairPose] = []
        self._seq = 0
        self._t0 = 0.0
        self._gt: OrderedDict[int, list[GroundTruthObject]] = OrderedDict()
        self.last: RenderResult | None = None

    @property
    def rate_hz(self) -> float | None:
        """Nominal frame rate, Hz."""
        return self._rate_hz

    def __len__(self) -> int:
        return self.n_frames

    def connect(self) -> None:
        """Build the scene, the renderer and the path (a second call is a no-op)."""
        if self.renderer is not None:
            return
        scene = build_scene(self.scene_name, seed=self.seed, **self.scene_params)
        self.poses = camera_path(self.path, self.n_frames, seed=self.seed, scene=scene)
        self.renderer = Renderer(
            scene,
            intrinsics=self.intrinsics,
            mount=self.mount,
            noise=KinectNoise() if self.noise else None,
            color=self.color,
            seed=self.seed,
        )
        self._seq = 0
        self._t0 = time.monotonic()
        log.info(
            "event=synthetic_connected scene=%s path=%s frames=%d seed=%d noise=%s",
            self.scene_name,
            self.path,
            self.n_frames,
            self.seed,
            self.noise,
        )

    def disconnect(self) -> None:
        """Release the renderer (safe to call twice)."""
        self.renderer = None

    def pose(self, seq: int) -> ChairPose:
        """Chair pose of frame `seq` (wrapping around the path)."""
        if not self.poses:
            raise DriverError("synthetic source is not connected; call connect() first")
        return self.poses[seq % self.n_frames]

    def stamp_ns(self, seq: int) -> int:
        """Stamp of frame `seq` on the synthetic clock (requires start_ns)."""
        if self.start_ns is None:
            raise DriverError("stamp_ns needs start_ns (the source runs on the wall clock)")
        return self.start_ns + round(seq * 1e9 / self._rate_hz)

    def render(self, seq: int) -> RenderResult:
        """Render frame `seq` (no pacing, no stream position change)."""
        if self.renderer is None:
            raise DriverError("synthetic source is not connected; call connect() first")
        result = self.renderer.render(self.pose(seq), frame_index=seq)
        self._gt[seq] = result.objects
        while len(self._gt) > GT_CACHE_FRAMES:
            self._gt.popitem(last=False)
        return result

    def read(self) -> RgbdFrame:
        """The next frame.

        Raises:
            EndOfStream: after n_frames frames unless loop is set.
            DriverError: not connected.
        """
        if self.renderer is None:
            raise DriverError("synthetic source is not connected; call connect() first")
        seq = self._seq
        if seq >= self.n_frames and not self.loop:
            raise EndOfStream(f"end of synthetic path {self.path!r} after {self.n_frames} frames")
        if self.realtime:
            delay = self._t0 + seq / self._rate_hz - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        result = self.render(seq)
        self.last = result
        stamp = self.stamp_ns(seq) if self.start_ns is not None else time.time_ns()
        self._seq += 1
        return result.frame(seq, stamp, robot=self.robot)

    def ground_truth(self, seq: int) -> list[GroundTruthObject]:
        """Ground-truth objects of frame `seq` (rendered on demand when not cached)."""
        cached = self._gt.get(seq)
        if cached is not None:
            return cached
        return self.render(seq).objects
