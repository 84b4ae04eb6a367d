"""systemd units, the sd_notify helper and the install script."""

from __future__ import annotations

import importlib
import os
import re
import shlex
import shutil
import signal
import socket
import stat
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from wheelchair_perception.plumbing import sdnotify

from tests.helpers import REPO, free_port, stop, wait_for

UNITS = REPO / "deploy" / "systemd"
SERVICES = sorted(UNITS.glob("*.service"))
INSTALL = REPO / "deploy" / "install.sh"
VENV_PERCEPTION = Path(sys.executable).parent / "perception"
INSTALLED_PERCEPTION = "/opt/wheelchair/venv/bin/perception"
NOTIFY_UNITS = {"router", "capture", "perception", "controller"}


def _directives(unit: Path) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for line in unit.read_text().splitlines():
        line = line.strip()
        if not line or line.startswith(("#", "[")) or "=" not in line:
            continue
        key, value = line.split("=", 1)
        out.setdefault(key, []).append(value)
    return out


def _env() -> dict[str, str]:
    env = {}
    for line in (UNITS / "perception.env").read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            k, v = line.split("=", 1)
            env[k] = v
    return env


def _name(unit: Path) -> str:
    return unit.stem.removeprefix("wheelchair-")


#: Optional drop-ins (install.sh installs them on request): unit name → file.
DROPINS = {"dashboard": UNITS / "enroll" / "wheelchair-dashboard-enroll.conf"}


def _dropin_env(name: str) -> dict[str, str]:
    """The variables a unit's optional drop-in sets (Environment=NAME="VALUE")."""
    dropin = DROPINS.get(name)
    out: dict[str, str] = {}
    for value in _directives(dropin).get("Environment", []) if dropin else []:
        key, _, val = value.partition("=")
        out[key] = val.strip('"')
    return out


# ----------------------------------------------------------------------------- units


def test_every_component_has_a_unit() -> None:
    names = {_name(u) for u in SERVICES}
    assert names == {"router", "capture", "perception", "controller", "dashboard"}
    target = _directives(UNITS / "wheelchair.target")
    wanted = " ".join(target["Wants"])
    assert all(f"wheelchair-{n}.service" in wanted for n in names)


@pytest.mark.parametrize("unit", SERVICES, ids=_name)
def test_unit_policy(unit: Path) -> None:
    d = _directives(unit)
    name = _name(unit)
    one = {k: v[-1] for k, v in d.items()}
    assert one["Restart"] in ("always", "on-failure")
    assert float(one["RestartSec"]) > 0
    assert int(one["StartLimitBurst"]) > 0 and int(one["StartLimitIntervalSec"]) > 0
    for key in ("MemoryMax", "MemoryHigh", "TasksMax", "LimitNOFILE"):
        assert key in one, key
    for key, value in {
        "NoNewPrivileges": "yes",
        "ProtectSystem": "strict",
        "ProtectHome": "yes",
        "PrivateTmp": "yes",
        "CapabilityBoundingSet": "",
        "StandardOutput": "journal",
        "StandardError": "journal",
    }.items():
        assert one.get(key) == value, (key, one.get(key))
    assert one["User"] == f"wheelchair-{name}"
    assert one["EnvironmentFile"] == "/etc/wheelchair/perception.env"
    assert "wheelchair-router.service" in " ".join(d["After"]) or name == "router"
    assert "PartOf" in one and one["PartOf"] == "wheelchair.target"
    if name in NOTIFY_UNITS:
        assert one["Type"] == "notify" and float(one["WatchdogSec"]) > 0
        assert one["NotifyAccess"] == "main"
    if name == "dashboard":
        assert one["CPUQuota"] and int(one["Nice"]) > 0
    # Each node presents its own certificate: the config named after the unit's node.
    assert f"zenoh-{name}.json5" in one["ExecStart"]
    # Every variable the command line uses is defined in the environment file, or by one of
    # the unit's optional drop-ins (unset without it: the words it adds are left out).
    used = set(re.findall(r"\$\{?(\w+)\}?", one["ExecStart"]))
    known = set(_env()) | set(_dropin_env(name))
    assert used <= known, used - known


# Where each unit's command line is parsed: (module, parser function); the capture's driver
# options belong to its subparser.
PARSERS = {
    "router": ("wheelchair_perception.service.router", "build_parser"),
    "perception": ("wheelchair_perception.service.daemon.serve", "build_parser"),
    "controller": ("wheelchair_perception.clients.controller.node", "build_parser"),
    "dashboard": ("wheelchair_perception.clients.dashboard.server", "build_parser"),
    "capture": ("wheelchair_perception.drivers.cli", "build_parser"),
}


@pytest.mark.parametrize(
    ("unit", "dropin"),
    [(u, False) for u in SERVICES] + [(UNITS / f"wheelchair-{n}.service", True) for n in DROPINS],
    ids=lambda v: _name(v) if isinstance(v, Path) else ("with drop-in" if v else "alone"),
)
def test_exec_start_parses(unit: Path, dropin: bool) -> None:
    """The command line of each unit, with the environment file applied (and its optional
    drop-in's variables, or without them), is accepted."""
    line = _directives(unit)["ExecStart"][-1]
    env = {k: "" for k in _dropin_env(_name(unit))} | _env()
    if dropin:
        env |= _dropin_env(_name(unit))
    line = re.sub(r"\$\{(\w+)\}", lambda m: shlex.quote(env[m.group(1)]), line)
    line = re.sub(r"\$(\w+)", lambda m: env[m.group(1)], line)  # unbraced: split into words
    argv = shlex.split(line)
    assert argv[0] == INSTALLED_PERCEPTION
    command, args = argv[1], argv[2:]
    assert command == ("serve" if _name(unit) == "perception" else _name(unit))
    module, func = PARSERS[_name(unit)]
    parser = getattr(importlib.import_module(module), func)()
    if _name(unit) == "capture":  # drivers.cli parses from the subcommand on
        args = [command, *args]
    ns = parser.parse_args(args)  # SystemExit on an unknown option or a bad value
    if _name(unit) == "dashboard":  # enrolment from the page: on with the drop-in only
        want = Path("/var/lib/wheelchair/model") if dropin else None
        assert ns.enroll_model == want and (ns.token_file is not None) == dropin


def _verify_copy(tmp: Path) -> Path:
    """The units with ExecStart pointing at this venv's ``perception`` (which exists here)."""
    out = tmp / "units"
    out.mkdir()
    for unit in [*SERVICES, UNITS / "wheelchair.target"]:
        text = unit.read_text().replace(INSTALLED_PERCEPTION, str(VENV_PERCEPTION))
        (out / unit.name).write_text(text)
    for name, dropin in DROPINS.items():  # verified as installed (install.sh --enroll)
        d = out / f"wheelchair-{name}.service.d"
        d.mkdir()
        shutil.copy(dropin, d / "enroll.conf")
    return out


@pytest.mark.skipif(
    shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed"
)
def test_systemd_analyze_verify(tmp_path: Path) -> None:
    if not VENV_PERCEPTION.exists():
        pytest.skip(f"{VENV_PERCEPTION} does not exist (pip install -e . first)")
    units = _verify_copy(tmp_path)
    proc = subprocess.run(
        [
            "systemd-analyze",
            "verify",
            "--man=no",
            *sorted(str(p) for p in units.iterdir() if p.is_file()),
        ],
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ, "SYSTEMD_UNIT_PATH": f"{units}:"},
        cwd=units,
    )
    # verify exits 0 on unknown keys and bad values too ("…, ignoring"): any line is a failure.
    ours = [ln for ln in (proc.stdout + proc.stderr).splitlines() if "wheelchair" in ln]
    assert proc.returncode == 0 and not ours, proc.stdout + proc.stderr


@pytest.mark.skipif(
    shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed"
)
def test_systemd_analyze_security_exposure(tmp_path: Path) -> None:
    units = _verify_copy(tmp_path)
    scores = {}
    for unit in sorted(units.glob("*.service")):
        proc = subprocess.run(
            ["systemd-analyze", "security", "--offline=yes", "--man=no", str(unit)],
            capture_output=True,
            text=True,
            timeout=60,
            env={**os.environ, "SYSTEMD_UNIT_PATH": f"{units}:"},
            cwd=units,
        )
        m = re.search(r"Overall exposure level for \S+: ([\d.]+)", proc.stdout + proc.stderr)
        if m is None:
            pytest.skip(f"systemd-analyze security --offline unsupported: {proc.stderr[-300:]}")
        scores[unit.stem] = float(m.group(1))
    print(f"\nsystemd-analyze security exposure: {scores}")
    assert all(s <= 2.5 for s in scores.values()), scores  # "OK" is below 4.9


# ----------------------------------------------------------------------------- sd_notify


@pytest.fixture()
def notify_socket(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[socket.socket]:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    path = tmp_path / "notify.sock"
    sock.bind(str(path))
    sock.settimeout(2.0)
    monkeypatch.setenv("NOTIFY_SOCKET", str(path))
    monkeypatch.delenv("WATCHDOG_USEC", raising=False)
    monkeypatch.delenv("WATCHDOG_PID", raising=False)
    yield sock
    sock.close()


def test_notify_is_a_noop_outside_systemd(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    monkeypatch.setenv("WATCHDOG_USEC", "1000000")
    assert sdnotify.notify_ready() is False
    assert sdnotify.watchdog_interval_s() is None
    assert sdnotify.watchdog_ping() is False
    assert sdnotify.start_watchdog(threading.Event()) is None


def test_notify_ready_sends_a_datagram(notify_socket: socket.socket) -> None:
    assert sdnotify.notify_ready(status="serving") is True
    msg = notify_socket.recv(4096).decode()
    assert msg.splitlines() == ["READY=1", f"MAINPID={os.getpid()}", "STATUS=serving"]
    assert sdnotify.notify_stopping() is True
    assert notify_socket.recv(4096) == b"STOPPING=1"


def test_abstract_socket(monkeypatch: pytest.MonkeyPatch) -> None:
    name = f"wheelchair-test-{os.getpid()}"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
        sock.bind("\0" + name)
        sock.settimeout(2.0)
        monkeypatch.setenv("NOTIFY_SOCKET", "@" + name)
        assert sdnotify.notify("WATCHDOG=1")
        assert sock.recv(64) == b"WATCHDOG=1"


def test_unreachable_socket_never_raises(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("NOTIFY_SOCKET", str(tmp_path / "nobody-listens"))
    assert sdnotify.notify_ready() is False
    monkeypatch.setenv("NOTIFY_SOCKET", "vsock:2:1234")
    assert sdnotify.notify_ready() is False


def test_watchdog_interval_and_pid(
    notify_socket: socket.socket, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("WATCHDOG_USEC", "2000000")
    assert sdnotify.watchdog_interval_s() == 2.0
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    assert sdnotify.watchdog_interval_s() == 2.0
    monkeypatch.setenv("WATCHDOG_PID", "1")  # meant for another process
    assert sdnotify.watchdog_interval_s() is None
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    monkeypatch.setenv("WATCHDOG_USEC", "garbage")
    assert sdnotify.watchdog_interval_s() is None


def test_watchdog_ping_is_rate_limited(
    notify_socket: socket.socket, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("WATCHDOG_USEC", "400000")  # a ping at most every 0.1 s
    monkeypatch.setattr(sdnotify, "_last_ping", 0.0)
    sent = 0
    t_end = time.monotonic() + 0.35
    while time.monotonic() < t_end:
        sent += sdnotify.watchdog_ping()
    assert 3 <= sent <= 5
    got = 0
    notify_socket.settimeout(0.2)
    with pytest.raises(TimeoutError):
        while True:
            assert notify_socket.recv(64) == b"WATCHDOG=1"
            got += 1
    assert got == sent


def test_start_watchdog_pings_while_healthy(
    notify_socket: socket.socket, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("WATCHDOG_USEC", "200000")
    healthy = threading.Event()
    healthy.set()
    stop_event = threading.Event()
    thread = sdnotify.start_watchdog(stop_event, healthy=healthy.is_set)
    assert thread is not None
    try:
        assert notify_socket.recv(64) == b"WATCHDOG=1"
        assert notify_socket.recv(64) == b"WATCHDOG=1"
        healthy.clear()  # a stuck main loop: the pings stop, systemd would restart us
        time.sleep(0.25)
        notify_socket.settimeout(0.4)
        while True:  # drain what was in flight
            try:
                notify_socket.recv(64)
            except TimeoutError:
                break
        with pytest.raises(TimeoutError):
            notify_socket.recv(64)
    finally:
        stop_event.set()
        thread.join(timeout=2)
    assert not thread.is_alive()


def test_router_process_notifies_systemd(tmp_path: Path) -> None:
    """``perception router`` under a fake systemd: READY=1, WATCHDOG=1, STOPPING=1."""
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    path = tmp_path / "notify.sock"
    sock.bind(str(path))
    sock.settimeout(20.0)
    log = tmp_path / "router.log"
    with open(log, "wb") as out:
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "wheelchair_perception.cli",
                "router",
                "--listen",
                f"tcp/127.0.0.1:{free_port()}",
                "--log-level",
                "INFO",
            ],
            cwd=REPO,
            stdout=out,
            stderr=subprocess.STDOUT,
            env={**os.environ, "NOTIFY_SOCKET": str(path), "WATCHDOG_USEC": "400000"},
        )
    try:
        got: list[str] = []

        def pinged() -> bool:
            got.extend(sock.recv(4096).decode().splitlines())
            return "WATCHDOG=1" in got

        wait_for(pinged, 20, "READY and WATCHDOG from the router")
        assert "READY=1" in got and got.index("READY=1") < got.index("WATCHDOG=1")
        assert any(g.startswith("STATUS=routing") for g in got)
    finally:
        rc = stop(proc, signal.SIGTERM)
    assert rc == 0, log.read_text()[-2000:]
    sock.settimeout(2.0)
    rest = []
    while True:
        try:
            rest.append(sock.recv(4096).decode())
        except TimeoutError:
            break
    assert "STOPPING=1" in rest
    sock.close()


# ----------------------------------------------------------------------------- install.sh


def _install(*args: str, root: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        # --python: with --skip-venv, the interpreter that has the package installed (this one)
        # makes the certificates.
        ["bash", str(INSTALL), "--root", str(root), "--python", sys.executable, *args],
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_install_dry_run_changes_nothing(tmp_path: Path) -> None:
    root = tmp_path / "root"
    proc = _install("--dry-run", root=root)
    assert proc.returncode == 0, proc.stderr
    assert not root.exists(), "a dry run created files"
    steps = [ln[2:] for ln in proc.stdout.splitlines() if ln.startswith("+ ")]
    text = "\n".join(steps)
    for expected in (
        "systemd-sysusers",
        f"{root}/opt/wheelchair/venv",
        "pip install",
        "service.certs init",
        f"--robot {_env()['WHEELCHAIR_ROBOT']}",  # the ACL names the units' robot id
        f"{root}/etc/wheelchair/perception.env",
        "wheelchair-perception.service",
        "enable wheelchair.target",
    ):
        assert expected in text, expected
    assert proc.stdout == _install("--dry-run", root=root).stdout  # deterministic
    usage = subprocess.run(
        ["bash", str(INSTALL), "--help"], capture_output=True, text=True, timeout=30
    )
    assert usage.returncode == 0 and "--dry-run" in usage.stdout
    bad = subprocess.run(
        ["bash", str(INSTALL), "--bogus"], capture_output=True, text=True, timeout=30
    )
    assert bad.returncode == 2


@pytest.mark.skipif(
    not (shutil.which("systemd-sysusers") and shutil.which("systemctl")),
    reason="systemd-sysusers and systemctl are needed for an install into a root",
)
def test_install_into_a_root_is_idempotent(tmp_path: Path) -> None:
    root = tmp_path / "root"
    first = _install("--skip-venv", root=root)
    assert first.returncode == 0, first.stdout + first.stderr
    etc = root / "etc"
    passwd = (etc / "passwd").read_text()
    for s in ("router", "capture", "perception", "controller", "dashboard"):
        assert f"wheelchair-{s}:" in passwd
        assert (
            etc / "systemd/system/wheelchair.target.wants" / f"wheelchair-{s}.service"
        ).is_symlink()
    assert (etc / "systemd/system/multi-user.target.wants/wheelchair.target").is_symlink()
    certs = etc / "wheelchair/certs"
    ca, key = (certs / "ca.pem").read_bytes(), (certs / "controller.key").read_bytes()
    assert (certs / "zenoh-controller.json5").exists()
    robot = _env()["WHEELCHAIR_ROBOT"]
    router_conf = (certs / "zenoh-router.json5").read_text()
    assert f'"wheelchair/{robot}/cmd/vel"' in router_conf and '"wheelchair/*/' not in router_conf
    assert (root / "opt/wheelchair/src/service/daemon/serve.py").exists()
    assert not (root / "opt/wheelchair/src/.venv").exists()
    env = etc / "wheelchair/perception.env"
    env.write_text(env.read_text() + "WHEELCHAIR_LOG_LEVEL=DEBUG\n")  # the admin's edit

    second = _install("--skip-venv", root=root)
    assert second.returncode == 0, second.stdout + second.stderr
    assert (certs / "ca.pem").read_bytes() == ca, "the CA was replaced"
    assert (certs / "controller.key").read_bytes() == key, "a key was re-issued"
    assert env.read_text().endswith("WHEELCHAIR_LOG_LEVEL=DEBUG\n"), "the admin's edit is kept"
    assert (etc / "wheelchair/perception.env.new").exists()
    assert "Creating user" not in second.stdout + second.stderr
    assert "Created symlink" not in second.stdout + second.stderr
    assert (etc / "passwd").read_text() == passwd

    # Enrolment from the page, asked for: the dashboard's drop-in, a token only root and the
    # dashboard read, the state folder setgid (what the dashboard writes keeps group
    # wheelchair); asked again, the token is kept.
    enrol = _install("--skip-venv", "--enroll", root=root)
    assert enrol.returncode == 0, enrol.stdout + enrol.stderr
    dropin = etc / "systemd/system/wheelchair-dashboard.service.d/enroll.conf"
    assert dropin.read_text() == DROPINS["dashboard"].read_text()
    token = etc / "wheelchair/dashboard.token"
    secret = token.read_text()
    assert len(secret.strip()) >= 32 and stat.S_IMODE(token.stat().st_mode) == 0o600
    assert stat.S_IMODE((root / "var/lib/wheelchair").stat().st_mode) == 0o2775
    assert _install("--skip-venv", "--enroll", root=root).returncode == 0
    assert token.read_text() == secret, "the token was replaced"

    # The admin renames the robot: the CA of the old one is not reused for it (refused, named).
    env.write_text(env.read_text() + "WHEELCHAIR_ROBOT=chair-2\n")
    third = _install("--skip-venv", root=root)
    assert third.returncode != 0
    assert f"holds the CA of robot '{robot}', not 'chair-2'" in third.stderr, third.stderr
    assert (certs / "ca.pem").read_bytes() == ca
