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

from schemas import keys
from service import certs
from tests.helpers import REPO, free_port, stop, wait_for

pytestmark = pytest.mark.skipif(
    __import__("shutil").which("openssl") is None, reason="the openssl command is not installed"
)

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
                    "service.router",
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
    assert certs.main(["init", str(d), "--nodes", "Bad/Name", "--log-level", "WARNING"]) == 1
    assert certs.main(["show", str(d), "--log-level", "WARNING"]) == 0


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
        for n in (
            "capture",
            "perception",
            "controller",
            "joystick",
            "base",
            "dashboard",
            "stranger",
        ):
            opened[n] = zenoh.open(node_config(pki["good"], n))
        yield opened
    finally:
        for s in opened.values():
            s.close()


# (key, receiving node, authorized publisher, unauthorized publishers)
FLOWS = [
    (keys.cmd_vel(), "base", "controller", ["dashboard", "perception", "joystick", "stranger"]),
    (keys.camera_rgbd(), "perception", "capture", ["dashboard", "controller", "stranger"]),
    (keys.cmd_user(), "controller", "joystick", ["dashboard", "capture"]),
    (keys.detections(), "controller", "perception", ["dashboard", "capture"]),
    (keys.odom(), "controller", "base", ["dashboard"]),
]


@pytest.mark.parametrize(
    ("key", "receiver", "allowed", "denied"),
    FLOWS,
    ids=[f[0].rsplit("/", 2)[-2] + "/" + f[0].rsplit("/", 1)[-1] for f in FLOWS],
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
