"""Detections from the real service: render at the chair's pose, `perception serve` over Zenoh."""

from __future__ import annotations

import logging
import signal
import socket
import subprocess
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
from wheelchair_perception.clients.controller.geometry import Pose2
from wheelchair_perception.clients.controller.targets import target_kind
from wheelchair_perception.plumbing.children import perception_argv, stop_child, unbuffered_env
from wheelchair_perception.plumbing.liveliness import apply_liveliness
from wheelchair_perception.schemas import keys
from wheelchair_perception.schemas.detections import DetectionSet
from wheelchair_perception.schemas.wire import encode

from .sim_world import SimCamera, SimWorld

log = logging.getLogger(__name__)

TRACK_TTL_GAP_S = 2.0
"""Virtual time between two trials: more than the service tracker's 1.5 s time-to-live, so a
new trial's first frame never inherits the previous trial's smoothed boxes."""
CLOCK_LEAD_NS = 86_400 * 10**9
#: A lockstep frame not answered within this is published again, seconds.
RESEND_S = 5.0
"""How far ahead of the wall clock the frames' virtual clock starts (one day)."""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def render_scene(world: SimWorld) -> Any:
    """The drivers.synthetic Scene that looks like `world`: the one it was built from.

    What the camera sees and what the chair can collide with are the same geometry: an open
    door's scene has no leaf (`world_for` removed it), an ajar or closed door's has it, and
    `build_world` made the leaf an obstacle.

    Args:
        world: a SimWorld built by `world_for` (world.scene is its Scene).

    Returns:
        The Scene to render.
    """
    return world.scene


class ServiceLink:
    """A `perception serve` child process and the sim's own Zenoh session (the loopback hub).

    Lockstep: `request` publishes one RgbdFrame and waits for the DetectionSet of that seq, so
    the simulated chair never outruns the service and results do not depend on machine speed.

    Args:
        model: 2D model directory for `perception serve --model`.
        log_path: where the service's output goes.
        workers: service worker processes (2, the service's default: tracked mode, one
            worker tracking every frame, one recognizing whenever it is free).
        pipeline_mode: `--pipeline-mode` for the service (None: its default, tracked with
            two workers or more).
        robot: robot id (key prefix).
        ready_timeout_s: how long to wait for the service's liveliness.
        serve_args: extra `perception serve` options (e.g. a config file).
    """

    def __init__(
        self,
        model: Path,
        log_path: Path,
        workers: int = 2,
        robot: str = keys.DEFAULT_ROBOT,
        ready_timeout_s: float = 120.0,
        serve_args: list[str] | None = None,
        pipeline_mode: str | None = None,
    ) -> None:
        import zenoh
        from wheelchair_perception.plumbing.bus import zenoh_config

        self.robot = robot
        self.endpoint = f"tcp/127.0.0.1:{_free_port()}"
        zenoh.init_log_from_env_or("error")
        self.session = zenoh.open(zenoh_config(listen=[self.endpoint]))
        self._cond = threading.Condition()
        self._results: dict[int, DetectionSet] = {}
        self._waiting: int | None = None
        self.bad = 0
        self.late = 0
        self.resent = 0  # frames published again (no answer within RESEND_S)
        self._alive: set[str] = set()
        self._sub = self.session.declare_subscriber(keys.detections(robot), self._on_set)
        self._alive_sub = self.session.liveliness().declare_subscriber(
            keys.alive(robot), self._on_alive, history=True
        )
        self._pub = self.session.declare_publisher(keys.camera_rgbd(robot))
        log_path.parent.mkdir(parents=True, exist_ok=True)
        self._log = open(log_path, "wb")  # noqa: SIM115 - closed in close()
        cmd = perception_argv(
            "serve",
            "--model",
            str(model),
            "--workers",
            str(workers),
            "--robot",
            robot,
            "--connect",
            self.endpoint,
            *(["--pipeline-mode", pipeline_mode] if pipeline_mode else []),
            # The frames' virtual clock runs a day ahead of the wall clock (CLOCK_LEAD_NS):
            # serve refuses frames stamped ahead of its clock beyond this tolerance.
            "--future-tolerance-s",
            str(2 * CLOCK_LEAD_NS // 10**9),
            "--log-level",
            "WARNING",
            *(serve_args or []),
        )
        self.proc = subprocess.Popen(
            cmd,
            env=unbuffered_env(),
            stdout=self._log,
            stderr=subprocess.STDOUT,
        )
        need = {"serve", *(f"serve-worker-{i}" for i in range(workers))}
        deadline = time.monotonic() + ready_timeout_s
        try:
            while True:
                with self._cond:
                    if need <= self._alive:
                        break
                if self.proc.poll() is not None:
                    raise RuntimeError(
                        f"perception serve exited with {self.proc.returncode}; see {log_path}"
                    )
                if time.monotonic() > deadline:
                    raise RuntimeError(f"perception serve not ready in {ready_timeout_s:.0f} s")
                time.sleep(0.2)
        except BaseException:
            self.close()
            raise
        log.info("event=service_ready endpoint=%s workers=%d", self.endpoint, workers)

    def _on_alive(self, sample: Any) -> None:
        with self._cond:
            apply_liveliness(self._alive, sample)

    def _on_set(self, sample: Any) -> None:
        from wheelchair_perception.plumbing.bus import decode_sample  # (Zenoh: imported late)

        ds = decode_sample(sample, DetectionSet)
        with self._cond:
            if ds is None:
                self.bad += 1
            elif ds.seq == self._waiting:
                self._results[ds.seq] = ds
                self._cond.notify_all()
            else:
                self.late += 1  # a set for a frame we stopped waiting for

    def request(
        self, frame: Any, timeout_s: float, resend_s: float = RESEND_S
    ) -> DetectionSet | None:
        """Publish `frame` and wait for its DetectionSet (None after timeout_s).

        A frame not answered within `resend_s` is published again (a sample can be lost, e.g.
        the first one while the service's subscription is still reaching this session: under
        load the loaded suite once waited the whole timeout for frame 0); a second answer for
        the same frame is counted as late and dropped.
        """
        with self._cond:
            self._waiting = frame.seq
        payload = encode(frame)
        self._pub.put(payload)
        deadline = time.monotonic() + timeout_s
        resend_at = time.monotonic() + resend_s
        with self._cond:
            while frame.seq not in self._results:
                now = time.monotonic()
                left = deadline - now
                if left <= 0 or self.proc.poll() is not None:
                    self._waiting = None
                    return None
                if now >= resend_at:
                    self.resent += 1
                    self._pub.put(payload)
                    resend_at = now + resend_s
                self._cond.wait(min(left, max(0.01, resend_at - now)))
            self._waiting = None
            return self._results.pop(frame.seq)

    def close(self) -> None:
        """Stop the service (SIGINT, then kill) and close the session."""
        stop_child(self.proc, signals=(signal.SIGINT,), timeout_s=15, kill_timeout_s=None)
        for s in (self._sub, self._alive_sub, self._pub):
            try:
                s.undeclare()
            except Exception:
                log.debug("event=undeclare_failed")
        self.session.close()
        self._log.close()

    def __enter__(self) -> ServiceLink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class ServiceDetections:
    """A DetectionSource backed by the real perception service.

    Each `detect` renders the RGB-D frame at the chair's pose with the synthetic driver (the
    camera mount of `camera`, Kinect v1 noise) and sends it through `link`; a DetectionSet that
    does not come back within `timeout_s` counts as a missed frame (an empty set).

    The frames carry a virtual clock that advances with simulated time (and TRACK_TTL_GAP_S
    between trials): the service's tracker (association gates, smoothing, time-to-live) then
    sees the simulated 0.2 s between frames however long a frame took, so the results do not
    depend on machine speed. The clock starts a day ahead of the wall clock and, the sim
    running slower than real time, stays ahead: the service's max-age check and its wall-clock
    track expiry never fire. The set handed to the controller carries the simulated stamp.

    Args:
        link: the running service.
        camera: camera geometry (its mount is the renderer's).
        timeout_s: lockstep timeout per frame, seconds.
    """

    def __init__(self, link: ServiceLink, camera: SimCamera | None = None, timeout_s: float = 10.0):
        self.link = link
        self.camera = camera or SimCamera()
        self.timeout_s = timeout_s
        self.world: SimWorld | None = None
        self._renderer: Any = None
        self._scene_id: int | None = None
        self._seed = 0
        self._frame = 0
        self._wire_seq = 0
        self._clock_ns = time.time_ns() + CLOCK_LEAD_NS
        self._last_sim_ns: int | None = None
        self.stats: dict[str, Any] = {}

    def reset(self, world: SimWorld, seed: int) -> None:
        from wheelchair_perception.drivers.synthetic.noise import KinectNoise
        from wheelchair_perception.drivers.synthetic.render import Renderer

        self.world = world
        if self._scene_id != id(world.scene):
            self._renderer = Renderer(
                render_scene(world), mount=self.camera.mount, noise=KinectNoise(), seed=0
            )
            self._scene_id = id(world.scene)
        self._seed = seed
        self._frame = 0
        if self._last_sim_ns is not None:
            self._clock_ns += round(TRACK_TTL_GAP_S * 1e9)
        self._last_sim_ns = None
        self.stats = {
            "frames": 0,
            "sets": 0,
            "timeouts": 0,
            "with_target": 0,
            "target_usable": 0,
            "sources": {},
            "door_states": {},
            "render_ms": [],
            "round_trip_ms": [],
        }

    def detect(self, pose: Pose2, stamp_ns: int, seq: int) -> DetectionSet:
        assert self.world is not None and self._renderer is not None, "reset() first"
        t0 = time.perf_counter()
        # Noise realisation per (trial seed, frame): reproducible, different across trials.
        self._renderer.seed = abs(self._seed) % (2**31)
        res = self._renderer.render(pose.as_tuple(), frame_index=self._frame)
        self._frame += 1
        if self._last_sim_ns is not None:
            self._clock_ns += max(0, stamp_ns - self._last_sim_ns)
        self._last_sim_ns = stamp_ns
        frame = res.frame(self._wire_seq, self._clock_ns, robot=self.link.robot)
        self._wire_seq += 1
        t1 = time.perf_counter()
        ds = self.link.request(frame, self.timeout_s)
        t2 = time.perf_counter()
        st = self.stats
        st["frames"] += 1
        st["render_ms"].append((t1 - t0) * 1e3)
        if ds is None:
            st["timeouts"] += 1
            log.warning("event=service_timeout seq=%d timeout_s=%.1f", frame.seq, self.timeout_s)
            return DetectionSet(seq=seq, stamp_ns=stamp_ns, published_ns=stamp_ns)
        st["sets"] += 1
        st["round_trip_ms"].append((t2 - t1) * 1e3)
        label = self.world.objects[0].label
        mine = [d for d in ds.detections if target_kind(d) == label]
        if mine:
            st["with_target"] += 1
            d = mine[0]
            st["sources"][d.source] = st["sources"].get(d.source, 0) + 1
            if d.door is not None:
                st["door_states"][d.door.state] = st["door_states"].get(d.door.state, 0) + 1
            usable = (
                (d.door is not None and d.door.passable)
                or (d.desk is not None and d.desk.dockable)
                or (d.bed is not None and d.bed.accostable)
            )
            st["target_usable"] += int(bool(usable))
        return ds.model_copy(update={"seq": seq, "stamp_ns": stamp_ns, "published_ns": stamp_ns})

    def summary(self) -> dict[str, Any]:
        """Per-trial figures: frames, sets, timeouts, target seen / usable, times (p50, p95)."""
        st = dict(self.stats)
        for k in ("render_ms", "round_trip_ms"):
            xs = st.pop(k, [])
            st[f"{k}_p50"] = float(np.percentile(xs, 50)) if xs else None
            st[f"{k}_p95"] = float(np.percentile(xs, 95)) if xs else None
        return st
