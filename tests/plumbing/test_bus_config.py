"""plumbing.bus: the Zenoh config every command builds (listeners) and its typed errors."""

from __future__ import annotations

import ipaddress
import json
import socket
from collections.abc import Callable
from pathlib import Path

import psutil
import pytest
import zenoh
from wheelchair_perception.plumbing import bus
from wheelchair_perception.plumbing.bus import (
    SessionError,
    ZenohConfigError,
    is_loopback_endpoint,
    zenoh_config,
)
from wheelchair_perception.service import certs

from tests.helpers import free_port, wait_for
from wheelchair_perception import cli

ZENOH_DIR = Path(__file__).resolve().parents[2] / "deploy" / "zenoh"


def _listen(conf: zenoh.Config) -> object:
    return json.loads(conf.get_json("listen/endpoints"))


# ----------------------------------------------------------------------------- listeners


@pytest.mark.parametrize(
    ("endpoint", "loopback"),
    [
        ("tcp/127.0.0.1:7447", True),
        ("tcp/127.0.0.2:7447", True),
        ("tls/[::1]:7447", True),
        ("udp/127.0.0.1:7447#iface=lo", True),
        ("tcp/localhost:7447", False),  # a name may resolve to anything
        ("tcp/127.0.0.1.example.org:7447", False),  # the old substring test said loopback
        ("tcp/192.0.2.10:7447", False),
        ("tcp/[::]:7447", False),
        ("tcp/0.0.0.0:7447", False),
    ],
)
def test_is_loopback_endpoint(endpoint: str, loopback: bool) -> None:
    assert is_loopback_endpoint(endpoint) is loopback


@pytest.mark.parametrize(
    ("connect", "mode", "expected"),
    [
        (["tcp/127.0.0.1:7447"], None, ["tcp/127.0.0.1:0"]),  # loopback stays loopback
        (["tcp/127.0.0.1:7447", "tcp/[::1]:7448"], None, ["tcp/127.0.0.1:0"]),
        (["tcp/localhost:7447"], None, []),
        (["tcp/192.0.2.10:7447"], None, []),
        (["tcp/127.0.0.1:7447", "tcp/192.0.2.10:7447"], None, []),
        (["tcp/192.0.2.10:7447"], "router", []),  # Zenoh's router default: tcp/[::]:7447
        (["tcp/192.0.2.10:7447"], "client", []),
    ],
)
def test_connect_alone_never_listens_beyond_loopback(
    connect: list[str], mode: str | None, expected: list[str]
) -> None:
    conf = zenoh_config(connect=connect, mode=mode)
    assert _listen(conf) == expected
    assert json.loads(conf.get_json("connect/endpoints")) == connect


def test_explicit_listen_is_kept() -> None:
    conf = zenoh_config(connect=["tcp/localhost:7447"], listen=["tcp/127.0.0.1:7500"])
    assert _listen(conf) == ["tcp/127.0.0.1:7500"]


def test_no_options_listen_on_loopback_only() -> None:
    endpoints = _listen(zenoh_config())
    assert isinstance(endpoints, list) and endpoints
    assert all(is_loopback_endpoint(e) for e in endpoints), endpoints


def _listening(pid: int) -> set[tuple[str, int]]:
    """(address, port) of every listening TCP socket of process ``pid``."""
    return {
        (c.laddr.ip, c.laddr.port)
        for c in psutil.Process(pid).net_connections(kind="tcp")
        if c.status == psutil.CONN_LISTEN
    }


def _own_hostname_if_loopback() -> str:
    """This machine's host name when it resolves to loopback only (else skip: no LAN traffic)."""
    name = socket.gethostname()
    try:
        addrs = {a[4][0] for a in socket.getaddrinfo(name, None, proto=socket.IPPROTO_TCP)}
    except OSError:
        pytest.skip(f"host name {name!r} does not resolve")
    if not addrs or not all(ipaddress.ip_address(a).is_loopback for a in addrs):
        pytest.skip(f"host name {name!r} resolves to {sorted(addrs)}, not loopback only")
    return name


@pytest.mark.parametrize("host", ["localhost", "hostname"])
def test_a_session_connected_by_name_opens_no_listener(host: str) -> None:
    """A real session to ``tcp/<name>:port``: connected, and no new listening socket at all.

    Before: Zenoh's default peer listener, ``tcp/[::]:0``, on every interface of the machine.
    """
    name = "localhost" if host == "localhost" else _own_hostname_if_loopback()
    port = free_port()
    hub = zenoh.open(zenoh_config(listen=[f"tcp/127.0.0.1:{port}"]))
    try:
        before = _listening(psutil.Process().pid)
        assert ("127.0.0.1", port) in before
        session = zenoh.open(zenoh_config(connect=[f"tcp/{name}:{port}"]))
        try:
            wait_for(lambda: bool(list(session.info.peers_zid())), 10, f"a link to tcp/{name}")
            new = _listening(psutil.Process().pid) - before
            assert new == set(), f"the session listens on {sorted(new)}"
        finally:
            session.close()
    finally:
        hub.close()


@pytest.mark.parametrize("path", sorted(ZENOH_DIR.glob("*.json5")), ids=lambda p: p.name)
def test_deploy_configs_listen_where_intended(path: Path, tmp_path: Path) -> None:
    """Only the router (TLS) and the trusted-LAN peer of the laptop listen on the LAN."""
    if "@CERTS@" in path.read_text():  # a template of perception certs: as it writes it
        conf_file = tmp_path / path.name
        conf_file.write_text(
            certs.render_config(
                path,
                certs_dir=tmp_path,
                node="capture",
                router="tls/localhost:7447",
                listen=certs.DEFAULT_LISTEN_ENDPOINT,
            )
        )
        conf = zenoh.Config.from_file(str(conf_file))
    else:
        conf = zenoh.Config.from_file(str(path))
    mode = json.loads(conf.get_json("mode"))
    endpoints = _listen(conf)
    assert isinstance(endpoints, list), f"{path.name} leaves Zenoh's default listeners"
    if mode == "router":  # the secure router: on the LAN, TLS only, where certs init says
        assert endpoints == [certs.DEFAULT_LISTEN_ENDPOINT]
        assert json.loads(conf.get_json("transport/link/protocols")) == ["tls"]
    elif path.name == "lan-peer.json5":  # the laptop on a trusted LAN, by design
        assert endpoints == ["tcp/0.0.0.0:7447"]
    elif mode == "client":
        assert endpoints == [], f"{path.name}: a client listens on {endpoints}"
    else:
        assert all(is_loopback_endpoint(e) for e in endpoints), endpoints


def test_a_file_without_listeners_is_warned_about(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    f = tmp_path / "peer.json5"
    f.write_text('{ mode: "peer", scouting: { multicast: { enabled: false } } }')
    with caplog.at_level("WARNING", logger="wheelchair_perception.plumbing.bus"):
        zenoh_config(f)
    assert "event=zenoh_listen_all_interfaces" in caplog.text
    caplog.clear()
    f.write_text('{ mode: "peer", listen: { endpoints: ["tcp/127.0.0.1:0"] } }')
    with caplog.at_level("WARNING", logger="wheelchair_perception.plumbing.bus"):
        zenoh_config(f)
    assert "zenoh_listen_all_interfaces" not in caplog.text


# ----------------------------------------------------------------------------- typed errors


def test_config_errors_are_typed_and_name_the_problem(tmp_path: Path) -> None:
    missing = tmp_path / "missing.json5"
    with pytest.raises(ZenohConfigError, match=f"^zenoh config {missing} does not exist$"):
        zenoh_config(missing)
    with pytest.raises(ZenohConfigError, match="is not a file"):
        zenoh_config(tmp_path)
    bad = tmp_path / "bad.json5"
    bad.write_text('{ mode: "peer", nope ')
    with pytest.raises(ZenohConfigError, match=f"^zenoh config {bad}: ") as info:
        zenoh_config(bad)
    assert "\n" not in str(info.value) and ".rs:" not in str(info.value)
    with pytest.raises(ZenohConfigError, match=r"^--connect foo: Endpoints must be of the form"):
        zenoh_config(connect=["foo"])
    with pytest.raises(ZenohConfigError, match=r"^--listen bar: "):
        zenoh_config(listen=["bar"])
    assert issubclass(ZenohConfigError, bus.BusError) and issubclass(SessionError, bus.BusError)


def test_dispatcher_prints_known_errors_as_one_line(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    def raiser(exc: BaseException) -> Callable[[str], Callable[[list[str]], int]]:
        def main(_argv: list[str]) -> int:
            raise exc

        return lambda _name: main

    monkeypatch.setattr(cli, "resolve", raiser(ZenohConfigError("zenoh config x does not exist")))
    assert cli.main(["echo"]) == 2
    assert capsys.readouterr().err == "perception echo: error: zenoh config x does not exist\n"
    monkeypatch.setattr(cli, "resolve", raiser(SessionError("cannot open the Zenoh session: x")))
    assert cli.main(["query"]) == 1
    assert capsys.readouterr().err == "perception query: error: cannot open the Zenoh session: x\n"
    # Anything else is a bug: its traceback is the report.
    monkeypatch.setattr(cli, "resolve", raiser(ValueError("a bug")))
    with pytest.raises(ValueError, match="a bug"):
        cli.main(["echo"])
