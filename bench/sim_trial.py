"""Closed-loop simulation trials: set-up, the scripted user, one trial (`perception sim`)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from wheelchair_perception.clients.controller.config import ChairConfig, ControllerConfig
from wheelchair_perception.clients.controller.core import Controller
from wheelchair_perception.clients.controller.geometry import Pose2, integrate_unicycle, wrap_angle
from wheelchair_perception.clients.controller.safety import RateLimiter
from wheelchair_perception.schemas.control import ControlMode, Odometry, UserCommand
from wheelchair_perception.schemas.detections import DetectionSet

from .sim_detections import DetectionSource, GroundTruthDetections
from .sim_variants import variant_params
from .sim_world import (
    SimCamera,
    SimWorld,
    TruthObject,
    depth_scan,
    footprint_clearances,
    world_for,
)

TASKS = ("door", "desk", "bed")
EPOCH_NS = 1_700_000_000_000_000_000  # simulated clock origin (any fixed epoch)


# --------------------------------------------------------------------------------------------
# Trial set-up
# --------------------------------------------------------------------------------------------


@dataclass
class SimConfig:
    """Simulation settings (the controller's own settings are in ControllerConfig).

    Attributes:
        dt_s: control period, seconds (20 Hz).
        detection_rate_hz: perception frames per second.
        detection_latency_s: capture-to-delivery delay of a DetectionSet, seconds.
        scan_rate_hz: obstacle points (depth frames) per second.
        scan_latency_s: capture-to-delivery delay of the obstacle points, seconds.
        timeout_s: a trial ends unfinished after this long, seconds.
        stall_s: ... or when the chair came no closer to its goal for this long while the user
            pushed and a behaviour drove (backing up to line up takes a while), seconds.
        give_up_s: the same in plain shared control: the user gives up, seconds.
        record_every: keep every n-th pose in the trial's trajectory.
    """

    dt_s: float = 0.05
    detection_rate_hz: float = 5.0
    detection_latency_s: float = 0.25
    scan_rate_hz: float = 10.0
    scan_latency_s: float = 0.1
    timeout_s: float = 60.0
    stall_s: float = 15.0
    give_up_s: float = 8.0
    record_every: int = 2


@dataclass
class TrialSpec:
    """One randomized start.

    Attributes:
        task: door, desk or bed.
        index: trial number.
        seed: the run's seed.
        start: chair (axle) pose (x, y, yaw), world frame.
        params: scene parameters (door: opening_width_m; variant and its parameters).
        user: scripted user's parameters.
    """

    task: str
    index: int
    seed: int
    start: tuple[float, float, float]
    params: dict[str, Any]
    user: dict[str, float]


DISTANCES: dict[str, tuple[float, float]] = {
    "door": (2.0, 5.0),
    "desk": (2.0, 4.0),
    "bed": (2.5, 4.0),
}
"""Start distances (footprint centre to the door's opening, the desk's knee space, or the bed's
parking spot), metres."""

SCENE_PARAMS: dict[str, dict[str, Any]] = {
    "door": {"distance_m": 5.5},
    "desk": {"distance_m": 4.5, "pedestal": False},
    "bed": {"distance_m": 3.0, "against": "left"},
}


def make_world(task: str, params: dict[str, Any], cfg: ControllerConfig) -> SimWorld:
    """The SimWorld of a task with its trial parameters."""
    p = dict(SCENE_PARAMS[task])
    p.update(params)
    return world_for(task, cfg.chair, cfg.behaviour.dock_insert_m, **p)


def trial_specs(
    task: str,
    n: int,
    seed: int,
    cfg: ControllerConfig,
    opening_range: tuple[float, float] = (1.0, 1.4),
    variants: tuple[str, ...] | None = None,
) -> list[TrialSpec]:
    """Randomized starts: DISTANCES from the target (door 2-5 m, desk 2-4 m, bed 2.5-4 m to
    the parking spot), bearing within ±25° of the target's approach direction, heading within
    ±30° of the direction to it.

    Args:
        task: door, desk or bed.
        n: number of trials.
        seed: run seed (trial i uses the generator seeded with [seed, i]).
        cfg: the controller (chair geometry).
        opening_range: door opening widths, metres (uniform).
        variants: scene variants dealt out in turn (trial i: variants[i % len]; see
            sim_variants), their own parameters drawn from a generator of their own, so the
            starts are the same with any mix. None: the task's historic scene.

    Returns:
        The trials.
    """
    specs = []
    co = cfg.chair.centre_offset_m
    for i in range(n):
        rng = np.random.default_rng([seed, i, 17])
        params: dict[str, Any] = {}
        if task == "door":
            params["opening_width_m"] = round(float(rng.uniform(*opening_range)), 2)
        if variants:
            vrng = np.random.default_rng([seed, i, 23])
            params.update(variant_params(task, variants[i % len(variants)], vrng))
        lo, hi = DISTANCES[task]
        world = make_world(task, params, cfg)
        tgt = world.objects[0]
        ref = tgt.anchor
        y_lim = world.bounds[3] - 0.12 - 0.8
        for _ in range(1000):  # rejection sampling: the start must lie in the room
            dist = float(rng.uniform(lo, hi))
            phi = math.radians(float(rng.uniform(-25.0, 25.0)))
            back = wrap_angle(ref.yaw + math.pi + phi)
            cx, cy = ref.x + dist * math.cos(back), ref.y + dist * math.sin(back)
            if abs(cy) <= y_lim and cx > 1.2:
                break
        else:
            raise RuntimeError(f"no valid start for {task} trial {i}")
        to_target = math.atan2(ref.y - cy, ref.x - cx)
        lat = -math.sin(ref.yaw) * (cx - ref.x) + math.cos(ref.yaw) * (cy - ref.y)
        yaw = wrap_angle(to_target + math.radians(float(rng.uniform(-30.0, 30.0))))
        ax, ay = cx - co * math.cos(yaw), cy - co * math.sin(yaw)  # the axle behind the centre
        user = {
            "v_pref": float(rng.uniform(0.4, 0.6)),
            "bias_m": float(rng.uniform(0.10, 0.35)),
            # Cutting the corner: aiming at the near side, the one the user comes from.
            "side": float(np.sign(lat)) if abs(lat) > 0.1 else float(rng.choice([-1.0, 1.0])),
            "noise_deg": float(rng.uniform(4.0, 10.0)),
            "tau_s": 1.0,
            "gain": float(rng.uniform(1.2, 2.0)),
            "seed": float(seed * 100003 + i),
        }
        specs.append(TrialSpec(task, i, seed, (ax, ay, yaw), params, user))
    return specs


def door_passable(target: TruthObject, chair: ChairConfig) -> bool:
    """Ground truth: the door is not closed and its clear passage fits the chair's required
    width (chair plus both margins)."""
    aff = target.affordance
    clear = float(aff.get("clear_width_m", aff.get("opening_width_m", 0.0)))
    return aff.get("state", "open") != "closed" and clear >= chair.required_width_m


# --------------------------------------------------------------------------------------------
# The scripted user
# --------------------------------------------------------------------------------------------


class ScriptedUser:
    """A user who wants to reach the target and drives roughly toward it.

    The aim point is the target with a lateral bias toward the side the user comes from (they
    cut the corner: at a door, toward the near jamb, until about a metre before it);
    the heading carries Ornstein-Uhlenbeck noise (time constant tau_s) and a little tremor.
    omega = gain * heading error (clipped to 0.8 rad/s), v = v_pref * cos(heading error),
    slowing down near a docking or parking goal. While a behaviour drives, the user just holds
    the joystick forward; once docked or parked they let go.

    Args:
        world: the world (target ground truth).
        task: door, desk or bed.
        params: the trial's user parameters.
        chair_front_m: chair front ahead of the axle, metres.
        chair_centre_m: footprint centre ahead of the axle, metres.
        dt_s: period, seconds.
    """

    def __init__(
        self,
        world: SimWorld,
        task: str,
        params: dict[str, float],
        chair_front_m: float,
        chair_centre_m: float,
        dt_s: float,
    ) -> None:
        self.world, self.task, self.p = world, task, params
        self.front, self.centre = chair_front_m, chair_centre_m
        self.dt = dt_s
        self.rng = np.random.default_rng(int(params["seed"]))
        self.noise = 0.0
        self.stopped = False
        self.target = world.objects[0]
        self.dock_insert_m = 0.30  # the user wants their knees this far under the desk

    def _aim(self, pose: Pose2) -> tuple[float, float, float]:
        """(x, y, remaining distance) of the point aimed at."""
        t = self.target
        o = t.anchor
        lat = np.array([-math.sin(o.yaw), math.cos(o.yaw)])
        b = self.p["bias_m"] * self.p["side"]
        centre = pose.forward(self.centre)
        u = float(np.dot([centre.x - o.x, centre.y - o.y], [math.cos(o.yaw), math.sin(o.yaw)]))
        if self.task == "door":
            if u < -1.2:
                p = np.array([o.x, o.y]) + b * lat
            else:
                p = np.array(o.forward(2.0).as_tuple()[:2]) + (b / 3.0) * lat
            return float(p[0]), float(p[1]), math.inf
        if self.task == "desk":
            goal_front = o.forward(self.dock_insert_m)
            front = pose.forward(self.front)
            rem = float(
                np.dot(
                    [goal_front.x - front.x, goal_front.y - front.y],
                    [math.cos(o.yaw), math.sin(o.yaw)],
                )
            )
            d = math.hypot(goal_front.x - front.x, goal_front.y - front.y)
            p = np.array([goal_front.x, goal_front.y]) + b * min(1.0, d / 2.0) * lat
            if rem < 0.6:  # close: aim straight down the desk's centre line
                p = np.array(goal_front.forward(1.0).as_tuple()[:2])
            return float(p[0]), float(p[1]), rem
        # bed: drive alongside, aiming first before the parking spot
        rem = float(np.dot([o.x - centre.x, o.y - centre.y], [math.cos(o.yaw), math.sin(o.yaw)]))
        if rem > 1.0:
            p = np.array(o.forward(-0.8).as_tuple()[:2]) + b * 0.5 * lat
        else:
            p = np.array(o.forward(1.0).as_tuple()[:2])
        return float(p[0]), float(p[1]), rem

    def command(self, pose: Pose2, mode: ControlMode, message: str) -> tuple[float, float]:
        """The joystick (v, omega) now."""
        p = self.p
        tau = p["tau_s"]
        sig = math.radians(p["noise_deg"])
        self.noise += -self.noise / tau * self.dt + sig * math.sqrt(2 * self.dt / tau) * float(
            self.rng.normal()
        )
        if self.stopped:
            return 0.0, 0.0
        if "docked" in message or "parked" in message:
            self.stopped = True
            return 0.0, 0.0
        ax, ay, rem = self._aim(pose)
        err = wrap_angle(math.atan2(ay - pose.y, ax - pose.x) + self.noise - pose.yaw)
        w = float(np.clip(p["gain"] * err, -0.8, 0.8)) + float(self.rng.normal(0, 0.03))
        v = p["v_pref"] * max(0.0, math.cos(err))
        if mode in (ControlMode.DOOR, ControlMode.DESK, ControlMode.BED):
            return 0.8 * p["v_pref"], 0.3 * w
        if math.isfinite(rem):
            if rem <= 0.02:
                self.stopped = True
                return 0.0, 0.0
            v = min(v, 0.8 * rem + 0.05)
        return v, w


# --------------------------------------------------------------------------------------------
# One trial
# --------------------------------------------------------------------------------------------


@dataclass
class TrialResult:
    """What happened in one trial (see `summarize` for the figures).

    Attributes:
        task: door, desk or bed.
        index: trial number.
        recognition: target behaviours on.
        outcome: passed / refused / docked / parked / stopped / collision / stalled /
            timeout.
        success: door: passed without collision, or, for a door the chair must not take
            (closed, passage under the required width), refused with a reason while the
            chair's front stayed out of the frame until the user gave up (outcome
            'refused'); desk, bed: reached the goal within the tolerances (5 cm, 5°)
            without collision.
        params: scene parameters.
        start: start pose.
        time_s: simulated duration, seconds.
        min_clearance_m: smallest clearance of the footprint to anything, metres.
        min_frame_clearance_m: smallest clearance to the door frame, metres (door).
        lateral_offset_m: footprint centre's offset from the door's centre line when crossing
            the door plane, metres (door; None if it never crossed).
        crossing_heading_deg: heading error when crossing, degrees (door).
        final_position_error_m: final axle pose to the ideal docking/parking pose, metres.
        final_lateral_error_m: signed lateral part of it, metres.
        final_along_error_m: signed along part (positive: too far in), metres.
        final_heading_error_deg: final heading error, degrees.
        behaviour_engaged: a behaviour took over at some point.
        events: behaviour events with times.
        refused: refusal reasons seen.
        compute_ms: controller wall time per tick (p50, p95, max), milliseconds.
        cpu_ms: controller CPU time per tick (p50, p95, max), milliseconds.
        mean_k: average user weight while moving.
        trajectory: [(t, x, y, yaw, v, omega, mode)], every record_every ticks.
        detection_stats: what the detection source reports about the trial (the service
            source: frames, sets, timeouts, frames with the target, times), or empty.
        target_in_view: the target was in the camera's view (GroundTruthDetections.visible)
            in at least one detection frame.
    """

    task: str
    index: int
    recognition: bool
    outcome: str
    success: bool
    params: dict[str, Any]
    start: tuple[float, float, float]
    time_s: float
    min_clearance_m: float
    min_frame_clearance_m: float | None
    lateral_offset_m: float | None
    crossing_heading_deg: float | None
    final_position_error_m: float | None
    final_lateral_error_m: float | None
    final_along_error_m: float | None
    final_heading_error_deg: float | None
    behaviour_engaged: bool
    events: list[tuple[float, str]]
    refused: list[str]
    compute_ms: tuple[float, float, float]
    cpu_ms: tuple[float, float, float]
    mean_k: float
    trajectory: list[tuple[float, float, float, float, float, float, str]] = field(
        default_factory=list, repr=False
    )
    detection_stats: dict[str, Any] = field(default_factory=dict)
    target_in_view: bool = False


def run_trial(
    spec: TrialSpec,
    cfg: ControllerConfig,
    sim: SimConfig | None = None,
    source: DetectionSource | None = None,
    camera: SimCamera | None = None,
) -> TrialResult:
    """Simulate one trial in closed loop at the control rate.

    The chair is a unicycle limited by the controller's speed and acceleration limits; the
    controller gets perfect odometry every tick, a DetectionSet every 1/detection_rate_hz
    (delivered detection_latency_s after its capture; empty without recognition) and a depth
    scan every 1/scan_rate_hz; the scripted user's joystick every tick.

    Args:
        spec: the trial.
        cfg: controller configuration (cfg.recognition: behaviours on or off).
        sim: simulation settings.
        source: detection source (default GroundTruthDetections).
        camera: camera geometry (default SimCamera()).

    Returns:
        The trial's result.
    """
    sim = sim or SimConfig()
    camera = camera or SimCamera()
    world = make_world(spec.task, spec.params, cfg)
    src = source or GroundTruthDetections(cfg.chair, camera)
    src.reset(world, spec.seed * 1000 + spec.index)
    ctrl = Controller(cfg)
    chair = cfg.chair
    user = ScriptedUser(world, spec.task, spec.user, chair.front_m, chair.centre_offset_m, sim.dt_s)
    plant = RateLimiter(cfg.max_accel_mps2, cfg.max_decel_mps2, cfg.max_alpha_radps2)
    rng = np.random.default_rng([spec.seed, spec.index, 99])
    pose = Pose2(*spec.start)
    tgt = world.objects[0]
    depth_door = float(tgt.affordance.get("depth_m", 0.0))
    view = GroundTruthDetections(chair, camera)  # only its field-of-view test
    in_view = False
    front_max = -math.inf  # door: the chair's front along the door's normal, at most
    pending: list[tuple[float, str, Any]] = []
    next_det, next_scan = 0.0, 0.0
    seq = 0
    t = 0.0
    v = w = 0.0
    min_clear, min_frame = math.inf, math.inf
    lateral = heading_x = None
    prev_u: float | None = None
    outcome = "timeout"
    engaged = False
    events: list[tuple[float, str]] = []
    refused: list[str] = []
    compute: list[float] = []
    cpu: list[float] = []
    ks: list[float] = []
    traj: list[tuple[float, float, float, float, float, float, str]] = []
    best_dist, best_t = math.inf, 0.0
    status_msg, mode = "", ControlMode.SHARED
    done_at: float | None = None
    n_ticks = round(sim.timeout_s / sim.dt_s)
    for tick in range(n_ticks + 1):
        now_ns = EPOCH_NS + round(t * 1e9)
        # Sensors: capture now, deliver later.
        if t >= next_det - 1e-9:
            in_view = in_view or view.visible(tgt, pose)
            ds = (
                src.detect(pose, now_ns, seq)
                if cfg.recognition
                else DetectionSet(seq=seq, stamp_ns=now_ns)
            )
            pending.append((t + sim.detection_latency_s, "det", ds))
            seq += 1
            next_det += 1.0 / sim.detection_rate_hz
        if t >= next_scan - 1e-9:
            pending.append(
                (t + sim.scan_latency_s, "scan", (depth_scan(world, camera, pose, rng), now_ns))
            )
            next_scan += 1.0 / sim.scan_rate_hz
        due = [p for p in pending if p[0] <= t + 1e-9]
        pending = [p for p in pending if p[0] > t + 1e-9]
        for _, kind, payload in due:
            if kind == "det":
                ctrl.on_detections(payload)
            else:
                ctrl.on_obstacles(payload[0], payload[1])
        ctrl.on_odom(
            Odometry(
                stamp_ns=now_ns, x_m=pose.x, y_m=pose.y, yaw_rad=pose.yaw, v_mps=v, omega_radps=w
            )
        )
        vu, wu = user.command(pose, mode, status_msg)
        ctrl.on_user(
            UserCommand(
                stamp_ns=now_ns,
                v_mps=float(np.clip(vu, -3, 3)),
                omega_radps=float(np.clip(wu, -6, 6)),
            )
        )
        out = ctrl.step(now_ns)
        compute.append(out.info.compute_ms)
        cpu.append(out.info.cpu_ms)
        mode, status_msg = out.status.mode, out.status.message
        if mode in (ControlMode.DOOR, ControlMode.DESK, ControlMode.BED):
            engaged = True
        for e in out.info.events:
            events.append((round(t, 2), e))
        if out.status.refused and out.status.refused not in refused:
            refused.append(out.status.refused)
        if abs(out.command.v_mps) > 0.02:
            ks.append(out.command.user_weight)
        if tick % sim.record_every == 0:
            traj.append(
                (
                    round(t, 3),
                    round(pose.x, 4),
                    round(pose.y, 4),
                    round(pose.yaw, 4),
                    round(v, 3),
                    round(w, 3),
                    mode.value,
                )
            )
        # The plant.
        v, w = plant.limit(out.command.v_mps, out.command.omega_radps, sim.dt_s)
        pose = integrate_unicycle(pose, v, w, sim.dt_s)
        t += sim.dt_s
        clear, frame = footprint_clearances(world, chair, pose)
        min_clear = min(min_clear, clear)
        min_frame = min(min_frame, frame)
        if clear <= 0.0:
            outcome = "collision"
            break
        centre = pose.forward(chair.centre_offset_m)
        o = tgt.anchor
        d = np.array([centre.x - o.x, centre.y - o.y])
        u = float(d @ [math.cos(o.yaw), math.sin(o.yaw)])
        if spec.task == "door":
            if prev_u is not None and prev_u < 0.0 <= u and lateral is None:
                lateral = float(d @ [-math.sin(o.yaw), math.cos(o.yaw)])
                heading_x = math.degrees(wrap_angle(pose.yaw - o.yaw))
            prev_u = u
            front_max = max(front_max, u + chair.length_m / 2)
            rear_u = u - chair.length_m / 2
            if rear_u > depth_door / 2 + 0.05:
                outcome = "passed"
                break
        else:
            if user.stopped and abs(v) < 1e-3 and abs(w) < 1e-3:
                done_at = t if done_at is None else done_at
                if t - done_at > 0.5:
                    outcome = "docked" if engaged else "stopped"
                    if spec.task == "bed":
                        outcome = "parked" if engaged else "stopped"
                    break
        # Stalled: the user pushes but the chair has come no closer for stall_s.
        goal_pt = tgt.anchor.forward(1.5) if spec.task == "door" else tgt.goal
        dist = math.hypot(pose.x - goal_pt.x, pose.y - goal_pt.y)
        if dist < best_dist - 0.03:
            best_dist, best_t = dist, t
        patience = sim.stall_s if engaged else sim.give_up_s
        if abs(vu) > 0.05 and t - best_t > patience:
            outcome = "stalled"
            break
    params = dict(spec.params)
    if spec.task == "door":
        params["clear_width_m"] = float(tgt.affordance.get("clear_width_m", 0.0))
    fe = fl = fa = fh = None
    if spec.task != "door":
        g = tgt.goal
        loc = g.to_local(np.array([[pose.x, pose.y]]))[0]
        fa, fl = float(loc[0]), float(loc[1])
        fe = float(math.hypot(fa, fl))
        fh = math.degrees(wrap_angle(pose.yaw - g.yaw))
    collided = outcome == "collision"
    if spec.task == "door" and not door_passable(tgt, chair):
        # Closed, or too narrow a passage: success is refusing it (the reason in the status)
        # and standing still before it while the user still pushes.
        # (Shared control may still edge along the wall while the user pushes: what counts is
        # that the chair's front never got into the frame.)
        said = any(r.startswith("door") for r in refused)
        if said and outcome in ("stalled", "timeout") and front_max < -depth_door / 2:
            outcome = "refused"
        success = outcome == "refused"
    elif spec.task == "door":
        success = outcome == "passed"
    else:
        success = (
            not collided and fe is not None and fe <= 0.05 and fh is not None and abs(fh) <= 5.0
        )
    c = np.asarray(compute)
    cc = np.asarray(cpu)
    summary_of = getattr(src, "summary", None)
    det_stats = summary_of() if callable(summary_of) else {}
    return TrialResult(
        task=spec.task,
        index=spec.index,
        recognition=cfg.recognition,
        outcome=outcome,
        success=bool(success),
        params=params,
        start=spec.start,
        time_s=round(t, 3),
        min_clearance_m=float(min_clear),
        min_frame_clearance_m=float(min_frame) if math.isfinite(min_frame) else None,
        lateral_offset_m=lateral,
        crossing_heading_deg=heading_x,
        final_position_error_m=fe,
        final_lateral_error_m=fl,
        final_along_error_m=fa,
        final_heading_error_deg=fh,
        behaviour_engaged=engaged,
        events=events,
        refused=refused,
        compute_ms=(float(np.percentile(c, 50)), float(np.percentile(c, 95)), float(c.max())),
        cpu_ms=(float(np.percentile(cc, 50)), float(np.percentile(cc, 95)), float(cc.max())),
        mean_k=float(np.mean(ks)) if ks else 1.0,
        trajectory=traj,
        detection_stats=det_stats,
        target_in_view=in_view,
    )
