"""The secure LAN: certificates, a TLS router with mutual authentication and access control."""

from __future__ import annotations

import json
import os
import re
import signal
import stat
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh
from wheelchair_perception.schemas import keys
from wheelchair_perception.service import certs

from tests.helpers import REPO, free_port, stop, wait_for

pytestmark = pytest.mark.skipif(
    __import__("shutil").which("openssl") is None, reason="the openssl command is not installed"
)

# Every node of the secure topology but the router, and one the CA never issued for.
CLIENT_NODES = (*(n for n in certs.DEFAULT_NODES if n != certs.ROUTER), "stranger")

SETTLE_S = 0.4  # declarations reach the router and come back


class Router:
    """``perception router`` as a child process, with the certificates of a throwaway CA."""

    def __init__(self, certs_dir: Path, port: int) -> None:
        self.certs = certs_dir
        self.endpoint = f"tls/127.0.0.1:{port}"
        self.log = certs_dir.parent / f"router-{port}.log"
        self.proc: subprocess.Popen[bytes] | None = None
        self._log_from = 0

    def start(self) -> Router:
        self._log_from = self.log.stat().st_size if self.log.exists() else 0
        with open(self.log, "ab") as out:
            self.proc = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "wheelchair_perception.cli",
                    "router",
                    "--zenoh-config",
                    str(self.certs / "zenoh-router.json5"),
                    "--log-level",
                    "INFO",
                ],
                cwd=REPO,
                stdout=out,
                stderr=subprocess.STDOUT,
                env={**os.environ, "PYTHONUNBUFFERED": "1"},
            )
        wait_for(self._ready, 30, "the router to be ready")
        return self

    def _ready(self) -> bool:
        assert self.proc is not None and self.proc.poll() is None, self.log.read_text()[-2000:]
        return "event=router_ready" in self.log.read_text()[self._log_from :]

    def stop(self) -> None:
        if self.proc is not None:
            assert stop(self.proc, signal.SIGTERM) == 0, self.log.read_text()[-2000:]
            self.proc = None


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """A good CA with every node, a rogue CA with the same node names, one router port."""
    port = free_port()
    root = tmp_path_factory.mktemp("pki")
    endpoint = f"tls/127.0.0.1:{port}"
    good = root / "good"
    # "stranger": a valid certificate of the good CA whose name no policy knows.
    certs.init(good, [*certs.DEFAULT_NODES, "stranger"], days=2, router=endpoint, listen=endpoint)
    rogue = root / "rogue"
    certs.init(rogue, ["capture"], days=2, router=endpoint, listen=endpoint)
    return {"good": good, "rogue": rogue, "port": port, "endpoint": endpoint}


@pytest.fixture(scope="module")
def router(pki: dict[str, Any]) -> Iterator[Router]:
    r = Router(pki["good"], pki["port"]).start()
    try:
        yield r
    finally:
        r.stop()


def node_config(certs_dir: Path, node: str, *, timeout_ms: int = 2000) -> zenoh.Config:
    """A node's generated client config that gives up after ``timeout_ms``."""
    conf = zenoh.Config.from_file(str(certs_dir / f"zenoh-{node}.json5"))
    conf.insert_json5("connect/timeout_ms", str(timeout_ms))
    conf.insert_json5("connect/exit_on_failure", "true")
    return conf


def bare_tls_config(
    ca: Path, endpoint: str, *, cert: tuple[Path, Path] | None = None, mode: str = "client"
) -> zenoh.Config:
    """A TLS config that trusts ``ca`` and presents ``cert`` (or no certificate at all)."""
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(ca)))
    conf.insert_json5("transport/link/tls/enable_mtls", "true")
    if cert is not None:
        conf.insert_json5("transport/link/tls/connect_certificate", json.dumps(str(cert[0])))
        conf.insert_json5("transport/link/tls/connect_private_key", json.dumps(str(cert[1])))
    if mode == "client":
        conf.insert_json5("connect/timeout_ms", "1000")
        conf.insert_json5("connect/exit_on_failure", "true")
    else:  # a peer does not fail to open: it keeps trying in the background
        conf.insert_json5("connect/timeout_ms", "0")
        conf.insert_json5("connect/exit_on_failure", "false")
        conf.insert_json5("listen/endpoints", "[]")
    return conf


class Inbox:
    """A subscriber that keeps what it receives."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self.items: list[bytes] = []
        self.lock = threading.Lock()
        self.sub = session.declare_subscriber(key, self._on)

    def _on(self, sample: Any) -> None:
        with self.lock:
            self.items.append(bytes(sample.payload.to_bytes()))

    def got(self) -> list[bytes]:
        with self.lock:
            return list(self.items)


def _publish(sessions: dict[str, zenoh.Session], key: str, n: int = 5) -> None:
    """Each named session publishes ``n`` samples ``<name>-<i>`` on ``key``."""
    pubs = {name: s.declare_publisher(key) for name, s in sessions.items()}
    time.sleep(SETTLE_S)
    for i in range(n):
        for name, pub in pubs.items():
            pub.put(f"{name}-{i}".encode())
    time.sleep(SETTLE_S)
    for pub in pubs.values():
        pub.undeclare()


# ----------------------------------------------------------------------------- certificates


def test_certs_init_writes_private_keys_and_configs(pki: dict[str, Any]) -> None:
    good: Path = pki["good"]
    assert stat.S_IMODE(good.stat().st_mode) == 0o700
    for node in certs.DEFAULT_NODES:
        key, cert = good / f"{node}.key", good / f"{node}.pem"
        assert stat.S_IMODE(key.stat().st_mode) == 0o600, key
        text = subprocess.run(
            ["openssl", "x509", "-in", str(cert), "-noout", "-text"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout
        assert f"Subject: CN = {node}" in text
        assert f"DNS:{node}" in text
        server = node == certs.ROUTER
        assert ("TLS Web Server Authentication" in text) is server, node
        assert ("IP Address:127.0.0.1" in text) is server, node
        assert "TLS Web Client Authentication" in text
        ok = subprocess.run(
            ["openssl", "verify", "-CAfile", str(good / "ca.pem"), str(cert)],
            capture_output=True,
            text=True,
        )
        assert ok.returncode == 0, ok.stderr
        conf_text = (good / f"zenoh-{node}.json5").read_text()
        assert not re.search(r"@[A-Z]+@", conf_text), node
        assert str(good.resolve()) in conf_text
        zenoh.Config.from_file(str(good / f"zenoh-{node}.json5"))  # parses
    assert stat.S_IMODE((good / "ca.key").stat().st_mode) == 0o600
    # The rogue CA's certificates do not verify against the good CA.
    bad = subprocess.run(
        ["openssl", "verify", "-CAfile", str(good / "ca.pem"), str(pki["rogue"] / "capture.pem")],
        capture_output=True,
        text=True,
    )
    assert bad.returncode != 0


def test_certs_init_is_idempotent_and_completes(tmp_path: Path) -> None:
    d = tmp_path / "c"
    assert (
        certs.main(["init", str(d), "--nodes", "capture", "--days", "3", "--log-level", "WARNING"])
        == 0
    )
    ca, cap = (d / "ca.pem").read_bytes(), (d / "capture.pem").read_bytes()
    assert (
        certs.main(["init", str(d), "--nodes", "capture,dashboard", "--log-level", "WARNING"]) == 0
    )
    assert (d / "ca.pem").read_bytes() == ca and (d / "capture.pem").read_bytes() == cap
    assert (d / "dashboard.pem").exists() and (d / "router.pem").exists()
    assert (
        certs.main(["init", str(d), "--nodes", "capture", "--force", "--log-level", "WARNING"]) == 0
    )
    assert (d / "ca.pem").read_bytes() == ca and (d / "capture.pem").read_bytes() != cap
    assert certs.main(["init", str(d), "--nodes", "Bad/Name", "--log-level", "WARNING"]) == 2
    assert certs.main(["show", str(d), "--log-level", "WARNING"]) == 0


def test_certs_bind_a_directory_to_one_robot(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The CA names its robot, the router's rules name only its keys, another robot is refused."""
    assert certs.DEFAULT_ROBOT == keys.DEFAULT_ROBOT
    d = tmp_path / "c"
    quiet = ["--log-level", "WARNING"]
    assert certs.main(["init", str(d), "--nodes", "capture", "--robot", "chair-2", *quiet]) == 0
    assert certs.subject_cn(d / "ca.pem") == "wheelchair-ca-chair-2"
    assert certs.ca_robot(d) == "chair-2"
    acl = json.loads(
        zenoh.Config.from_file(str(d / "zenoh-router.json5")).get_json("access_control")
    )
    key_exprs = [k for rule in acl["rules"] for k in rule["key_exprs"]]
    assert key_exprs and all(k.startswith("wheelchair/chair-2/") for k in key_exprs), key_exprs
    capsys.readouterr()
    # Completing it for another robot would make its certificates act for both: refused.
    ca = (d / "ca.pem").read_bytes()
    assert certs.main(["init", str(d), "--robot", keys.DEFAULT_ROBOT, *quiet]) == 2
    err = capsys.readouterr().err
    assert err.startswith("perception certs: error: ") and "'chair-2'" in err, err
    assert (d / "ca.pem").read_bytes() == ca
    assert "wheelchair/chair-2/" in (d / "zenoh-router.json5").read_text()
    assert certs.main(["init", str(tmp_path / "x"), "--robot", "a/*", *quiet]) == 2
    assert not (tmp_path / "x").exists(), "a bad robot id is refused before anything is made"
    assert certs.main(["show", str(d), *quiet]) == 0
    assert "robot: chair-2" in capsys.readouterr().out


def test_templates_are_not_usable_unfilled() -> None:
    for t in (certs.ROUTER_TEMPLATE, certs.CLIENT_TEMPLATE):
        assert "@CERTS@" in t.read_text()
    with pytest.raises(certs.CertError):
        certs.render_config(
            certs.CLIENT_TEMPLATE,
            certs_dir=Path("/x"),
            node="a",
            router='tls/"evil',
            listen="tls/127.0.0.1:1",
        )


# ----------------------------------------------------------------------------- authentication


def test_authenticated_node_connects(router: Router, pki: dict[str, Any]) -> None:
    s = zenoh.open(node_config(pki["good"], "dashboard"))
    try:
        assert list(s.info.routers_zid()), "connected to the router"
    finally:
        s.close()


@pytest.mark.parametrize("who", ["no-certificate", "other-ca", "plain-tcp"])
def test_unauthenticated_client_cannot_connect(
    router: Router, pki: dict[str, Any], who: str
) -> None:
    good, rogue, endpoint = pki["good"], pki["rogue"], pki["endpoint"]
    if who == "no-certificate":
        conf = bare_tls_config(good / "ca.pem", endpoint)
    elif who == "other-ca":  # a certificate named like the capture, from another CA
        conf = bare_tls_config(
            rogue / "ca.pem", endpoint, cert=(rogue / "capture.pem", rogue / "capture.key")
        )
    else:
        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", json.dumps([endpoint.replace("tls/", "tcp/")]))
        conf.insert_json5("connect/timeout_ms", "1000")
    t0 = time.monotonic()
    with pytest.raises(zenoh.ZError):
        zenoh.open(conf).close()
    assert time.monotonic() - t0 < 10


@pytest.mark.parametrize("who", ["no-certificate", "other-ca"])
def test_unauthenticated_peer_delivers_nothing(
    router: Router, pki: dict[str, Any], who: str
) -> None:
    """A peer (which opens even when its links fail) publishes frames; the service sees none."""
    good, rogue, endpoint = pki["good"], pki["rogue"], pki["endpoint"]
    service = zenoh.open(node_config(good, "perception"))
    cert = None if who == "no-certificate" else (rogue / "capture.pem", rogue / "capture.key")
    ca = good / "ca.pem" if who == "no-certificate" else rogue / "ca.pem"
    intruder = zenoh.open(bare_tls_config(ca, endpoint, cert=cert, mode="peer"))
    try:
        inbox = Inbox(service, keys.camera_rgbd())
        _publish({"forged": intruder}, keys.camera_rgbd())
        assert not list(intruder.info.routers_zid()) and not list(intruder.info.peers_zid())
        assert inbox.got() == []
    finally:
        intruder.close()
        service.close()


def test_node_certificate_cannot_pose_as_the_router(pki: dict[str, Any]) -> None:
    """A stolen dashboard key, listening where clients expect the router, is refused."""
    good = pki["good"]
    port = free_port()
    fake = zenoh.Config()
    fake.insert_json5("mode", '"router"')
    fake.insert_json5("scouting/multicast/enabled", "false")
    fake.insert_json5("listen/endpoints", json.dumps([f"tls/127.0.0.1:{port}"]))
    for k, v in (
        ("root_ca_certificate", good / "ca.pem"),
        ("listen_certificate", good / "dashboard.pem"),
        ("listen_private_key", good / "dashboard.key"),
    ):
        fake.insert_json5(f"transport/link/tls/{k}", json.dumps(str(v)))
    fake.insert_json5("transport/link/tls/enable_mtls", "true")
    impostor = zenoh.open(fake)
    try:
        conf = node_config(good, "controller")
        conf.insert_json5("connect/endpoints", json.dumps([f"tls/127.0.0.1:{port}"]))
        with pytest.raises(zenoh.ZError):
            zenoh.open(conf).close()
    finally:
        impostor.close()


# ----------------------------------------------------------------------------- access control


@pytest.fixture(scope="module")
def nodes(router: Router, pki: dict[str, Any]) -> Iterator[dict[str, zenoh.Session]]:
    opened: dict[str, zenoh.Session] = {}
    try:
        for n in CLIENT_NODES:
            opened[n] = zenoh.open(node_config(pki["good"], n))
        yield opened
    finally:
        for s in opened.values():
            s.close()


# (key, receiving node, authorized publisher, unauthorized publishers)
FLOWS = [
    (keys.cmd_vel(), "base", "controller", ["dashboard", "perception", "joystick", "stranger"]),
    (keys.camera_rgbd(), "perception", "capture", ["dashboard", "controller", "stranger"]),
    # The controller's depth-obstacle layer (the first ACL had no rule for it: 0 frames).
    (keys.camera_rgbd(), "controller", "capture", ["dashboard", "perception", "stranger"]),
    (keys.cmd_user(), "controller", "joystick", ["dashboard", "capture"]),
    (keys.detections(), "controller", "perception", ["dashboard", "capture"]),
    (keys.odom(), "controller", "base", ["dashboard"]),
]


@pytest.mark.parametrize(
    ("key", "receiver", "allowed", "denied"),
    FLOWS,
    ids=[f[0].rsplit("/", 2)[-2] + "/" + f[0].rsplit("/", 1)[-1] + "->" + f[1] for f in FLOWS],
)
def test_only_the_authorized_node_reaches_the_subscriber(
    nodes: dict[str, zenoh.Session], key: str, receiver: str, allowed: str, denied: list[str]
) -> None:
    inbox = Inbox(nodes[receiver], key)
    try:
        time.sleep(SETTLE_S)
        _publish({n: nodes[n] for n in denied}, key)
        assert inbox.got() == [], f"an unauthorized node reached {receiver} on {key}"
        _publish({allowed: nodes[allowed]}, key)
        wait_for(lambda: len(inbox.got()) == 5, 5, f"{allowed}'s samples on {key}")
        assert all(p.startswith(allowed.encode()) for p in inbox.got())
    finally:
        inbox.sub.undeclare()


def test_only_the_service_answers_latest_queries(nodes: dict[str, zenoh.Session]) -> None:
    robot_latest = keys.latest()
    real = nodes["perception"].declare_queryable(
        robot_latest, lambda q: q.reply(keys.latest(label="desk"), b"real")
    )
    forged = nodes["dashboard"].declare_queryable(
        robot_latest, lambda q: q.reply(keys.latest(label="door"), b"forged")
    )
    try:
        time.sleep(SETTLE_S)
        for asker in ("controller", "dashboard"):
            replies = [
                bytes(r.ok.payload.to_bytes())
                for r in nodes[asker].get(robot_latest, timeout=2)
                if r.ok
            ]
            if asker == "dashboard":  # its own queryable answers locally, never over the ACL
                replies = [r for r in replies if r != b"forged"]
            assert replies == [b"real"], asker
        # The capture may not ask at all.
        assert not [r for r in nodes["capture"].get(robot_latest, timeout=1) if r.ok]
    finally:
        real.undeclare()
        forged.undeclare()


def test_liveliness_tokens_cannot_be_forged(nodes: dict[str, zenoh.Session]) -> None:
    forged = nodes["dashboard"].liveliness().declare_token(keys.alive(component="serve"))
    real = nodes["perception"].liveliness().declare_token(keys.alive(component="serve-worker-0"))
    try:
        time.sleep(SETTLE_S)
        seen = {
            str(r.ok.key_expr).rsplit("/", 1)[-1]
            for r in nodes["controller"].liveliness().get(keys.alive(), timeout=2)
            if r.ok
        }
        assert "serve-worker-0" in seen
        assert "serve" not in seen
    finally:
        forged.undeclare()
        real.undeclare()


# ----------------------------------------------------------------------------- robot binding

OTHER_ROBOT = "other-chair"

# (key of a robot, publishing node, subscribing node): each an authorized flow for its own robot.
ROBOT_FLOWS = [
    (keys.camera_rgbd, "capture", "perception"),
    (keys.camera_rgbd, "capture", "controller"),
    (keys.cmd_user, "joystick", "controller"),
    (keys.detections, "perception", "controller"),
    (keys.odom, "base", "controller"),
    (keys.cmd_vel, "controller", "base"),
    (keys.metrics, "perception", "dashboard"),
]
ROBOT_FLOW_IDS = [f"{f[1]}->{f[2]}:{f[0].__name__}" for f in ROBOT_FLOWS]


@pytest.fixture(scope="module")
def open_router(pki: dict[str, Any]) -> Iterator[dict[str, zenoh.Session]]:
    """The generated router policy plus one test subject, "stranger", allowed anything anywhere.

    A probe on both sides of each flow: the stranger receives what a node may publish, and
    publishes what a node may receive, for this robot and for another, so that each direction
    of the robot binding is tested on its own. In-process (Zenoh enforces the ACL on the
    router's links whatever process holds it), on its own port.
    """
    good = pki["good"]
    conf = zenoh.Config.from_file(str(good / "zenoh-router.json5"))
    acl = json.loads(conf.get_json("access_control"))
    anything = {"permission": "allow", "key_exprs": ["wheelchair/**"]}
    acl["rules"] += [
        {**anything, "id": "t-in", "flows": ["ingress"], "messages": ["put", "declare_subscriber"]},
        {**anything, "id": "t-out", "flows": ["egress"], "messages": ["put", "declare_subscriber"]},
    ]
    acl["subjects"] = [{k: v for k, v in s.items() if v is not None} for s in acl["subjects"]]
    acl["subjects"].append({"id": "t-stranger", "cert_common_names": ["stranger"]})
    acl["policies"].append({"id": "t", "rules": ["t-in", "t-out"], "subjects": ["t-stranger"]})
    conf.insert_json5("access_control", json.dumps(acl))
    endpoint = f"tls/127.0.0.1:{free_port()}"
    conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    router_session = zenoh.open(conf)
    opened: dict[str, zenoh.Session] = {}
    try:
        for n in CLIENT_NODES:
            c = node_config(good, n)
            c.insert_json5("connect/endpoints", json.dumps([endpoint]))
            opened[n] = zenoh.open(c)
        yield opened
    finally:
        for s in opened.values():
            s.close()
        router_session.close()


def _both_robots(
    key: Any, sender: zenoh.Session, receiver: zenoh.Session
) -> tuple[list[bytes], list[bytes]]:
    """``sender`` publishes 5 samples on this robot's and 5 on another's ``key``; what arrives."""
    own, other = Inbox(receiver, key()), Inbox(receiver, key(OTHER_ROBOT))
    try:
        time.sleep(SETTLE_S)
        _publish({"own": sender}, key())
        _publish({"other": sender}, key(OTHER_ROBOT))
        wait_for(lambda: len(own.got()) == 5, 5, f"this robot's samples on {key()}")
        return own.got(), other.got()
    finally:
        own.sub.undeclare()
        other.sub.undeclare()


@pytest.mark.parametrize(("key", "publisher", "subscriber"), ROBOT_FLOWS, ids=ROBOT_FLOW_IDS)
def test_a_certificate_cannot_publish_for_another_robot(
    open_router: dict[str, zenoh.Session], key: Any, publisher: str, subscriber: str
) -> None:
    own, other = _both_robots(key, open_router[publisher], open_router["stranger"])
    assert len(own) == 5
    assert other == [], f"{publisher} published on {key(OTHER_ROBOT)}"


@pytest.mark.parametrize(("key", "publisher", "subscriber"), ROBOT_FLOWS, ids=ROBOT_FLOW_IDS)
def test_a_certificate_cannot_subscribe_for_another_robot(
    open_router: dict[str, zenoh.Session], key: Any, publisher: str, subscriber: str
) -> None:
    own, other = _both_robots(key, open_router["stranger"], open_router[subscriber])
    assert len(own) == 5
    assert other == [], f"{subscriber} received {key(OTHER_ROBOT)}"


# ----------------------------------------------------------------------------- the controller


def test_controller_depth_obstacles_through_the_secure_router(
    nodes: dict[str, zenoh.Session], pki: dict[str, Any]
) -> None:
    """The controller, on its certificate, gets the capture's frames and brakes for a wall.

    The user asks 0.8 m/s straight at a wall 0.2 m ahead of the chair's front, seen only by
    the depth camera (no detections): the speed stays at or below the speed from which the
    chair can stop before the wall. Through the first ACL the controller received no frame.
    """
    import numpy as np
    from wheelchair_perception.clients.controller.config import ControllerConfig
    from wheelchair_perception.clients.controller.node import ControllerNode
    from wheelchair_perception.clients.controller.safety import stopping_speed
    from wheelchair_perception.schemas.control import (
        ControllerStatus,
        ControlMode,
        Odometry,
        UserCommand,
        VelocityCommand,
    )
    from wheelchair_perception.schemas.detections import DetectionSet
    from wheelchair_perception.schemas.frames import CameraIntrinsics, CameraMount, RgbdFrame
    from wheelchair_perception.schemas.wire import decode, encode

    cfg = ControllerConfig()
    wall_ahead_m = 0.2  # from the chair's front edge
    mount = CameraMount(height_m=0.8, tilt_deg=0.0, x_m=0.5)  # level, 0.5 m ahead of the axle
    k = CameraIntrinsics(fx=30.0, fy=30.0, cx=31.5, cy=23.5, width=64, height=48)
    depth_mm = round((cfg.chair.front_m + wall_ahead_m - mount.x_m) * 1000)
    depth = np.full((48, 64), depth_mm, dtype=np.uint16)  # a wall across the whole view
    color = np.zeros((48, 64, 3), dtype=np.uint8)
    # What the governor may allow at most: stopping before the wall, less its margin.
    v_safe = stopping_speed(wall_ahead_m - cfg.stop_margin_m, cfg.max_decel_mps2, cfg.dt_s)
    assert v_safe < 0.8 - 0.1, "the wall must be close enough to govern 0.8 m/s"

    session = zenoh.open(node_config(pki["good"], "controller"))
    node = ControllerNode(session, cfg, use_depth=True, depth_stride=4)
    stop_loop = threading.Event()
    loop = threading.Thread(target=node.run, args=(stop_loop,), daemon=True)
    vel: list[VelocityCommand] = []
    status: list[ControllerStatus] = []
    subs = [
        nodes["base"].declare_subscriber(
            keys.cmd_vel(),
            lambda s: vel.append(decode(bytes(s.payload.to_bytes()), VelocityCommand)),
        ),
        nodes["dashboard"].declare_subscriber(
            keys.controller_status(),
            lambda s: status.append(decode(bytes(s.payload.to_bytes()), ControllerStatus)),
        ),
    ]
    pubs = {
        "user": nodes["joystick"].declare_publisher(keys.cmd_user()),
        "odom": nodes["base"].declare_publisher(keys.odom()),
        "det": nodes["perception"].declare_publisher(keys.detections()),
        "cam": nodes["capture"].declare_publisher(keys.camera_rgbd()),
    }

    def send(seq: int) -> None:
        now = time.time_ns()
        pubs["user"].put(encode(UserCommand(stamp_ns=now, v_mps=0.8, omega_radps=0.0)))
        pubs["odom"].put(encode(Odometry(stamp_ns=now, x_m=0.0, y_m=0.0, yaw_rad=0.0)))
        pubs["det"].put(encode(DetectionSet(seq=seq, stamp_ns=now)))
        frame = RgbdFrame.from_arrays(color, depth, k, seq=seq, stamp_ns=now, mount=mount)
        pubs["cam"].put(encode(frame))

    # Long enough for an ungoverned command to reach the user's 0.8 m/s (acceleration limit),
    # twice over.
    ramp_s = 2.0 * 0.8 / cfg.max_accel_mps2
    period_s = 1.0 / cfg.rate_hz
    loop.start()
    try:
        seq = 0
        # Until inputs flow: a generous bound for TLS links on a loaded machine.
        deadline = time.monotonic() + 30.0
        while node.inbox.received.get("depth", 0) < 3 and time.monotonic() < deadline:
            send(seq)
            seq += 1
            time.sleep(period_s)
        assert node.inbox.received.get("depth", 0) >= 3, (
            f"the controller received {node.inbox.received} through the router"
        )
        t_end = time.monotonic() + ramp_s
        while time.monotonic() < t_end:
            send(seq)
            seq += 1
            time.sleep(period_s)
        n_vel, n_status = len(vel), len(status)
        watched = time.monotonic() + 1.0
        while time.monotonic() < watched:
            send(seq)
            seq += 1
            time.sleep(period_s)
        # Driving on fresh obstacles, not stopped for want of them (any tick of the window: a
        # loaded machine may delay one input past its timeout now and then).
        driving = [
            st
            for st in status[n_status:]
            if st.mode != ControlMode.STOP and "obstacles" not in st.stale_inputs
        ]
        assert driving, status[-1] if status else "no ControllerStatus through the router"
        recent = vel[n_vel:]
        assert len(recent) >= 5, "cmd/vel reaches the base through the router"
        assert all(0.0 <= c.v_mps <= v_safe + 1e-6 for c in recent), (
            f"v {[round(c.v_mps, 3) for c in recent]} m/s with a wall {wall_ahead_m} m ahead "
            f"(safe: {v_safe:.3f} m/s)"
        )
        assert node.inbox.received["depth"] >= 3 + int(ramp_s / period_s) // 4
        assert node.bad_messages == {}, node.bad_messages
    finally:
        stop_loop.set()
        loop.join(5.0)
        node.close()
        for p in pubs.values():
            p.undeclare()
        for sub in subs:
            sub.undeclare()
        session.close()


def test_clients_reconnect_after_a_router_restart(router: Router, pki: dict[str, Any]) -> None:
    """Last in the file: restarts the module's router (it is up again afterwards)."""
    base = ctl = None
    try:
        base = zenoh.open(node_config(pki["good"], "base"))
        ctl = zenoh.open(node_config(pki["good"], "controller"))
        inbox = Inbox(base, keys.cmd_vel())
        pub = ctl.declare_publisher(keys.cmd_vel())
        wait_for(lambda: (pub.put(b"v"), bool(inbox.got()))[1], 5, "cmd/vel through the router")
        router.stop()
        time.sleep(1.0)
        n = len(inbox.got())
        t0 = time.monotonic()
        router.start()
        t_up = time.monotonic() - t0
        wait_for(
            lambda: (pub.put(b"v"), len(inbox.got()) > n)[1],
            15,
            "cmd/vel after the router restart",
            step_s=0.1,
        )
        print(
            f"\nrouter up in {t_up:.2f} s; cmd/vel flows again "
            f"{time.monotonic() - t0:.2f} s after the restart began"
        )
    finally:
        for s in (base, ctl):
            if s is not None:
                s.close()
        if router.proc is None:
            router.start()


# (key, advanced publisher, late advanced subscribers)
CACHED = [
    (keys.detections(), "perception", ["controller", "dashboard"]),
    (keys.controller_status(), "controller", ["dashboard"]),
]


@pytest.mark.parametrize(("key", "publisher", "subscribers"), CACHED)
def test_late_joiners_get_the_cache_through_the_secure_router(
    nodes: dict[str, zenoh.Session], key: str, publisher: str, subscribers: list[str]
) -> None:
    """The advanced publishers' cache, liveliness and heartbeat live under `<key>/@adv/…`,
    which no `**` of the other rules matches (a verbatim chunk): history for late joiners
    must pass the ACL too, for the roles that read the key."""
    from wheelchair_perception.plumbing.bus import (
        MissCounter,
        declare_advanced_publisher,
        subscribe_advanced,
    )

    pub = declare_advanced_publisher(nodes[publisher], key)
    # A node that may not publish the key cannot serve a cache of it either.
    forger = "capture" if publisher == "perception" else "joystick"
    forged = declare_advanced_publisher(nodes[forger], key)
    subs = []
    try:
        time.sleep(SETTLE_S)
        for i in range(3):
            pub.put(f"{publisher}-{i}".encode())
            forged.put(f"{forger}-{i}".encode())
        time.sleep(SETTLE_S)
        got: dict[str, list[bytes]] = {n: [] for n in subscribers}
        for n in subscribers:
            subs.append(
                subscribe_advanced(
                    nodes[n], key, lambda p, _k, n=n: got[n].append(p), MissCounter(), history=3
                )
            )
        # History is a query to the publisher's cache: answered within Zenoh's query timeout.
        wait_for(lambda: all(len(v) >= 3 for v in got.values()), 15, f"the cache of {key}")
        time.sleep(2 * SETTLE_S)
        for n in subscribers:
            assert got[n] == [f"{publisher}-{i}".encode() for i in range(3)], n
    finally:
        for s in subs:
            s.undeclare()
        pub.undeclare()
        forged.undeclare()
