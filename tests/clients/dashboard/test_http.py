"""The dashboard's HTTP layer in-process: pages, JSON, images, the event stream, limits."""

from __future__ import annotations

import http.client
import json
import threading
from collections.abc import Iterator

import pytest
from wheelchair_perception.clients.dashboard.config import DashboardConfig
from wheelchair_perception.clients.dashboard.feed import demo_detections, numpy_frame
from wheelchair_perception.clients.dashboard.httpd import DashboardHTTPServer
from wheelchair_perception.clients.dashboard.server import main
from wheelchair_perception.clients.dashboard.state import DashboardState
from wheelchair_perception.schemas.wire import encode


@pytest.fixture()
def server() -> Iterator[DashboardHTTPServer]:
    state = DashboardState(DashboardConfig(port=0, max_clients=1, update_hz=20))
    srv = DashboardHTTPServer(("127.0.0.1", 0), state)
    t = threading.Thread(target=srv.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    t.start()
    yield srv
    srv.stopping.set()
    srv.shutdown()
    srv.server_close()
    t.join(5)


def get(srv: DashboardHTTPServer, path: str) -> tuple[int, dict[str, str], bytes]:
    conn = http.client.HTTPConnection("127.0.0.1", srv.port, timeout=5)
    try:
        conn.request("GET", path)
        r = conn.getresponse()
        return r.status, {k.lower(): v for k, v in r.getheaders()}, r.read()
    finally:
        conn.close()


def test_page_and_static_files(server: DashboardHTTPServer) -> None:
    code, headers, body = get(server, "/")
    assert code == 200 and b"/static/app.js" in body
    assert "default-src 'self'" in headers["content-security-policy"]
    assert b"http://" not in body and b"https://" not in body, "nothing external on the page"
    for path, ctype in (("/static/app.js", "javascript"), ("/static/style.css", "css")):
        code, headers, body = get(server, path)
        assert code == 200 and ctype in headers["content-type"] and body
        assert b"http://" not in body and b"https://" not in body
    assert get(server, "/static/../server.py")[0] == 404
    assert get(server, "/nope")[0] == 404
    code, headers, body = get(server, "/api/depth-legend.png")
    assert code == 200 and body[:4] == b"\x89PNG"


def test_state_and_images(server: DashboardHTTPServer) -> None:
    assert get(server, "/api/frame/color.jpg")[0] == 204, "no frame yet"
    frame = numpy_frame(12)
    server.state.on_frame(encode(frame))
    server.state.on_detections(encode(demo_detections(12, frame)))
    code, headers, body = get(server, "/api/frame/color.jpg")
    assert code == 200 and headers["content-type"] == "image/jpeg" and body[:2] == b"\xff\xd8"
    assert headers["x-frame-seq"] == "12" and headers["x-frame-rev"] == "1"
    assert get(server, "/api/frame/depth.jpg")[0] == 200
    code, _, body = get(server, "/api/state")
    snap = json.loads(body)
    assert code == 200 and snap["frame"]["seq"] == 12
    assert [d["label"] for d in snap["detections"]["items"]] == ["door", "desk"]
    code, _, body = get(server, "/api/history")
    assert code == 200 and json.loads(body)["components"] == {}


def test_event_stream_and_client_limit(server: DashboardHTTPServer) -> None:
    conn = http.client.HTTPConnection("127.0.0.1", server.port, timeout=5)
    try:
        conn.request("GET", "/api/events")
        r = conn.getresponse()
        assert r.status == 200 and r.getheader("Content-Type") == "text/event-stream"
        events: list[tuple[str, dict]] = []
        kind = ""
        while len(events) < 4:
            line = r.fp.readline().decode()
            if line.startswith("event: "):
                kind = line[7:].strip()
            elif line.startswith("data: "):
                events.append((kind, json.loads(line[6:])))
        # The history goes out once on connect, then again only when a history changed.
        assert [k for k, _ in events] == ["state", "history", "state", "state"]
        assert all("frame" in e for k, e in events if k == "state")
        # max_clients=1: a second page is turned away instead of piling up threads.
        assert get(server, "/api/events")[0] == 503
    finally:
        conn.close()


def test_cli_rejects_a_bad_robot_id() -> None:
    assert main(["--robot", "bad/robot", "--port", "0"]) == 2
