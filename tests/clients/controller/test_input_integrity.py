"""The chair never drives blind: required depth obstacles, bounded odometry, stamps judged on
the receiver's clock (issue 12, points 2–4)."""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np
import pytest
import zenoh
from wheelchair_perception.clients.controller.config import ControllerConfig
from wheelchair_perception.clients.controller.core import Controller
from wheelchair_perception.clients.controller.node import ControllerNode
from wheelchair_perception.clients.controller.safety import Arrival
from wheelchair_perception.schemas import keys
from wheelchair_perception.schemas.control import ControlMode, Odometry, UserCommand
from wheelchair_perception.schemas.detections import DetectionSet
from wheelchair_perception.schemas.frames import CameraIntrinsics, RgbdFrame
from wheelchair_perception.schemas.wire import encode

from .conftest import T0_NS, Feeder
from .test_node import Probe, _wait, sessions, stop_node  # noqa: F401  (fixture)

HOUR_NS = 3600 * 10**9
# Three points 0.15 m ahead of the chair's front (base frame: x forward, height 0.3 m).
WALL_AHEAD = np.array([[0.0, -0.1, 0.3], [0.0, 0.0, 0.3], [0.0, 0.1, 0.3]])


def _front_x(cfg: ControllerConfig) -> float:
    return cfg.chair.front_m + 0.15


# ----------------------------------------------------------------- required depth obstacles


def test_required_obstacles_never_received_stop_the_chair() -> None:
    f = Feeder()
    f.ctrl = Controller(f.cfg, require_obstacles=True)
    out = None
    for _ in range(20):
        out = f.tick(v=0.8)
    assert out is not None
    assert out.command.v_mps == 0.0 and out.command.mode == ControlMode.STOP
    assert "obstacles" in out.status.stale_inputs
    assert "no depth frame received" in out.status.message


def test_required_obstacles_that_stop_coming_stop_the_chair() -> None:
    f = Feeder()
    f.ctrl = Controller(f.cfg, require_obstacles=True)
    far = np.array([[3.0, 0.0, 0.3]])
    for _ in range(40):
        f.ctrl.on_obstacles(far, f.t_ns + 50_000_000)
        out = f.tick(v=0.5)
    assert out.command.v_mps > 0.0, out.status.message
    f.ctrl.on_unusable_obstacles("frames carry no camera mount: start the capture with --mount")
    for _ in range(15):  # 0.75 s > obstacles_timeout_s
        out = f.tick(v=0.5)
    assert out.command.v_mps == 0.0
    assert "obstacles" in out.status.stale_inputs
    assert "no camera mount" in out.status.message


def test_unrequired_obstacles_keep_the_old_contract(feeder: Feeder) -> None:
    out = None
    for _ in range(20):
        out = feeder.tick(v=0.5)
    assert out is not None and out.command.v_mps > 0.0
    assert out.status.stale_inputs == []


# ----------------------------------------------------------------- odometry bounds and jumps


def _drive_towards_wall(f: Feeder, ticks: int = 30) -> None:
    pts = WALL_AHEAD.copy()
    pts[:, 0] = _front_x(f.cfg)
    for _ in range(ticks):
        f.ctrl.on_obstacles(pts, f.t_ns)
        f.tick(v=0.8)


@pytest.mark.parametrize(
    "bad",
    [
        {"x_m": 1e308},
        {"y_m": -1e300},
        {"yaw_rad": 1e300},
        {"v_mps": 1e9},
        {"omega_radps": -1e9},
        {"x_m": 50.0},  # finite and in bounds, but a 50 m jump in 50 ms
    ],
)
def test_absurd_odometry_is_refused_and_obstacles_stay(bad: dict[str, float]) -> None:
    f = Feeder()
    _drive_towards_wall(f)
    before = f.ctrl.rejected.get("odom", 0)
    fields = {"x_m": 0.0, "y_m": 0.0, "yaw_rad": 0.0} | bad
    out = None
    for _ in range(5):
        f.t_ns += 50_000_000
        f.ctrl.on_odom(Odometry(stamp_ns=f.t_ns, **fields))
        f.ctrl.on_user(UserCommand(stamp_ns=f.t_ns, v_mps=0.8, omega_radps=0.0))
        f.ctrl.on_detections(DetectionSet(seq=0, stamp_ns=f.t_ns))
        out = f.ctrl.step(f.t_ns)
    assert out is not None
    assert f.ctrl.rejected["odom"] == before + 5
    assert f.ctrl.pose.x == 0.0 and f.ctrl.pose.y == 0.0
    # The remembered wall is still in front of the chair: the governor holds the speed to
    # one it can stop from within the 0.15 m (the audit saw 0.80 m/s: the points had vanished).
    assert out.info.n_points == 3, out.info
    assert out.info.governed and out.command.v_mps < 0.2, out.command


def test_refused_odometry_goes_stale_and_stops() -> None:
    f = Feeder()
    for _ in range(10):
        f.tick(v=0.5)
    out = None
    for _ in range(15):
        f.t_ns += 50_000_000
        f.ctrl.on_odom(Odometry(stamp_ns=f.t_ns, x_m=1e308, y_m=0.0, yaw_rad=0.0))
        out = f.tick(v=0.5, odom=False, dt_s=0.0)
    assert out is not None and out.command.v_mps == 0.0
    assert "odom" in out.status.stale_inputs


def test_consistent_jump_is_taken_as_a_rezeroed_odometry() -> None:
    cfg = ControllerConfig()
    f = Feeder(cfg)
    _drive_towards_wall(f, ticks=10)
    assert len(f.ctrl.obstacles) > 0
    accepted_at = None
    for i in range(cfg.odom_reset_after + 2):
        f.t_ns += 50_000_000
        f.ctrl.on_odom(Odometry(stamp_ns=f.t_ns, x_m=500.0 + 0.01 * i, y_m=0.0, yaw_rad=0.0))
        if accepted_at is None and f.ctrl.pose.x > 400:
            accepted_at = i
    assert accepted_at == cfg.odom_reset_after - 1
    assert len(f.ctrl.obstacles) == 0  # remembered in the old frame: dropped


# ----------------------------------------------------------------- freshness on the receiver


def test_clock_jump_backwards_never_blocks_newer_messages() -> None:
    """The sender's and receiver's wall clocks step back 1 h; the monotonic clock does not."""
    cfg = ControllerConfig()
    c = Controller(cfg)
    wall, mono = T0_NS, 1000.0
    out = None
    for i in range(80):
        wall += 50_000_000
        mono += 0.05
        if i == 40:
            wall -= HOUR_NS
        a = Arrival(mono, 0.001)
        c.on_odom(Odometry(stamp_ns=wall, x_m=0.0, y_m=0.0, yaw_rad=0.0), a)
        c.on_user(UserCommand(stamp_ns=wall, v_mps=0.5, omega_radps=0.0), a)
        c.on_detections(DetectionSet(seq=i, stamp_ns=wall), a)
        out = c.step(wall, mono)
        if i > 10:
            assert out.command.v_mps > 0.0, (i, out.status.message)
    assert out is not None and out.status.stale_inputs == []


def test_a_message_old_on_arrival_is_stale() -> None:
    c = Controller(ControllerConfig())
    mono = 50.0
    a_old = Arrival(mono, 2.0)  # arrived now, but stamped 2 s ago
    c.on_user(UserCommand(stamp_ns=T0_NS, v_mps=0.5, omega_radps=0.0), a_old)
    c.on_detections(DetectionSet(seq=0, stamp_ns=T0_NS), Arrival(mono, 0.0))
    out = c.step(T0_NS, mono)
    assert "user" in out.status.stale_inputs


# ----------------------------------------------------------------- through the node (Zenoh)

K = CameraIntrinsics(fx=60.0, fy=60.0, cx=31.5, cy=23.5, width=64, height=48, depth_scale=1000.0)


def _start_node(
    pair: tuple[zenoh.Session, zenoh.Session], **node_args: Any
) -> tuple[ControllerNode, Probe, threading.Event, threading.Thread]:
    """A ControllerNode on the first session, run in a thread until ``stop``; a Probe on the
    second."""
    node_side, test_side = pair
    node = ControllerNode(node_side, ControllerConfig(), **node_args)
    probe = Probe(test_side)
    stop = threading.Event()
    loop = threading.Thread(target=node.run, args=(stop,), daemon=True)
    loop.start()
    return node, probe, stop, loop


def test_node_frames_without_mount_stop_the_chair(
    sessions: tuple[zenoh.Session, zenoh.Session],  # noqa: F811
) -> None:
    """The audit's case: a wall 0.15 m ahead, 0.8 m/s asked, frames carry no mount."""
    cam = sessions[1].declare_publisher(keys.camera_rgbd())
    depth = np.full((48, 64), 150, dtype=np.uint16)
    color = np.zeros((48, 64, 3), dtype=np.uint8)
    node, probe, stop, loop = _start_node(sessions, use_depth=True, depth_stride=4)
    try:
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline:
            probe.send(v=0.8, door=False)
            frame = RgbdFrame.from_arrays(color, depth, K, seq=1, stamp_ns=time.time_ns())
            cam.put(encode(frame))
            time.sleep(0.05)
        assert node.inbox.received.get("depth", 0) > 0
        assert node.bad_messages.get("RgbdFrame.mount", 0) > 0
        assert probe.vel and all(v.v_mps == 0.0 for v in probe.vel[-10:])
        st = probe.status[-1]
        assert st.mode == ControlMode.STOP and "obstacles" in st.stale_inputs
        assert "mount" in st.message
    finally:
        stop_node(stop, loop, node, probe, cam)


def test_node_depth_on_but_no_frames_stops_the_chair(
    sessions: tuple[zenoh.Session, zenoh.Session],  # noqa: F811
) -> None:
    node, probe, stop, loop = _start_node(sessions, use_depth=True)
    try:
        end = time.monotonic() + 2.0
        while time.monotonic() < end:
            probe.send(v=0.8, door=False)
            time.sleep(0.05)
        assert probe.vel and all(v.v_mps == 0.0 for v in probe.vel)
        assert "obstacles" in probe.status[-1].stale_inputs
        assert "no depth frame received" in probe.status[-1].message
    finally:
        stop_node(stop, loop, node, probe)


def test_node_refuses_future_stamps_and_keeps_driving(
    sessions: tuple[zenoh.Session, zenoh.Session],  # noqa: F811
) -> None:
    """After one +1 h DetectionSet and one +1 h odometry, valid 20 Hz inputs still drive."""
    odom = sessions[1].declare_publisher(keys.odom())
    node, probe, stop, loop = _start_node(sessions, use_depth=False)
    try:
        _wait(lambda: len(probe.status) > 0, 5.0, "a first status")
        future = time.time_ns() + HOUR_NS
        probe.det.put(encode(DetectionSet(seq=999, stamp_ns=future)))
        odom.put(encode(Odometry(stamp_ns=future, x_m=0.0, y_m=0.0, yaw_rad=0.0)))
        probe.user.put(encode(UserCommand(stamp_ns=future, v_mps=0.5, omega_radps=0.0)))
        _wait(
            lambda: sum(v for k, v in node.bad_messages.items() if "future_stamp" in k) >= 3,
            5.0,
            "the three future-stamped messages refused",
        )
        n0 = len(probe.vel)
        end = time.monotonic() + 2.5
        while time.monotonic() < end:
            probe.send(v=0.5, door=False)
            odom.put(encode(Odometry(stamp_ns=time.time_ns(), x_m=0.0, y_m=0.0, yaw_rad=0.0)))
            time.sleep(0.05)
        later = probe.vel[n0:]
        moving = [v for v in later if v.v_mps > 0.0]
        # The controller's user/detection timeouts (0.5 s) bound the wait for the first
        # command that moves; after that, the chair is driven.
        assert len(moving) > len(later) // 2, (len(moving), len(later), probe.status[-1])
        assert node.controller.rejected == {}
    finally:
        stop_node(stop, loop, node, probe, odom)
