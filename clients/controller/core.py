"""The control core: inputs in, a VelocityCommand and a ControllerStatus per tick out."""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np
from wheelchair_perception.schemas.control import (
    ControllerStatus,
    ControlMode,
    Odometry,
    UserCommand,
    VelocityCommand,
)
from wheelchair_perception.schemas.detections import DetectionSet

from .config import ControllerConfig
from .geometry import Pose2, integrate_unicycle
from .manager import BehaviourManager, ManagerOutput
from .memory import CameraView, ObstacleMemory, OdomHistory
from .safety import (
    Arrival,
    OdometryGate,
    RateLimiter,
    all_finite,
    clamp_command,
    is_stale,
    speed_governor,
)
from .shared_control import blend, prepare_points
from .targets import (
    TargetTracker,
    box_obstacle_points,
    target_kind,
    target_obstacle_points,
)

log = logging.getLogger(__name__)


@dataclass
class TickInfo:
    """Diagnostics of one control tick (for the simulation, logs and benchmarks).

    Attributes:
        compute_ms: wall time spent in `step`, milliseconds.
        cpu_ms: CPU time of this thread in `step`, milliseconds (the cost without waiting for
            a core on a busy machine).
        mode: the controller's mode.
        phase: the behaviour's phase ('' in shared control).
        v_ref: reference speed fed to shared control (the user's or the plan's), m/s.
        omega_ref: reference turn rate, rad/s.
        omega_mach: reactive turn rate, rad/s.
        k: user weight.
        safety: safety indicator.
        comfort: comfort indicator.
        obedience: obedience indicator.
        dis_m: free path of the final command, metres.
        governed: the speed governor slowed the chair.
        n_points: obstacle points used.
        stale: inputs too old.
        events: behaviour events this tick (started, done, cancelled, ...).
        target_key: the active or refused target's key.
    """

    compute_ms: float = 0.0
    cpu_ms: float = 0.0
    mode: ControlMode = ControlMode.UNKNOWN
    phase: str = ""
    v_ref: float = 0.0
    omega_ref: float = 0.0
    omega_mach: float = 0.0
    k: float = 1.0
    safety: float = 0.0
    comfort: float = 0.0
    obedience: float = 0.0
    dis_m: float = 0.0
    governed: bool = False
    n_points: int = 0
    stale: list[str] = field(default_factory=list)
    events: list[str] = field(default_factory=list)
    target_key: tuple[str, int] | None = None


@dataclass
class ControlOutput:
    """One tick's output: the command, the status, and diagnostics."""

    command: VelocityCommand
    status: ControllerStatus
    info: TickInfo


def _clip01(x: float) -> float:
    return float(min(1.0, max(0.0, x))) if math.isfinite(x) else 0.0


class Controller:
    """Shared control plus target behaviours, fed by `on_*` calls, stepped at a fixed rate.

    Not thread-safe: call every method from one thread (the node's control loop).

    Freshness is judged on the receiver's clock: each ``on_*`` call may say when its message
    arrived (an `Arrival` on the receiver's monotonic clock) and ``step`` when it runs
    (``mono_s``). Without them (the simulation, tests) the message's stamp is its arrival and
    ``now_ns`` the monotonic clock: one clock for everything.

    Args:
        config: the validated configuration.
        robot: robot id written into the outputs.
        require_obstacles: depth obstacles are on: with no usable obstacle points within
            ``obstacles_timeout_s`` (none ever, or none lately) the chair stops.
    """

    def __init__(
        self, config: ControllerConfig, robot: str = "jiaolong", require_obstacles: bool = False
    ) -> None:
        self.cfg = config
        self.robot = robot
        self.tracker = TargetTracker(config.behaviour)
        self.manager = BehaviourManager(config)
        self.limiter = RateLimiter(
            config.max_accel_mps2, config.max_decel_mps2, config.max_alpha_radps2
        )
        self.odom_history = OdomHistory(horizon_s=5.0)
        view = CameraView(
            config.camera_x_m, math.radians(config.camera_hfov_deg / 2), config.camera_min_range_m
        )
        self.obstacles = ObstacleMemory(
            config.obstacle_memory_s, keep_near_m=config.obstacle_keep_near_m, view=view
        )
        self.require_obstacles = require_obstacles
        self.user: UserCommand | None = None
        self.odom: Odometry | None = None
        self.odom_gate = OdometryGate(config)
        # When each input last arrived (receiver's clock); freshness comes from these.
        self.arrivals: dict[str, Arrival] = {}
        self.obstacles_stamp_ns: int | None = None
        # Why the last depth frame gave no obstacle points (no mount, undecodable), for the
        # message the user sees when obstacles go stale; cleared by usable points.
        self.obstacles_problem: str | None = None
        self._box_points_odom = np.zeros((0, 3))
        self._dead_reckoned = Pose2(0.0, 0.0, 0.0)
        self._last_step_ns: int | None = None
        self.rejected: dict[str, int] = {}
        self._last_stale: list[str] = []
        self.ticks = 0

    # ---------------------------------------------------------------- inputs

    def _reject(self, what: str, why: str) -> None:
        self.rejected[what] = self.rejected.get(what, 0) + 1
        log.warning(
            "event=input_rejected input=%s reason=%s count=%d", what, why, self.rejected[what]
        )

    @staticmethod
    def _arrival(stamp_ns: int, arrival: Arrival | None) -> Arrival:
        return Arrival(stamp_ns * 1e-9) if arrival is None else arrival

    def on_user(self, cmd: UserCommand, arrival: Arrival | None = None) -> None:
        """A joystick command (non-finite values are rejected and counted)."""
        if not all_finite(cmd.v_mps, cmd.omega_radps):
            self._reject("user", "non-finite")
            return
        self.user = cmd
        self.arrivals["user"] = self._arrival(cmd.stamp_ns, arrival)

    def on_odom(self, odom: Odometry, arrival: Arrival | None = None) -> None:
        """An odometry message: the newest received wins (never the highest stamp).

        Values out of bounds and jumps no chair makes are refused and counted (`OdometryGate`);
        a re-zeroed odometry (a consistent run of jumped poses) drops what was kept in the old
        frame: remembered obstacles, box points, pose history and targets.
        """
        arr = self._arrival(odom.stamp_ns, arrival)
        verdict = self.odom_gate.check(odom, arr.recv_s)
        if not verdict.ok:
            self._reject("odom", verdict.why)
            return
        if verdict.reset:
            self.obstacles.clear()
            self.odom_history = OdomHistory(horizon_s=self.odom_history.horizon_s)
            self._box_points_odom = np.zeros((0, 3))
            self.tracker.clear()
            self.manager = BehaviourManager(self.cfg)  # its target lived in the old frame
        self.odom = odom
        self.arrivals["odom"] = arr
        self.odom_history.add(odom.stamp_ns * 1e-9, Pose2(odom.x_m, odom.y_m, odom.yaw_rad))

    @property
    def pose(self) -> Pose2:
        """The chair's pose in the odom frame (odometry, or dead reckoning without it)."""
        if self.odom is not None:
            return Pose2(self.odom.x_m, self.odom.y_m, self.odom.yaw_rad)
        return self._dead_reckoned

    def _pose_at(self, stamp_ns: int) -> Pose2:
        p = self.odom_history.at(stamp_ns * 1e-9)
        return self.pose if p is None else p

    def on_detections(self, ds: DetectionSet, arrival: Arrival | None = None) -> None:
        """A DetectionSet: targets are fused (odom frame); boxes become obstacle points."""
        self.arrivals["detections"] = self._arrival(ds.stamp_ns, arrival)
        pose = self._pose_at(ds.stamp_ns)
        if self.cfg.recognition:
            self.tracker.update(ds.detections, pose, ds.stamp_ns * 1e-9)
        if self.cfg.obstacles_from_boxes:
            # Tracked targets stand for themselves (obstacle_points); other boxes, as seen.
            tracked = self.cfg.recognition
            pts = [
                box_obstacle_points(d, self.cfg.chair)
                for d in ds.detections
                if not (tracked and target_kind(d) is not None)
            ]
            pts_base = np.concatenate(pts) if pts else np.zeros((0, 3))
            xy = pose.to_world(pts_base[:, :2]) if pts_base.shape[0] else np.zeros((0, 2))
            self._box_points_odom = np.concatenate([xy, pts_base[:, 2:3]], 1)

    def on_obstacles(
        self, points_base: np.ndarray, stamp_ns: int, arrival: Arrival | None = None
    ) -> None:
        """Obstacle points of one depth frame or scan: (N, 3) base frame (x, y, height), metres."""
        p = np.asarray(points_base, dtype=np.float64).reshape(-1, 3)
        p = p[np.all(np.isfinite(p), axis=1)]
        pose = self._pose_at(stamp_ns)
        xy = pose.to_world(p[:, :2])
        self.obstacles.add(stamp_ns * 1e-9, np.concatenate([xy, p[:, 2:3]], 1))
        self.obstacles_stamp_ns = stamp_ns
        self.obstacles_problem = None
        self.arrivals["obstacles"] = self._arrival(stamp_ns, arrival)

    def on_unusable_obstacles(self, why: str) -> None:
        """A depth frame arrived that gave no obstacle points (``why`` goes to the status)."""
        self.obstacles_problem = why

    # ---------------------------------------------------------------- the tick

    def stale_inputs(self, now_s: float) -> list[str]:
        """Inputs too old, judged on the receiver's clock (``now_s``, the monotonic clock).

        Never received counts as stale for the joystick, the detections and, when depth
        obstacles are required, the obstacles; odometry and unrequired obstacles count once
        they have been seen.
        """
        c = self.cfg
        fut = c.future_tolerance_s
        timeouts = {
            "user": (c.user_timeout_s, True),
            "detections": (c.detections_timeout_s, True),
            "odom": (c.odom_timeout_s, False),
            "obstacles": (c.obstacles_timeout_s, self.require_obstacles),
        }
        out = []
        for name, (timeout, required) in timeouts.items():
            arrival = self.arrivals.get(name)
            if (arrival is not None or required) and is_stale(now_s, arrival, timeout, fut):
                out.append(name)
        return out

    def _stale_message(self, stale: list[str]) -> str:
        msg = "stopped: no fresh " + ", ".join(stale)
        if "obstacles" in stale:
            why = self.obstacles_problem or (
                "no depth frame received" if "obstacles" not in self.arrivals else "depth stopped"
            )
            msg += f" (depth obstacles: {why})"
        return msg

    def obstacle_points(self, now_ns: int, pose: Pose2) -> np.ndarray:
        """(N, 3) obstacle points in the current base frame.

        Remembered depth points, the latest frame's boxes of untracked classes, and the fused
        boxes of the tracked targets (a door's jambs stay known when out of view).
        """
        pts = self.obstacles.points(now_ns * 1e-9, pose)
        odom_pts = [self._box_points_odom]
        if self.cfg.obstacles_from_boxes and self.cfg.recognition:
            # A target seen a few times only may be a false one (the structure detectors can
            # report an opening in the walls seen through a doorway): its outline would block
            # the way through the real door. The active target always counts.
            active = self.manager.active_key
            odom_pts += [
                target_obstacle_points(t, self.cfg.chair)
                for k, t in self.tracker.targets.items()
                if k == active or t.n_seen >= self.cfg.behaviour.outline_min_sightings
            ]
        extra = np.concatenate(odom_pts)
        if extra.shape[0]:
            xy = pose.to_local(extra[:, :2])
            pts = np.concatenate([pts, np.concatenate([xy, extra[:, 2:3]], 1)])
        return pts

    def step(self, now_ns: int, mono_s: float | None = None) -> ControlOutput:
        """One control tick.

        Args:
            now_ns: the current wall-clock time, ns (stamps the outputs).
            mono_s: the receiver's monotonic clock, seconds, the clock of the `Arrival`s
                (default: ``now_ns`` in seconds, for callers with one clock).

        Returns:
            The velocity command, the status and diagnostics.
        """
        t0 = time.perf_counter()
        c0 = time.thread_time()
        c = self.cfg
        now_s = now_ns * 1e-9 if mono_s is None else mono_s
        dt = c.dt_s if self._last_step_ns is None else (now_ns - self._last_step_ns) * 1e-9
        dt = min(max(dt, 0.0), 0.25)
        self._last_step_ns = now_ns
        self.ticks += 1
        info = TickInfo()
        stale = self.stale_inputs(now_s)
        if stale != self._last_stale:
            # One line per change, not per tick: the log says when and why the chair stopped.
            if stale:
                log.warning(
                    "event=inputs_stale inputs=%s message=%r",
                    ",".join(stale),
                    self._stale_message(stale),
                )
            else:
                log.info("event=inputs_fresh")
            self._last_stale = stale
        pose = self.pose
        if stale:
            v = w = 0.0
            self.limiter.reset()
            info.mode = ControlMode.STOP
            info.stale = stale
            msg = self._stale_message(stale)
            mo = ManagerOutput(ControlMode.STOP, 0.0, 0.0, message=msg)
        else:
            assert self.user is not None
            wall_s = now_ns * 1e-9  # targets and obstacles are kept by their stamps
            self.tracker.expire(wall_s, keep=self.manager.active_key)
            v_u, w_u = clamp_command(self.user.v_mps, self.user.omega_radps, c)
            if c.recognition:
                active = self.manager.active
                if active is not None and active.key in self.tracker.targets:
                    active.observe(
                        self.obstacles.points(wall_s, pose), pose, self.tracker.targets[active.key]
                    )
                mo = self.manager.update(wall_s, dt, pose, v_u, w_u, self.tracker.targets)
            else:
                mo = ManagerOutput(ControlMode.SHARED, v_u, w_u)
            info.mode, info.phase, info.events = mo.mode, mo.phase, mo.events
            info.target_key = None if mo.target is None else mo.target.key
            v, w = self._drive(now_ns, pose, mo, dt, info)
        v, w = clamp_command(v, w, c)
        if not stale:
            v, w = self.limiter.limit(v, w, dt)
        if self.odom is None:
            self._dead_reckoned = integrate_unicycle(self._dead_reckoned, v, w, dt)
        info.compute_ms = (time.perf_counter() - t0) * 1e3
        info.cpu_ms = (time.thread_time() - c0) * 1e3
        return self._outputs(now_ns, v, w, mo, info)

    def _drive(
        self, now_ns: int, pose: Pose2, mo: ManagerOutput, dt: float, info: TickInfo
    ) -> tuple[float, float]:
        c = self.cfg
        info.v_ref, info.omega_ref = mo.v_ref, mo.omega_ref
        if mo.hold or (abs(mo.v_ref) < 1e-6 and abs(mo.omega_ref) < 1e-6):
            info.k = 1.0
            return 0.0, 0.0
        shared = c.shared if mo.behaviour is None else c.behaviour_shared
        raw = self.obstacle_points(now_ns, pose)
        if mo.behaviour is not None and mo.target is not None:
            raw = mo.behaviour.mask(raw, pose, mo.target)
        pts = prepare_points(raw, c.chair, shared)
        info.n_points = int(pts.shape[0])
        omega0 = self.odom.omega_radps if self.odom is not None else self.limiter.omega
        res = blend(pts, mo.v_ref, mo.omega_ref, omega0, c.chair, shared, c.max_omega_radps)
        margin = c.stop_margin_m if mo.behaviour is None else c.behaviour_stop_margin_m
        gov = speed_governor(
            pts, res.v_mps, res.omega_radps, c.chair, shared, c.max_decel_mps2, dt, margin
        )
        info.k, info.omega_mach = res.k, res.omega_mach
        info.safety, info.comfort, info.obedience = res.safety, res.comfort, res.obedience
        info.dis_m, info.governed = gov.free_m, gov.limited
        return gov.v_mps, gov.omega_radps

    def _outputs(
        self, now_ns: int, v: float, w: float, mo: ManagerOutput, info: TickInfo
    ) -> ControlOutput:
        target = mo.target
        cmd = VelocityCommand(
            robot=self.robot,
            stamp_ns=now_ns,
            v_mps=float(v),
            omega_radps=float(w),
            mode=info.mode,
            user_weight=_clip01(info.k),
        )
        status = ControllerStatus(
            robot=self.robot,
            stamp_ns=now_ns,
            mode=info.mode,
            target_id=0 if target is None else max(0, min(target.track_id, 2**31)),
            target_label=None if target is None else target.label,
            message=mo.message[:512],
            refused=None if mo.refused is None else mo.refused[:512],
            safety=_clip01(info.safety),
            comfort=_clip01(info.comfort),
            obedience=_clip01(info.obedience),
            user_weight=_clip01(info.k),
            stale_inputs=info.stale[:16],
        )
        return ControlOutput(cmd, status, info)
