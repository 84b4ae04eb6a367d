"""The dashboard's HTTP server under abuse, with real sockets on loopback.

Slowloris clients, page floods, stalled event streams, DNS rebinding (foreign Host headers) and
requests without the token. Every time bound follows from the configured timeouts plus
`MARGIN_S`, so the tests hold on a loaded machine.
"""

from __future__ import annotations

import http.client
import json
import logging
import re
import signal
import socket
import subprocess
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from pydantic import SecretStr
from wheelchair_perception.clients.dashboard.access import exposure_warning
from wheelchair_perception.clients.dashboard.config import TOKEN_ENV, DashboardConfig
from wheelchair_perception.clients.dashboard.errors import ConfigError
from wheelchair_perception.clients.dashboard.handler import STREAM_SNDBUF_BYTES
from wheelchair_perception.clients.dashboard.httpd import DashboardHTTPServer
from wheelchair_perception.clients.dashboard.server import main
from wheelchair_perception.clients.dashboard.state import DashboardState

from tests.helpers import free_port, perception, stop, wait_for

from .helpers import wait_for_url

MARGIN_S = 5.0
"""Slack on top of a configured timeout: scheduling delays on a loaded 2-core machine."""

OTHER_HOST = "127.0.0.2"
"""A second client address (all of 127.0.0.0/8 is loopback on Linux)."""

TOKEN = "0123456789abcdef-test-token"

Serve = Callable[..., DashboardHTTPServer]


@pytest.fixture()
def serve() -> Iterator[Serve]:
    """Start a dashboard HTTP server with the given config fields; stopped at teardown."""
    started: list[tuple[DashboardHTTPServer, threading.Thread]] = []

    def start(**cfg: object) -> DashboardHTTPServer:
        cfg.setdefault("port", 0)
        config = DashboardConfig.model_validate(cfg)
        srv = DashboardHTTPServer((config.host, 0), DashboardState(config))
        t = threading.Thread(target=srv.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
        t.start()
        started.append((srv, t))
        return srv

    yield start
    for srv, t in started:
        srv.stopping.set()
        srv.shutdown()
        srv.server_close()
        t.join(10)


def raw(srv: DashboardHTTPServer, *, source: str = "127.0.0.1", rcvbuf: int = 0) -> socket.socket:
    """A TCP connection to the server from ``source`` (optionally with a tiny receive buffer)."""
    s = socket.socket()
    if rcvbuf:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
    s.bind((source, 0))
    s.connect(("127.0.0.1", srv.port))
    return s


def request(
    srv: DashboardHTTPServer,
    path: str,
    *,
    host: str | None = None,
    headers: dict[str, str] | None = None,
    source: str = "127.0.0.1",
    timeout: float = 10.0,
) -> tuple[int, dict[str, str], bytes]:
    """One GET; ``host`` replaces the Host header (default 127.0.0.1:PORT)."""
    conn = http.client.HTTPConnection(
        "127.0.0.1", srv.port, timeout=timeout, source_address=(source, 0)
    )
    try:
        conn.putrequest("GET", path, skip_host=True)
        conn.putheader("Host", host if host is not None else f"127.0.0.1:{srv.port}")
        for k, v in (headers or {}).items():
            conn.putheader(k, v)
        conn.endheaders()
        r = conn.getresponse()
        return r.status, {k.lower(): v for k, v in r.getheaders()}, r.read()
    finally:
        conn.close()


def read_until_closed(s: socket.socket, timeout: float) -> tuple[bytes, float]:
    """Everything the server sends until it closes, and when it closed (monotonic s)."""
    s.settimeout(timeout)
    data = b""
    while True:
        try:
            chunk = s.recv(65536)
        except ConnectionResetError:
            break
        if not chunk:
            break
        data += chunk
    return data, time.monotonic()


def status_of(data: bytes) -> int | None:
    if not data.startswith(b"HTTP/1."):
        return None
    return int(data.split(b" ", 2)[1])


# ------------------------------------------------------------------------ slowloris, floods


def test_slowloris_is_cut_off_and_never_holds_more_than_its_share(serve: Serve) -> None:
    header_s = 1.0
    srv = serve(header_timeout_s=header_s, max_connections=8, max_connections_per_host=4)
    threads_before = threading.active_count()
    partial = f"GET /api/state HTTP/1.1\r\nHost: 127.0.0.1:{srv.port}\r\n".encode()
    t0 = time.monotonic()
    attackers = []
    for _ in range(150):  # the audit's 150 half-sent requests
        s = raw(srv)
        s.sendall(partial)
        attackers.append(s)
    trickle_t0 = time.monotonic()
    trickler = raw(srv, source=OTHER_HOST)

    def trickle() -> None:
        # One byte every 0.2 s: a per-recv timeout would never fire; the head deadline does.
        try:
            for b in b"GET /api/state HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: " + b"a" * 200:
                trickler.send(bytes([b]))
                time.sleep(0.2)
        except OSError:
            pass

    threading.Thread(target=trickle, daemon=True).start()

    # While the attack holds its four places, another host is served at once.
    code, _, body = request(srv, "/api/state", source=OTHER_HOST, timeout=header_s + MARGIN_S)
    assert code == 200 and json.loads(body)["robot"]
    assert srv.peak_threads <= 8
    assert threading.active_count() - threads_before <= 8 + 1, "one thread per admitted conn"

    # Each attacker is answered 503 at once or, admitted (four at a time, as places free up),
    # cut off with 408 once its head is header_timeout_s late; none is held longer.
    results = [read_until_closed(s, header_s + MARGIN_S) for s in attackers]
    statuses = [status_of(d) for d, _ in results]
    cut = statuses.count(408)
    assert cut >= 4 and cut + statuses.count(503) == 150, statuses
    for (data, closed_at), code in zip(results, statuses, strict=True):
        if code == 408:
            assert closed_at - t0 >= header_s * 0.9
        else:
            assert b"busy" in data and b"4 connections open from 127.0.0.1" in data
    # Four attackers, the trickler and the other host's request: never more threads than that.
    assert srv.peak_threads <= 4 + 2
    data, closed_at = read_until_closed(trickler, header_s + MARGIN_S)
    assert status_of(data) == 408
    assert header_s * 0.9 <= closed_at - trickle_t0 <= header_s + MARGIN_S
    for s in [*attackers, trickler]:
        s.close()

    wait_for(lambda: srv.connections == 0, MARGIN_S, "every connection to be released")
    errors = srv.state.snapshot()["errors"]["by_source"]
    assert errors["http.slow_request"] == cut + 1 and errors["http.busy"] == 150 - cut
    assert request(srv, "/api/state")[0] == 200, "served again once the attack is cut off"


def test_an_idle_keep_alive_connection_is_closed_quietly(serve: Serve) -> None:
    header_s = 0.5
    srv = serve(header_timeout_s=header_s)
    s = raw(srv)
    t0 = time.monotonic()
    s.sendall(f"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1:{srv.port}\r\n\r\n".encode())
    data, closed_at = read_until_closed(s, header_s + MARGIN_S)
    s.close()
    assert status_of(data) == 200 and data.endswith(b"ok\n"), "one answer, no 408 when idle"
    assert header_s * 0.9 <= closed_at - t0 <= header_s + MARGIN_S
    assert "http.slow_request" not in srv.state.snapshot()["errors"]["by_source"]


def test_event_streams_do_not_starve_requests_and_stalled_ones_are_closed(serve: Serve) -> None:
    write_s = 1.0
    srv = serve(write_timeout_s=write_s, update_hz=60, max_clients=3, max_clients_per_host=2)
    events = f"GET /api/events HTTP/1.1\r\nHost: 127.0.0.1:{srv.port}\r\n\r\n".encode()
    t0 = time.monotonic()
    stalled = []
    for _ in range(2):  # pages that open the stream and never read it
        s = raw(srv, rcvbuf=4096)
        s.sendall(events)
        stalled.append(s)
    wait_for(lambda: srv.streams == 2, MARGIN_S, "two event streams")

    # This host has its two pages: a third is refused, another host still gets one.
    code, _, body = request(srv, "/api/events", timeout=write_s + MARGIN_S)
    assert code == 503 and b"2 pages open from 127.0.0.1" in body
    other = raw(srv, source=OTHER_HOST)
    other.sendall(events)
    other.settimeout(write_s + MARGIN_S)
    assert other.recv(64).startswith(b"HTTP/1.1 200"), "another host's page is admitted"
    # Pages, API calls and images have their own places: streams never lock them out.
    for path in ("/", "/api/state", "/api/history", "/healthz"):
        assert request(srv, path, timeout=write_s + MARGIN_S)[0] == 200, path
    other.close()

    # A stalled page fills its send buffer (STREAM_SNDBUF_BYTES, doubled by the kernel) and its
    # tiny receive buffer, then the next write blocks for write_timeout_s and the stream ends.
    push_bytes = len(srv.state.snapshot_json()) + 32
    fill_s = 4 * STREAM_SNDBUF_BYTES / (push_bytes * srv.config.update_hz)
    bound = fill_s + write_s + MARGIN_S
    wait_for(lambda: srv.streams == 0, bound, f"stalled streams to be closed within {bound:.1f} s")
    assert time.monotonic() - t0 >= write_s
    code, headers, _ = request_stream_head(srv)
    assert code == 200 and headers["content-type"] == "text/event-stream"
    for s in stalled:
        s.close()


def request_stream_head(srv: DashboardHTTPServer) -> tuple[int, dict[str, str], None]:
    conn = http.client.HTTPConnection("127.0.0.1", srv.port, timeout=MARGIN_S)
    try:
        conn.request("GET", "/api/events")
        r = conn.getresponse()
        return r.status, {k.lower(): v for k, v in r.getheaders()}, None
    finally:
        conn.close()


# ------------------------------------------------------------------------------ Host header


def test_host_header_must_be_on_the_allow_list(serve: Serve) -> None:
    srv = serve(allow_hosts=("wheelchair.local", "proxy.example:443"))
    p = srv.port
    for host in (f"127.0.0.1:{p}", f"localhost:{p}", f"LOCALHOST.:{p}", f"[::1]:{p}"):
        assert request(srv, "/api/state", host=host)[0] == 200, host
    assert request(srv, "/healthz", host=f"wheelchair.local:{p}")[0] == 200
    assert request(srv, "/healthz", host="proxy.example")[0] == 200, "a proxy on 443"
    assert request(srv, "/healthz", host="proxy.example:443")[0] == 200
    for host in (
        f"attacker.example:{p}",  # a rebinding page: its own name, resolved to 127.0.0.1
        f"localhost:{p + 1}",  # the right name on another port
        "127.0.0.1",  # no port means 80
        f"wheelchair.local.attacker.example:{p}",
        f"127.0.0.1:{p}@attacker.example",
        "",
    ):
        code, headers, body = request(srv, "/api/frame/color.jpg", host=host)
        assert code == 421, host
        assert b"is not allowed" in body and b"--allow-host" in body
        assert headers["content-type"].startswith("text/plain")
    assert request(srv, "/", host=f"attacker.example:{p}")[0] == 421, "the page too"
    assert srv.state.snapshot()["errors"]["by_source"]["http.host"] == 7


def test_a_wildcard_bind_accepts_addresses_but_not_foreign_names(serve: Serve) -> None:
    srv = serve(host="0.0.0.0")
    p = srv.port
    assert request(srv, "/healthz", host=f"192.168.1.20:{p}")[0] == 200, "typed by the user"
    assert request(srv, "/healthz", host=f"[fe80::1]:{p}")[0] == 200
    assert request(srv, "/healthz", host=f"attacker.example:{p}")[0] == 421
    assert request(srv, "/healthz", host=f"192.168.1.20:{p + 1}")[0] == 421


def test_the_bind_name_and_any_host_are_accepted(serve: Serve) -> None:
    srv = serve(host="localhost")
    assert request(srv, "/healthz", host=f"localhost:{srv.port}")[0] == 200
    srv = serve(allow_hosts=("*",))
    assert request(srv, "/healthz", host="anything.example")[0] == 200


# ------------------------------------------------------------------------------------ token


def test_the_token_guards_the_api_and_the_stream(
    serve: Serve, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.DEBUG, logger="wheelchair_perception.clients.dashboard")
    srv = serve(token=SecretStr(TOKEN))
    # The page's own files carry no data: they load without it, and then carry it.
    for path in ("/", "/static/app.js", "/static/style.css", "/api/depth-legend.png", "/healthz"):
        assert request(srv, path)[0] == 200, path
    for path in ("/api/state", "/api/history", "/api/frame/color.jpg", "/api/events"):
        code, headers, body = request(srv, path)
        assert code == 401, path
        assert headers["www-authenticate"].startswith("Bearer")
        assert b"no token" in body and b"#token=" in body
    bad = request(srv, "/api/state", headers={"Authorization": "Bearer wrong-token-of-some-len"})
    assert bad[0] == 401 and b"a wrong token" in bad[2]
    assert request(srv, f"/api/state?token={TOKEN}x")[0] == 401
    assert request(srv, "/api/state", headers={"Authorization": f"Basic {TOKEN}"})[0] == 401

    ok = request(srv, "/api/state", headers={"Authorization": f"Bearer {TOKEN}"})
    assert ok[0] == 200 and json.loads(ok[2])["robot"]
    assert (
        request(srv, "/api/frame/depth.jpg", headers={"Authorization": f"bearer {TOKEN}"})[0] == 204
    ), "no frame yet, but authorized"
    # EventSource cannot set headers: the stream takes ?token=.
    conn = http.client.HTTPConnection("127.0.0.1", srv.port, timeout=MARGIN_S)
    try:
        conn.request("GET", f"/api/events?token={TOKEN}")
        r = conn.getresponse()
        assert r.status == 200 and r.getheader("Content-Type") == "text/event-stream"
        assert r.fp.readline() == b"retry: 1000\n"
    finally:
        conn.close()
    errors = srv.state.snapshot()["errors"]["by_source"]
    assert errors["http.auth"] == 7
    logged = "\n".join(r.getMessage() for r in caplog.records)
    assert "token=***" in logged
    assert TOKEN not in logged, "the token never reaches the log"


def test_exposure_beyond_loopback_without_a_token_is_flagged() -> None:
    for host in ("0.0.0.0", "::", "", "192.168.1.20", "wheelchair.local"):
        assert DashboardConfig(host=host).exposed, host
        warning = exposure_warning(DashboardConfig(host=host), 8080)
        assert warning is not None and "without a token" in warning
    for host in ("127.0.0.1", "127.0.0.5", "::1", "[::1]", "localhost"):
        assert not DashboardConfig(host=host).exposed, host
        assert exposure_warning(DashboardConfig(host=host), 8080) is None
    assert exposure_warning(DashboardConfig(host="0.0.0.0", token=SecretStr(TOKEN)), 80) is None


# ------------------------------------------------------------------- configuration and CLI


def test_token_sources_and_their_order(tmp_path: Path) -> None:
    token_file = tmp_path / "token"
    token_file.write_text(f"  {TOKEN}  \nignored second line\n")
    token_file.chmod(0o600)
    assert secret(DashboardConfig.load(token_file=token_file)) == TOKEN
    other = "fedcba9876543210-other"
    assert secret(DashboardConfig.load(token=other, token_file=token_file)) == other
    cfg_file = tmp_path / "dash.json"
    cfg_file.write_text(json.dumps({"token_file": str(token_file)}))
    assert secret(DashboardConfig.load(cfg_file)) == TOKEN
    assert secret(DashboardConfig.load(cfg_file, token=other)) == other, "the flag wins"
    assert DashboardConfig.load().token is None

    with pytest.raises(ConfigError, match="shorter than 16 characters") as info:
        DashboardConfig.load(token="hunter2")
    assert "hunter2" not in str(info.value), "the token is never echoed"
    with pytest.raises(ConfigError, match="cannot read"):
        DashboardConfig.load(token_file=tmp_path / "missing")
    (tmp_path / "empty").write_text("\n")
    with pytest.raises(ConfigError, match="first line is empty"):
        DashboardConfig.load(token_file=tmp_path / "empty")
    with pytest.raises(ConfigError, match="allow_hosts"):
        DashboardConfig.load(allow_hosts=("two words",))
    with pytest.raises(ConfigError, match="brackets"):
        DashboardConfig.load(allow_hosts=("fe80::1",))


def secret(cfg: DashboardConfig) -> str | None:
    return None if cfg.token is None else cfg.token.get_secret_value()


def test_cli_errors_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    for argv, words in (
        (["--token", "short-secret"], "shorter than 16"),
        (["--token-file", str(tmp_path / "missing")], "cannot read"),
        (["--allow-host", "bad host"], "not a host name"),
        (["--robot", "bad/robot"], "robot"),
    ):
        assert main([*argv, "--port", "0"]) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) >= 1 and err[-1].startswith("perception dashboard: error: "), err
        assert words in err[-1] and "short-secret" not in err[-1] and "Traceback" not in err[-1]


def start_process(tmp_path: Path, *args: str) -> tuple[subprocess.Popen[bytes], Path, str]:
    log = tmp_path / "dashboard.log"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = perception(
        "dashboard", "--port", "0", "--listen", endpoint, "--log-level", "INFO", *args, log=log
    )
    try:
        url = wait_for_url(proc, log, 60)
    except BaseException:
        stop(proc, signal.SIGTERM)
        raise
    return proc, log, url


def test_a_dashboard_beyond_loopback_without_a_token_warns(tmp_path: Path) -> None:
    proc, log, url = start_process(tmp_path, "--host", "0.0.0.0")
    try:
        with urllib.request.urlopen(url + "api/state", timeout=MARGIN_S) as r:
            assert r.status == 200, "no token: open, but warned"
    finally:
        assert stop(proc, signal.SIGTERM) == 0
    text = log.read_text()
    assert re.search(
        r"^perception dashboard: warning: listening on 0\.0\.0\.0:\d+ without a "
        r"token",
        text,
        re.M,
    ), text
    assert re.search(
        r"WARNING \S*clients\.dashboard\.server event=unauthenticated_exposure",
        text,
    )


def test_a_token_from_the_environment_guards_a_real_process(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv(TOKEN_ENV, TOKEN)
    proc, log, url = start_process(tmp_path, "--host", "0.0.0.0")
    try:
        with pytest.raises(urllib.error.HTTPError) as info:
            urllib.request.urlopen(url + "api/state", timeout=MARGIN_S)
        assert info.value.code == 401
        req = urllib.request.Request(
            url + "api/state", headers={"Authorization": f"Bearer {TOKEN}"}
        )
        with urllib.request.urlopen(req, timeout=MARGIN_S) as r:
            assert r.status == 200 and json.loads(r.read())["robot"]
    finally:
        assert stop(proc, signal.SIGTERM) == 0
    text = log.read_text()
    assert "unauthenticated_exposure" not in text and "dashboard: warning" not in text, text
    assert "token=yes" in text and TOKEN not in text
