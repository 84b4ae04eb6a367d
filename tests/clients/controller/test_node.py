"""The controller node over real Zenoh sessions on loopback (explicit endpoints, no scouting)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh
from wheelchair_perception.clients.controller.config import ControllerConfig
from wheelchair_perception.clients.controller.node import ControllerNode
from wheelchair_perception.plumbing.bus import zenoh_config
from wheelchair_perception.schemas import keys
from wheelchair_perception.schemas.control import (
    ControllerStatus,
    ControlMode,
    UserCommand,
    VelocityCommand,
)
from wheelchair_perception.schemas.detections import DetectionSet
from wheelchair_perception.schemas.wire import decode, encode

from .conftest import door_detection, free_port

REPO = Path(__file__).resolve().parents[3]


def _wait(cond, timeout_s: float, what: str) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return
        time.sleep(0.02)
    raise AssertionError(f"timed out waiting for {what}")


@pytest.fixture
def sessions() -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    """(node side listening, test side connecting) on a free loopback port."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    a = zenoh.open(zenoh_config(listen=[endpoint]))
    b = zenoh.open(zenoh_config(connect=[endpoint]))
    try:
        yield a, b
    finally:
        b.close()
        a.close()


class Probe:
    """The test's side: publishes joystick and detections, collects the node's outputs."""

    def __init__(self, session: zenoh.Session) -> None:
        self.vel: list[VelocityCommand] = []
        self.status: list[ControllerStatus] = []
        self.subs = [
            session.declare_subscriber(
                keys.cmd_vel(),
                lambda s: self.vel.append(decode(bytes(s.payload.to_bytes()), VelocityCommand)),
            ),
            session.declare_subscriber(
                keys.controller_status(),
                lambda s: self.status.append(decode(bytes(s.payload.to_bytes()), ControllerStatus)),
            ),
        ]
        self.user = session.declare_publisher(keys.cmd_user())
        self.det = session.declare_publisher(keys.detections())
        self.seq = 0

    def send(self, v: float = 0.4, omega: float = 0.0, door: bool = True) -> None:
        now = time.time_ns()
        self.user.put(encode(UserCommand(stamp_ns=now, v_mps=v, omega_radps=omega)))
        dets = [door_detection(3.0, 1.2)] if door else []
        self.det.put(encode(DetectionSet(seq=self.seq, stamp_ns=now, detections=dets)))
        self.seq += 1

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()
        self.user.undeclare()
        self.det.undeclare()


def stop_node(
    stop: threading.Event, loop: threading.Thread, node: ControllerNode, probe: Probe, *pubs: Any
) -> None:
    """End a node's control loop, close it, the probe and any extra publishers."""
    stop.set()
    loop.join(5.0)
    node.close()
    probe.close()
    for p in pubs:
        p.undeclare()


def test_node_over_zenoh(sessions: tuple[zenoh.Session, zenoh.Session]) -> None:
    node_side, test_side = sessions
    node = ControllerNode(node_side, ControllerConfig(), use_depth=False)
    stop = threading.Event()
    loop = threading.Thread(target=node.run, args=(stop,), daemon=True)
    probe = Probe(test_side)
    loop.start()
    try:
        # Liveliness: the node announces itself.
        _wait(
            lambda: any(
                True
                for _ in test_side.liveliness().get(keys.alive(component="controller"), timeout=0.3)
            ),
            5.0,
            "liveliness token",
        )
        # Before any input: zero velocity, stale inputs named.
        _wait(lambda: len(probe.status) > 0, 5.0, "a first status")
        assert probe.vel[-1].v_mps == 0.0
        assert "user" in probe.status[-1].stale_inputs
        # A malformed payload on the joystick key is counted, not fatal.
        test_side.put(keys.cmd_user(), b"\x93not-msgpack")
        test_side.put(keys.cmd_user(), encode(DetectionSet(seq=0, stamp_ns=0)))  # wrong schema
        deadline = time.monotonic() + 6.0
        while time.monotonic() < deadline:
            probe.send()
            if (
                probe.vel
                and probe.vel[-1].v_mps > 0.05
                and probe.status[-1].mode in (ControlMode.SHARED, ControlMode.DOOR)
            ):
                break
            time.sleep(0.05)
        assert probe.vel[-1].v_mps > 0.05, probe.status[-1]
        assert node.bad_messages.get("UserCommand") == 2
        assert loop.is_alive()
        # Keep pointing at the door: door passing takes over.
        deadline = time.monotonic() + 6.0
        while time.monotonic() < deadline and probe.status[-1].mode != ControlMode.DOOR:
            probe.send()
            time.sleep(0.05)
        assert probe.status[-1].mode == ControlMode.DOOR
        assert probe.status[-1].target_label == "door"
        # Inputs stop: the chair stops within the timeout.
        time.sleep(0.8)
        assert probe.vel[-1].v_mps == 0.0
        assert probe.vel[-1].mode == ControlMode.STOP
    finally:
        stop_node(stop, loop, node, probe)
    assert not loop.is_alive()
    s = node.stats()
    assert s["ticks"] > 20
    assert 0.0 < s["compute_ms_p50"] <= s["compute_ms_max"]  # measured, not asserted


def _node_process(endpoint: str, env: dict[str, str]) -> subprocess.Popen[bytes]:
    """``python -m …controller.node`` listening on ``endpoint``, without depth, output piped."""
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "wheelchair_perception.clients.controller.node",
            "--listen",
            endpoint,
            "--no-depth",
            "--log-level",
            "INFO",
        ],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )


def _reap(proc: subprocess.Popen[bytes]) -> None:
    """Kill the process if it still runs, and wait for it."""
    if proc.poll() is None:
        proc.kill()
        proc.wait()


def test_main_runs_and_stops_on_sigterm() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = _node_process(endpoint, env)
    probe_session = zenoh.open(zenoh_config(connect=[endpoint]))
    try:
        _wait(
            lambda: any(
                True
                for _ in probe_session.liveliness().get(
                    keys.alive(component="controller"), timeout=0.3
                )
            ),
            20.0,
            "the node's token",
        )
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=10)
    finally:
        _reap(proc)
        probe_session.close()
    out = proc.stdout.read().decode() if proc.stdout else ""
    assert rc == 0, out
    assert "event=controller_closed" in out


def test_node_turns_depth_frames_into_obstacles(
    sessions: tuple[zenoh.Session, zenoh.Session],
) -> None:
    import numpy as np
    from wheelchair_perception.schemas.frames import CameraIntrinsics, CameraMount, RgbdFrame

    node_side, test_side = sessions
    node = ControllerNode(node_side, ControllerConfig(), use_depth=True, depth_stride=2)
    stop = threading.Event()
    loop = threading.Thread(target=node.run, args=(stop,), daemon=True)
    probe = Probe(test_side)
    cam = test_side.declare_publisher(keys.camera_rgbd())
    k = CameraIntrinsics(
        fx=60.0, fy=60.0, cx=31.5, cy=23.5, width=64, height=48, depth_scale=1000.0
    )
    mount = CameraMount(height_m=0.8, tilt_deg=0.0, x_m=0.5)
    # A wall 0.9 m ahead of the camera: depth = 0.9 m everywhere (an untilted camera).
    depth = np.full((48, 64), 900, dtype=np.uint16)
    color = np.zeros((48, 64, 3), dtype=np.uint8)
    loop.start()
    try:
        deadline = time.monotonic() + 6.0
        while time.monotonic() < deadline:
            probe.send(v=0.6, door=False)
            cam.put(
                encode(
                    RgbdFrame.from_arrays(
                        color, depth, k, seq=1, stamp_ns=time.time_ns(), mount=mount
                    )
                )
            )
            if (
                node.controller.obstacles_stamp_ns is not None
                and probe.vel
                and probe.status[-1].mode == ControlMode.SHARED
            ):
                break
            time.sleep(0.05)
        time.sleep(0.3)
        probe.send(v=0.6, door=False)
        time.sleep(0.1)
        assert node.controller.obstacles_stamp_ns is not None
        # The wall, 0.9 m from a camera 0.5 m ahead of the axle, is 0.6 m from the chair's
        # front: straight on is unsafe, shared control turns away (the user's weight drops).
        assert probe.status[-1].user_weight < 0.9, probe.status[-1]
        assert abs(probe.vel[-1].omega_radps) > 0.05, probe.vel[-1]
        assert node.bad_messages == {}
    finally:
        stop_node(stop, loop, node, probe, cam)


def test_main_notifies_systemd(tmp_path: Path) -> None:
    """Under a fake systemd: READY=1 once subscribed, WATCHDOG=1 from the loop, STOPPING=1."""
    import socket

    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    path = tmp_path / "notify.sock"
    sock.bind(str(path))
    sock.settimeout(20.0)
    env = {
        **os.environ,
        "PYTHONUNBUFFERED": "1",
        "NOTIFY_SOCKET": str(path),
        "WATCHDOG_USEC": "400000",  # a ping at most every 0.1 s
    }
    env.pop("WATCHDOG_PID", None)
    proc = _node_process(f"tcp/127.0.0.1:{free_port()}", env)
    got: list[str] = []
    try:
        while got.count("WATCHDOG=1") < 3:
            got.extend(sock.recv(4096).decode().splitlines())
        assert "READY=1" in got
        assert got.index("READY=1") < got.index("WATCHDOG=1")
        assert f"MAINPID={proc.pid}" in got
        assert any(g.startswith("STATUS=controlling robot=") for g in got)
        assert "STOPPING=1" not in got
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=10)
    finally:
        _reap(proc)
    out = proc.stdout.read().decode() if proc.stdout else ""
    assert rc == 0, out
    sock.settimeout(2.0)
    rest: list[str] = []
    while True:
        try:
            rest.extend(sock.recv(4096).decode().splitlines())
        except TimeoutError:
            break
    sock.close()
    assert "STOPPING=1" in rest
    assert "READY=1" not in rest  # once only
