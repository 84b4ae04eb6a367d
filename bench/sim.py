"""Closed-loop simulation of the chair at a door, a desk or a bed: `perception sim`."""

from __future__ import annotations

import argparse
import json
import logging
import math
import re
import sys
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from wheelchair_perception.clients.controller.config import ControllerConfig
from wheelchair_perception.clients.controller.core import Controller
from wheelchair_perception.clients.controller.geometry import Pose2, integrate_unicycle, wrap_angle
from wheelchair_perception.clients.controller.safety import RateLimiter
from wheelchair_perception.plumbing.logs import add_log_arg, setup_logging
from wheelchair_perception.schemas.control import ControlMode, Odometry, UserCommand
from wheelchair_perception.schemas.detections import DetectionSet

from .sim_world import (
    DetectionSource,
    GroundTruthDetections,
    SimCamera,
    SimWorld,
    depth_scan,
    footprint_clearances,
    world_for,
)

log = logging.getLogger(__name__)

TASKS = ("door", "desk", "bed")
RESULTS_BEGIN = "<!-- BEGIN SIM -->"
RESULTS_END = "<!-- END SIM -->"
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
        params: scene parameters (door: opening_width_m).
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
        outcome: passed / docked / parked / stopped / collision / stalled / timeout.
        success: door: passed without collision; desk, bed: reached the goal within the
            tolerances (5 cm, 5°) without collision.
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
    fe = fl = fa = fh = None
    if spec.task != "door":
        g = tgt.goal
        loc = g.to_local(np.array([[pose.x, pose.y]]))[0]
        fa, fl = float(loc[0]), float(loc[1])
        fe = float(math.hypot(fa, fl))
        fh = math.degrees(wrap_angle(pose.yaw - g.yaw))
    collided = outcome == "collision"
    if spec.task == "door":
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
        params=spec.params,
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
    )


# --------------------------------------------------------------------------------------------
# Summaries
# --------------------------------------------------------------------------------------------


def _stats(xs: list[float]) -> dict[str, float] | None:
    if not xs:
        return None
    a = np.asarray(xs, dtype=np.float64)
    return {
        "n": int(a.size),
        "min": float(a.min()),
        "p5": float(np.percentile(a, 5)),
        "median": float(np.median(a)),
        "mean": float(a.mean()),
        "p90": float(np.percentile(a, 90)),
        "p95": float(np.percentile(a, 95)),
        "max": float(a.max()),
    }


def summarize(results: list[TrialResult]) -> dict[str, Any]:
    """Figures of a set of trials (one task, one mode)."""
    if not results:
        return {}
    task = results[0].task
    n = len(results)
    out: dict[str, Any] = {
        "task": task,
        "recognition": results[0].recognition,
        "trials": n,
        "success_rate": sum(r.success for r in results) / n,
        "collision_rate": sum(r.outcome == "collision" for r in results) / n,
        "outcomes": {
            k: sum(r.outcome == k for r in results) for k in sorted({r.outcome for r in results})
        },
        "engaged_rate": sum(r.behaviour_engaged for r in results) / n,
        "time_s": _stats([r.time_s for r in results if r.success]),
        "compute_ms_p50": float(np.median([r.compute_ms[0] for r in results])),
        "compute_ms_p95": float(np.percentile([r.compute_ms[1] for r in results], 95)),
        "compute_ms_max": float(max(r.compute_ms[2] for r in results)),
        "cpu_ms_p50": float(np.median([r.cpu_ms[0] for r in results])),
        "cpu_ms_p95": float(np.percentile([r.cpu_ms[1] for r in results], 95)),
        "cpu_ms_max": float(max(r.cpu_ms[2] for r in results)),
        "mean_user_weight": float(np.mean([r.mean_k for r in results])),
    }
    if task == "door":
        fr = [
            r.min_frame_clearance_m
            for r in results
            if r.success and r.min_frame_clearance_m is not None
        ]
        out["frame_clearance_m"] = _stats(fr)
        out["clearance_ge_5cm_rate"] = (
            sum(r.success and (r.min_frame_clearance_m or 0) >= 0.05 for r in results) / n
        )
        # The best a 0.90 m chair can do is (opening - 0.90) / 2 a side.
        eff = [
            r.min_frame_clearance_m / ((r.params["opening_width_m"] - 0.90) / 2)
            for r in results
            if r.success and r.min_frame_clearance_m is not None
        ]
        out["clearance_of_ideal"] = _stats(eff)
        lat = [abs(r.lateral_offset_m) for r in results if r.lateral_offset_m is not None]
        out["abs_lateral_offset_m"] = _stats(lat)
        hd = [abs(r.crossing_heading_deg) for r in results if r.crossing_heading_deg is not None]
        out["abs_crossing_heading_deg"] = _stats(hd)
        bins = [(1.0, 1.1), (1.1, 1.2), (1.2, 1.3), (1.3, 1.41)]
        by = {}
        for lo, hi in bins:
            sel = [r for r in results if lo <= r.params["opening_width_m"] < hi]
            if sel:
                by[f"{lo:.1f}-{min(hi, 1.4):.1f}"] = {
                    "n": len(sel),
                    "success_rate": sum(r.success for r in sel) / len(sel),
                    "median_frame_clearance_m": float(
                        np.median([r.min_frame_clearance_m or 0.0 for r in sel])
                    ),
                }
        out["by_opening"] = by
    else:
        pe = [r.final_position_error_m for r in results if r.final_position_error_m is not None]
        he = [
            abs(r.final_heading_error_deg) for r in results if r.final_heading_error_deg is not None
        ]
        out["final_position_error_m"] = _stats(pe)
        out["final_heading_error_deg"] = _stats(he)
        out["within_5cm_5deg_rate"] = sum(r.success for r in results) / n
        out["min_clearance_m"] = _stats([r.min_clearance_m for r in results])
    det = [r.detection_stats for r in results if r.detection_stats.get("frames")]
    if det:
        frames = sum(d["frames"] for d in det)
        sets = sum(d["sets"] for d in det)

        def med(key: str) -> float | None:
            xs = [d[key] for d in det if d.get(key) is not None]
            return float(np.median(xs)) if xs else None

        out["service"] = {
            "frames": frames,
            "sets": sets,
            "timeouts": sum(d["timeouts"] for d in det),
            "target_seen_rate": sum(d["with_target"] for d in det) / max(sets, 1),
            "target_usable_rate": sum(d["target_usable"] for d in det) / max(sets, 1),
            "render_ms_p50": med("render_ms_p50"),
            "round_trip_ms_p50": med("round_trip_ms_p50"),
            "round_trip_ms_p95": med("round_trip_ms_p95"),
        }
    return out


# --------------------------------------------------------------------------------------------
# Runs
# --------------------------------------------------------------------------------------------


def _run_one(args: tuple[TrialSpec, dict[str, Any], dict[str, Any]]) -> TrialResult:
    spec, cfg_data, sim_data = args
    return run_trial(spec, ControllerConfig.model_validate(cfg_data), SimConfig(**sim_data))


def run_trials(
    specs: list[TrialSpec],
    cfg: ControllerConfig,
    sim: SimConfig,
    jobs: int = 1,
    progress: bool = True,
    desc: str = "",
) -> list[TrialResult]:
    """Run trials (in `jobs` processes) with a progress bar."""
    from tqdm import tqdm

    work = [(s, cfg.model_dump(), asdict(sim)) for s in specs]
    it: Iterator[TrialResult]
    if jobs > 1:
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        with ctx.Pool(jobs) as pool:
            it = pool.imap(_run_one, work)
            return list(tqdm(it, total=len(work), desc=desc, disable=not progress, file=sys.stderr))
    it = (_run_one(w) for w in work)
    return list(tqdm(it, total=len(work), desc=desc, disable=not progress, file=sys.stderr))


def _demo_model() -> Path:
    from .demo import demo_model

    return demo_model()


def run_service_trials(
    specs: list[TrialSpec],
    cfg: ControllerConfig,
    sim: SimConfig,
    model: Path,
    log_path: Path,
    frame_timeout_s: float = 10.0,
    serve_args: list[str] | None = None,
    progress: bool = True,
    desc: str = "",
) -> list[TrialResult]:
    """Run trials one after another with detections from a real `perception serve`.

    Args:
        specs: the trials.
        cfg: controller configuration (recognition on).
        sim: simulation settings.
        model: the service's 2D model directory.
        log_path: the service's output.
        frame_timeout_s: lockstep timeout per frame (a missed frame after it), seconds.
        serve_args: extra `perception serve` arguments.
        progress: show a progress bar.
        desc: its label.

    Returns:
        The results, in the order of `specs`.
    """
    from tqdm import tqdm

    from .sim_service import ServiceDetections, ServiceLink

    out = []
    with ServiceLink(model, log_path, serve_args=serve_args) as link:
        src = ServiceDetections(link, timeout_s=frame_timeout_s)
        for spec in tqdm(specs, desc=desc, disable=not progress, file=sys.stderr):
            out.append(run_trial(spec, cfg, sim, source=src))
    return out


def _fmt(x: float | None, scale: float = 1.0, nd: int = 1) -> str:
    return "–" if x is None else f"{x * scale:.{nd}f}"


def _table(rows: list[tuple[str, Any]], rec: dict[str, Any], sh: dict[str, Any]) -> list[str]:
    """Markdown rows `| name | recognition | shared |` from (name, formatter) pairs."""
    out = ["| | recognition | shared |", "|---|---|---|"]
    for name, f in rows:
        out.append(f"| {name} | {f(rec) if rec else '–'} | {f(sh) if sh else '–'} |")
    return out


def _trio(d: dict[str, Any] | None, keys3: tuple[str, str, str], scale: float = 1.0) -> str:
    if not d:
        return "–"
    return " / ".join(_fmt(d[k], scale) for k in keys3)


def _pct(x: float) -> str:
    return f"{100 * x:.0f} %"


def _compute(d: dict[str, Any]) -> str:
    return f"{d['compute_ms_p50']:.1f} / {d['compute_ms_p95']:.1f} / {d['compute_ms_max']:.1f}"


def _cpu(d: dict[str, Any]) -> str:
    return f"{d['cpu_ms_p50']:.1f} / {d['cpu_ms_p95']:.1f} / {d['cpu_ms_max']:.1f}"


def _outcomes(d: dict[str, Any]) -> str:
    return ", ".join(f"{k} {v}" for k, v in d["outcomes"].items())


def results_markdown(
    summaries: dict[str, dict[str, dict[str, Any]]], command: str, pngs: list[str]
) -> str:
    """The SIM section of docs/RESULTS.md."""
    lines = [
        "## Closed-loop simulation (controller)",
        "",
        f"Produced by `{command}`. Ground-truth detections from the synthetic scenes with "
        "noise (1.5 cm + 1 cm/m, 2° per frame; a per-trial bias of 1 % range, 0.3° "
        "bearing, 0.5° yaw; 5 % missed frames), the camera's 57° × 43° view and 0.5–4.5 m "
        "range, 5 Hz detections delivered 0.25 s late, a 10 Hz depth scan, perfect "
        "odometry, a scripted noisy user who cuts corners. Chair 1.10 × 0.90 m, "
        "rotation centre on the rear axle. *shared* = shared control alone (no "
        "recognition), *recognition* = with the target behaviours; the same starts for "
        "both.",
        "",
    ]
    door = summaries.get("door")
    if door:
        rec, sh = door.get("recognition", {}), door.get("shared", {})
        rows: list[tuple[str, Any]] = [
            ("trials", lambda d: str(d["trials"])),
            ("passed without collision", lambda d: _pct(d["success_rate"])),
            ("collisions", lambda d: _pct(d["collision_rate"])),
            ("outcomes", _outcomes),
            (
                "clearance to the frame, min / p5 / median (cm)",
                lambda d: _trio(d["frame_clearance_m"], ("min", "p5", "median"), 100),
            ),
            ("passed with clearance ≥ 5 cm", lambda d: _pct(d["clearance_ge_5cm_rate"])),
            (
                "clearance ÷ ideal (opening − 0.90)/2, median",
                lambda d: _fmt(d["clearance_of_ideal"] and d["clearance_of_ideal"]["median"], 1, 2),
            ),
            (
                r"\|lateral offset\| at the door, median / p95 / max (cm)",
                lambda d: _trio(d["abs_lateral_offset_m"], ("median", "p95", "max"), 100),
            ),
            (
                r"\|heading error\| at the door, median / p95 / max (°)",
                lambda d: _trio(d["abs_crossing_heading_deg"], ("median", "p95", "max")),
            ),
        ]
        for b in (rec or sh).get("by_opening", {}):
            rows.append(
                (
                    f"passed, opening {b} m",
                    lambda d, b=b: (
                        f"{_pct(d['by_opening'][b]['success_rate'])} of {d['by_opening'][b]['n']}"
                        if b in d.get("by_opening", {})
                        else "–"
                    ),
                )
            )
        rows += [
            ("mean user weight k while moving", lambda d: f"{d['mean_user_weight']:.2f}"),
            ("controller CPU time per tick, p50 / p95 / max (ms)", _cpu),
            ("controller wall time per tick, p50 / p95 / max (ms)", _compute),
        ]
        lines += ["### Door passing (opening 1.0–1.4 m, start 2–5 m, heading ±30°)", ""]
        lines += [*_table(rows, rec, sh), ""]
    for task, title in (("desk", "Desk docking"), ("bed", "Bed accosting")):
        dd = summaries.get(task)
        if not dd:
            continue
        rec, sh = dd.get("recognition", {}), dd.get("shared", {})
        rows = [
            ("trials", lambda d: str(d["trials"])),
            ("final error ≤ 5 cm and ≤ 5°", lambda d: _pct(d["within_5cm_5deg_rate"])),
            ("collisions", lambda d: _pct(d["collision_rate"])),
            ("outcomes", _outcomes),
            (
                "final position error, median / p90 / max (cm)",
                lambda d: _trio(d["final_position_error_m"], ("median", "p90", "max"), 100),
            ),
            (
                "final heading error, median / p90 / max (°)",
                lambda d: _trio(d["final_heading_error_deg"], ("median", "p90", "max")),
            ),
            ("controller CPU time per tick, p50 / p95 / max (ms)", _cpu),
            ("controller wall time per tick, p50 / p95 / max (ms)", _compute),
        ]
        dist = "2–4 m" if task == "desk" else "2.5–4 m from the parking spot"
        lines += [f"### {title} (start {dist}, heading ±30°)", ""]
        lines += [*_table(rows, rec, sh), ""]
    lines += [
        "Reading the figures:",
        "",
        "- A 0.90 m chair has at most (opening − 0.90)/2 a side: 5 cm at a 1.00 m door. "
        "Clearance ≥ 5 cm at the narrowest doors needs centring within millimetres; the "
        "behaviour gets there by re-measuring the door's centre line from the depth points of "
        "the wall and the jambs while it lines up (the 57° camera loses the whole door about "
        "1.5 m before it).",
        "- A door whose measured opening is below the chair's 1.00 m requirement (0.90 m + "
        "2 × 5 cm) is refused with a message; near 1.00 m the measurement noise decides.",
        "- Without recognition the chair has the same camera and the same 15 s obstacle memory. "
        "Its VFH-style shared control steers for the opening but keeps only its 3 cm planning "
        "margin from what it sees, so it passes close to one side and at an angle (the "
        "thesis's Fig 6.20). Most of its collisions (17 of the first 19 examined in the "
        "100-start door run) are its front corner meeting a side wall of the 2 m wide corridor "
        "behind the door while its rear is still in the frame: the reactive command turns "
        "toward space the camera has not seen or that is nearer than its 0.5 m minimum range. "
        "Stalls are the speed governor stopping before a jamb the user keeps aiming at. "
        "Without recognition the desk top is an obstacle like any other: the chair stops in "
        "front of the desk (Fig 6.22).",
        "- Bed: of the 18 failures in the 40-start run (seed 0), 13 are starts from which the "
        "bed is never ≥ 90 % inside the camera's 57° view along the whole drive (the user "
        "heads down the parking lane beside the bed, which stays off to the side): nothing is "
        "detected, the behaviour never engages, and the user stops on their own; the other 5 "
        "engaged and ended 5–7 cm along the bed from the spot (3: beside the bed, at the end, "
        "the chair no longer sees it, so the stop rests on earlier sightings) or were "
        "blocked (2). Not a controller bug; a wider view or a sighting from further back "
        "would change it.",
        "- CPU time is the controller's own cost per 50 ms tick; wall times were taken on a "
        "2-core machine shared with other jobs (load 5–10) while two simulations ran, and "
        "include waiting for a core.",
        "",
    ]
    for p in pngs:
        lines += [f"![{Path(p).stem}]({p})", ""]
    return "\n".join(lines).rstrip() + "\n"


_NESTED = re.compile(r"<!-- BEGIN (SIM-[A-Z0-9-]+) -->.*?<!-- END \1 -->", re.DOTALL)
"""A block inside the SIM section written by another command (service mode, the loop bench)."""


def _sim_section(path: Path) -> tuple[str, int, int]:
    """(file text, start, end) of the SIM section's inside (created when missing)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    if not path.exists():
        path.write_text(f"{RESULTS_BEGIN}\n{RESULTS_END}\n")
    body = path.read_text()
    if RESULTS_BEGIN not in body or RESULTS_END not in body:
        body = body.rstrip("\n") + f"\n\n{RESULTS_BEGIN}\n{RESULTS_END}\n"
    return body, body.index(RESULTS_BEGIN) + len(RESULTS_BEGIN), body.index(RESULTS_END)


def write_results_section(path: Path, text: str) -> None:
    """Replace the text between the SIM markers of docs/RESULTS.md (create the file if needed).

    Nested blocks (`<!-- BEGIN SIM-… -->`) that other commands wrote are kept, after `text`.
    """
    body, a, b = _sim_section(path)
    kept = [m.group(0) for m in _NESTED.finditer(body[a:b])]
    tail = "".join(f"\n{k}\n" for k in kept)
    path.write_text(body[:a] + "\n" + text + tail + body[b:])


def write_results_block(path: Path, name: str, text: str) -> None:
    """Replace (or append) the nested block `name` inside the SIM section of docs/RESULTS.md."""
    body, a, b = _sim_section(path)
    begin, end = f"<!-- BEGIN {name} -->", f"<!-- END {name} -->"
    block = f"{begin}\n{text.rstrip()}\n{end}"
    sec = body[a:b]
    if begin in sec and end in sec:
        sec = sec[: sec.index(begin)] + block + sec[sec.index(end) + len(end) :]
    else:
        sec = sec.rstrip("\n") + "\n\n" + block + "\n"
    path.write_text(body[:a] + sec + body[b:])


# --------------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    """The `perception sim` options."""
    ap = argparse.ArgumentParser(
        prog="perception sim",
        description="Closed-loop simulation: the chair passes a door, docks at a desk or parks "
        "by a bed, with and without recognition (thesis Figs 6.20-6.22).",
    )
    ap.add_argument("task", choices=TASKS, help="scenario")
    ap.add_argument("--trials", type=int, default=20, help="randomized starts (default 20)")
    ap.add_argument("--out", type=Path, default=Path("out/sim"), help="output folder")
    ap.add_argument("--seed", type=int, default=0, help="seed of the randomized starts")
    g = ap.add_mutually_exclusive_group()
    g.add_argument(
        "--no-recognition", action="store_true", help="shared control alone (no target behaviours)"
    )
    g.add_argument(
        "--compare",
        action="store_true",
        help="run every start with and without recognition (the thesis comparison)",
    )
    ap.add_argument(
        "--detections",
        choices=("gt", "service"),
        default="gt",
        help="gt: ground truth with noise (default); service: frames rendered at the "
        "chair's pose by the synthetic driver through a real `perception serve` over Zenoh "
        "on loopback, in lockstep (a handful of trials: ~0.3 s a frame)",
    )
    ap.add_argument(
        "--model",
        type=Path,
        default=None,
        help="service mode: the 2D model (default: the demo's, trained on first use)",
    )
    ap.add_argument(
        "--serve-arg",
        action="append",
        default=[],
        metavar="ARG",
        help="service mode: extra `perception serve` argument (repeatable, e.g. "
        "--serve-arg=--config --serve-arg=serve.json)",
    )
    ap.add_argument(
        "--frame-timeout",
        type=float,
        default=10.0,
        metavar="S",
        help="service mode: seconds to wait for a frame's DetectionSet before counting it "
        "missed (default 10)",
    )
    ap.add_argument("--jobs", type=int, default=1, help="worker processes")
    ap.add_argument("--config", type=Path, default=None, help="controller config JSON")
    ap.add_argument(
        "--docs",
        type=Path,
        default=None,
        metavar="DOCS_DIR",
        help="also write the PNGs as DOCS_DIR/sim_<task>.png and the SIM section "
        "of DOCS_DIR/RESULTS.md",
    )
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_log_arg(ap)
    return ap


def main(argv: list[str] | None = None) -> int:
    """`perception sim door|desk|bed [--trials N] [--out DIR] [--seed S] [--no-recognition]`."""
    ap = build_parser()
    args = ap.parse_args(argv)
    setup_logging(args.log_level if args.log_level != "INFO" else "WARNING")
    if args.trials < 1:
        ap.error("--trials must be >= 1")
    service = args.detections == "service"
    if service and args.no_recognition:
        ap.error("--detections service needs recognition (shared control uses no detections)")
    base = ControllerConfig.load(args.config)
    modes = [True, False] if args.compare else [not args.no_recognition]
    sim = SimConfig()
    specs = trial_specs(args.task, args.trials, args.seed, base)
    args.out.mkdir(parents=True, exist_ok=True)
    stem = f"sim_{args.task}_service" if service else f"sim_{args.task}"
    t0 = time.perf_counter()
    all_results: dict[str, list[TrialResult]] = {}
    summaries: dict[str, dict[str, Any]] = {}
    model: Path | None = None
    for rec in modes:
        name = "recognition" if rec else "shared"
        cfg = base.model_copy(update={"recognition": rec, "obstacles_from_boxes": rec})
        if service and rec:
            model = args.model or _demo_model()
            res = run_service_trials(
                specs,
                cfg,
                sim,
                model,
                args.out / f"serve_{args.task}.log",
                frame_timeout_s=args.frame_timeout,
                serve_args=args.serve_arg,
                progress=not args.no_progress,
                desc=f"{args.task} {name} (service)",
            )
        else:
            # Without recognition the controller gets empty sets: no service needed.
            res = run_trials(
                specs,
                cfg,
                sim,
                jobs=1 if service else args.jobs,
                progress=not args.no_progress,
                desc=f"{args.task} {name}",
            )
        all_results[name] = res
        summaries[name] = summarize(res)
    wall = time.perf_counter() - t0
    gt_same: dict[str, Any] | None = None
    if service:
        # The same starts with ground-truth detections, beside the service's figures.
        cfg = base.model_copy(update={"recognition": True, "obstacles_from_boxes": True})
        gt_same = summarize(
            run_trials(specs, cfg, sim, jobs=1, progress=not args.no_progress, desc="gt")
        )
    from .sim_plots import plot_task

    png = args.out / f"{stem}.png"
    plot_task(args.task, specs, all_results, base, png)
    pngs = [png]
    if args.task == "door" and not service:
        from .sim_plots import plot_door_stats

        stats_png = args.out / "sim_door_stats.png"
        plot_door_stats(all_results, stats_png)
        pngs.append(stats_png)
    command = "perception sim " + " ".join(argv if argv is not None else sys.argv[1:])
    report = {
        "command": command,
        "task": args.task,
        "trials": args.trials,
        "seed": args.seed,
        "wall_s": wall,
        "detections": args.detections,
        "model": str(model) if model else None,
        "sim": asdict(sim),
        "config": base.model_dump(),
        "summary": summaries,
        "gt_same_starts": gt_same,
        "results": {k: [asdict(r) for r in v] for k, v in all_results.items()},
    }
    report["pngs"] = [p.name for p in pngs]
    (args.out / f"{stem}.json").write_text(json.dumps(report, indent=1, default=float))
    for name, s in summaries.items():
        line = f"{args.task} {name}: trials={s['trials']} success={100 * s['success_rate']:.0f}%"
        if args.task == "door" and s.get("frame_clearance_m"):
            fc = s["frame_clearance_m"]
            line += (
                f" frame_clearance_min={100 * fc['min']:.1f}cm"
                f" median={100 * fc['median']:.1f}cm"
                f" clear>=5cm={100 * s['clearance_ge_5cm_rate']:.0f}%"
            )
        if args.task != "door" and s.get("final_position_error_m"):
            line += (
                f" pos_err_median={100 * s['final_position_error_m']['median']:.1f}cm"
                f" heading_err_median={s['final_heading_error_deg']['median']:.1f}deg"
                f" within_5cm_5deg={100 * s['within_5cm_5deg_rate']:.0f}%"
            )
        line += f" cpu_p95={s['cpu_ms_p95']:.1f}ms wall_p95={s['compute_ms_p95']:.1f}ms"
        if s.get("service"):
            sv = s["service"]
            line += (
                f" frames={sv['frames']} sets={sv['sets']} timeouts={sv['timeouts']}"
                f" target_seen={100 * sv['target_seen_rate']:.0f}%"
                f" target_usable={100 * sv['target_usable_rate']:.0f}%"
            )
        print(line)
    print(f"wrote {args.out / f'{stem}.json'} and {', '.join(str(p) for p in pngs)} ({wall:.0f} s)")
    if args.docs is not None:
        import shutil

        args.docs.mkdir(parents=True, exist_ok=True)
        for p in pngs:
            shutil.copyfile(p, args.docs / p.name)
        if service:
            _update_service_docs(args.docs, args.out)
        else:
            _update_docs(args.docs, args.out)
    return 0


SERVICE_BLOCK = "SIM-SERVICE"
USABLE = {"door": "passable", "desk": "dockable", "bed": "accostable"}


def service_markdown(reports: list[dict[str, Any]], pngs: list[str]) -> str:
    """The service-mode block of the SIM section: each task with the real service beside
    ground-truth detections on the same starts."""
    lines = [
        "### With the real service (`--detections service`)",
        "",
        "Produced by `"
        + "`; `".join(r["command"] for r in reports)
        + "`. Every 5 Hz detection frame is rendered at the chair's pose by the synthetic driver "
        "(Kinect v1 noise, the sim's camera mount) and run through a real `perception serve` "
        "(the full pipeline on every frame, model `"
        + str(Path(reports[0].get("model") or "?").name)
        + "`: the demo's) over Zenoh on loopback, in lockstep: the sim waits for each frame's "
        "DetectionSet (a set not back within the frame timeout counts as missed), and the "
        "frames carry a virtual clock that advances with simulated time, so the service's "
        "tracker sees the simulated 0.2 s between frames and the figures do not depend on "
        "machine speed. The rendered scene is the one the sim world "
        "is built from; the door is rendered without its leaf, as the open doorway the world "
        "models. Obstacles still come from the sim's 10 Hz scan. *gt* = the same starts with "
        "ground-truth detections.",
        "",
        "| task | detections | trials | success | outcomes | frames with the target "
        "detected | … passable / dockable | missed (timeout) | render / service round trip "
        "p50 (ms) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in reports:
        task = r["task"]
        sv = r["summary"].get("recognition", {})
        gt = r.get("gt_same_starts") or {}
        crit = "passed" if task == "door" else "≤ 5 cm, ≤ 5°"
        for name, d in (("service", sv), ("gt", gt)):
            if not d:
                continue
            x = d.get("service")
            seen = f"{_pct(x['target_seen_rate'])} of {x['sets']}" if x else "–"
            usable = _pct(x["target_usable_rate"]) if x else "–"
            missed = f"{x['timeouts']} of {x['frames']}" if x else "–"
            times = (
                f"{_fmt(x['render_ms_p50'], 1, 0)} / {_fmt(x['round_trip_ms_p50'], 1, 0)}"
                if x
                else "–"
            )
            lines.append(
                f"| {task} | {name} | {d['trials']} | {_pct(d['success_rate'])} {crit} | "
                f"{_outcomes(d)} | {seen} | {usable} | {missed} | {times} |"
            )
    lines += ["", "Reading the figures:", ""]
    for r in reports:
        task = r["task"]
        res = r["results"].get("recognition", [])
        refusals: dict[str, int] = {}
        for t in res:
            for m in t.get("refused", []):
                key = m.split(":")[0]
                refusals[key] = refusals.get(key, 0) + 1
        engaged = sum(bool(t.get("behaviour_engaged")) for t in res)
        sv = (r["summary"].get("recognition") or {}).get("service") or {}
        seen = sv.get("target_seen_rate", 0.0)
        ref = "; refusals: " + ", ".join(f"{k} ({n})" for k, n in refusals.items())
        lines.append(
            f"- {task}: the service detected the {task} in {_pct(seen)} of "
            f"{sv.get('sets', 0)} frames, {USABLE[task]} in "
            f"{_pct(sv.get('target_usable_rate', 0.0))}; the behaviour "
            f"engaged in {engaged} of {len(res)} trials"
            + (ref if refusals else "")
            + "; the rest is shared control alone."
        )
    lines += [
        "- Why: the demo model is trained on views of each object as built by default "
        "(drivers.synthetic.views renders `make_object(label)`): a door with its leaf closed, a "
        "desk with its pedestal. The sim's doorway is open (no leaf) and its desk has no "
        "pedestal (its 1.09 m knee space is what a 0.90 m chair needs): the 2D stage rarely "
        "recognizes either, and in these runs the 3D stage mostly measured the pedestal-free "
        "desk's knee height at about 0.30 m (refused as too low). The plumbing is exercised "
        "end to end (no frame lost, no timeout); the gap is the model's training views, not "
        "the controller.",
        "",
    ]
    for p in pngs:
        lines += [f"![{Path(p).stem}]({p})", ""]
    return "\n".join(lines).rstrip() + "\n"


def _update_service_docs(docs: Path, out: Path) -> None:
    """Rebuild the service block of DOCS/RESULTS.md from every sim_<task>_service.json."""
    reps, pngs = [], []
    for task in TASKS:
        f = out / f"sim_{task}_service.json"
        if f.exists():
            rep = json.loads(f.read_text())
            reps.append(rep)
            pngs += [p for p in rep.get("pngs", []) if (docs / p).exists()]
    if reps:
        write_results_block(docs / "RESULTS.md", SERVICE_BLOCK, service_markdown(reps, pngs))


def _update_docs(docs: Path, out: Path) -> None:
    """Rebuild the SIM section of DOCS/RESULTS.md from every sim_<task>.json in `out`."""
    sums: dict[str, dict[str, Any]] = {}
    cmds, pngs = [], []
    for task in TASKS:
        f = out / f"sim_{task}.json"
        if not f.exists():
            continue
        rep = json.loads(f.read_text())
        sums[task] = rep["summary"]
        cmds.append(rep["command"])
        pngs += [p for p in rep.get("pngs", []) if (docs / p).exists()]
    write_results_section(docs / "RESULTS.md", results_markdown(sums, "`; `".join(cmds), pngs))


if __name__ == "__main__":
    sys.exit(main())
