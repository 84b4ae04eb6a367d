"""Enrolment from the dashboard, in-process: the API's refusals and a job's failures.

The whole path (a box drawn on the live image, thumbnails, confirm, the model folder) is
`test_browser_enroll.py`, in Chromium.
"""

from __future__ import annotations

import contextlib
import http.client
import json
import os
import subprocess
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from pydantic import SecretStr
from wheelchair_perception.clients.dashboard.config import DashboardConfig
from wheelchair_perception.clients.dashboard.enroll import Enroller
from wheelchair_perception.clients.dashboard.enroll_reload import request_reload
from wheelchair_perception.clients.dashboard.feed import numpy_frame
from wheelchair_perception.clients.dashboard.httpd import DashboardHTTPServer
from wheelchair_perception.clients.dashboard.server import main
from wheelchair_perception.clients.dashboard.state import DashboardState
from wheelchair_perception.schemas import keys
from wheelchair_perception.schemas.control import ReloadReply, ReloadRequest
from wheelchair_perception.schemas.wire import decode, encode

from tests.helpers import Listener, wait_for

TOKEN = "enroll-test-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
#: A failed job's end: the enroll child's start (imports) and its quick refusal, on a loaded
#: machine, with a wide margin.
CHILD_S = 120.0


@dataclass
class Api:
    srv: DashboardHTTPServer
    enroller: Enroller
    model: Path

    def call(
        self, method: str, path: str, body: Any = None, *, auth: bool = True, ctype: str = ""
    ) -> tuple[int, dict[str, Any]]:
        conn = http.client.HTTPConnection("127.0.0.1", self.srv.port, timeout=10)
        headers = dict(AUTH) if auth else {}
        data = None
        if body is not None:
            data = json.dumps(body).encode()
            headers["Content-Type"] = ctype or "application/json"
        try:
            conn.request(method, path, body=data, headers=headers)
            r = conn.getresponse()
            raw = r.read()
            try:
                return r.status, json.loads(raw)
            except ValueError:
                return r.status, {"text": raw.decode()}
        finally:
            conn.close()

    def job(self) -> dict[str, Any]:
        code, doc = self.call("GET", "/api/enroll")
        assert code == 200
        return doc["job"]


def _serve(config: DashboardConfig) -> Iterator[Api]:
    state = DashboardState(config)
    enroller = Enroller(config, state)
    srv = DashboardHTTPServer(("127.0.0.1", 0), state, enroller)
    t = threading.Thread(target=srv.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    t.start()
    try:
        assert config.enroll_model is not None
        yield Api(srv, enroller, config.enroll_model)
    finally:
        enroller.close()
        srv.stopping.set()
        srv.shutdown()
        srv.server_close()
        t.join(5)


@pytest.fixture()
def api(tmp_path: Path) -> Iterator[Api]:
    config = DashboardConfig(port=0, token=SecretStr(TOKEN), enroll_model=tmp_path / "model")
    yield from _serve(config)


def test_enrolment_needs_the_token(api: Api, tmp_path: Path) -> None:
    body = {"label": "cabinet", "seconds": 1}
    code, doc = api.call("POST", "/api/enroll/start", body, auth=False)
    assert code == 401 and "access token" in doc["text"]
    assert api.call("GET", "/api/enroll", auth=False)[0] == 401
    assert api.job() is None, "nothing was started"
    # A dashboard without a token: enrolment is refused, saying how to turn it on.
    (tmp_path / "open").mkdir()
    config = DashboardConfig(port=0, enroll_model=tmp_path / "open" / "model")
    for open_api in _serve(config):
        code, doc = open_api.call("POST", "/api/enroll/start", body, auth=False)
        assert code == 403
        assert "needs the dashboard's access token" in doc["error"]
        assert "--token-file" in doc["error"]
        code, doc = open_api.call("GET", "/api/enroll", auth=False)
        assert code == 200 and doc["available"] is False and "token" in doc["why_not"]
    assert not (tmp_path / "open" / "model").exists()


def test_a_model_folder_without_a_parent_is_refused_at_start(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["--port", "0", "--enroll-model", str(tmp_path / "nope" / "model")]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "perception dashboard: error: " in err and "does not exist" in err


def test_enrolment_is_off_without_a_model_folder() -> None:
    state = DashboardState(DashboardConfig(port=0, token=SecretStr(TOKEN)))
    enroller = Enroller(state.config, state)
    assert enroller.why_not() is not None and "--enroll-model" in str(enroller.why_not())


@pytest.mark.parametrize(
    ("body", "message"),
    [
        ({"label": "cabinet", "box": [600, 10, 700, 200]}, "outside the 640x480 image"),
        ({"label": "cabinet", "box": [1, 2, 3]}, "expected four numbers"),
        ({"label": "cabinet", "box": [1, 2, 3, "x"]}, "expected four numbers"),
        ({"label": "../etc", "box": None}, "label '../etc'"),
        ({"label": "--model", "box": None}, "label '--model'"),
        ({"label": "cabinet", "seconds": 0}, "seconds 0: must be in"),
        ({"label": "cabinet", "seconds": 1000}, "must be in (0, 30]"),
    ],
)
def test_bad_requests_are_refused(api: Api, body: dict[str, Any], message: str) -> None:
    api.srv.state.on_frame(encode(numpy_frame(1)))  # the live image is 640x480
    code, doc = api.call("POST", "/api/enroll/start", body)
    assert code == 400 and message in doc["error"], doc
    assert api.job() is None
    assert api.srv.state.snapshot()["errors"]["by_source"]["http.enroll"] == 1


def test_a_form_post_and_unknown_jobs_are_refused(api: Api) -> None:
    code, doc = api.call("POST", "/api/enroll/start", {"label": "x"}, ctype="text/plain")
    assert code == 415 and "application/json" in doc["error"]
    code, doc = api.call("POST", "/api/enroll/confirm", {"job": 7})
    assert code == 404 and "no enrolment 7" in doc["error"]
    assert api.call("POST", "/api/enroll/nope", {"job": 7})[0] == 404


def test_no_frames_received(api: Api) -> None:
    code, doc = api.call("POST", "/api/enroll/start", {"label": "cabinet", "seconds": 0.5})
    assert code == 202 and doc["job"]["state"] == "recording"
    job_id = doc["job"]["id"]
    # Busy: a second enrolment waits for the first.
    code, doc = api.call("POST", "/api/enroll/start", {"label": "other", "seconds": 0.5})
    assert code == 409 and "recording" in doc["error"]
    wait_for(lambda: api.job()["state"] == "failed", 10, "the job to fail")
    job = api.job()
    assert "no frame on wheelchair/jiaolong/camera/rgbd in 0.5 s" in job["error"]
    assert api.call("POST", "/api/enroll/confirm", {"job": job_id})[0] == 409
    assert api.call("POST", "/api/enroll/discard", {"job": job_id})[0] == 200
    assert api.job() is None
    assert not api.model.exists()
    assert not [p for p in api.model.parent.iterdir() if p.name.startswith(".")], "work left"


def test_nothing_to_enrol_shows_the_enroll_error(api: Api) -> None:
    """Frames without an object the enroll command can find: its error reaches the page."""
    with _numpy_frames(api.srv.state):
        # A box on the plain wall above the moving block: no object in its depth.
        body = {"label": "wall", "box": [420, 20, 620, 110], "seconds": 1}
        assert api.call("POST", "/api/enroll/start", body)[0] == 202
        wait_for(lambda: api.job()["state"] in ("failed", "ready"), CHILD_S, "enroll to end")
    job = api.job()
    assert job["state"] == "failed", job
    assert job["frames"] >= 3
    stages = [s["stage"] for s in job["stages"]]
    assert stages[:4] == ["record", "enroll", "read", "find"], job["stages"]
    assert "no object in --box" in job["error"] or "nothing trackable" in job["error"], job
    assert not api.model.exists()


def test_the_reload_query_and_its_replies(hub: Listener) -> None:
    """What the page says after confirming: no service, a failed switch, a malformed reply."""
    key = keys.control_reload()
    got = request_reload(hub.session, keys.DEFAULT_ROBOT, 5.0)
    assert not got["answered"] and "no service answered on " + key in got["text"]

    answers: list[bytes] = []
    asked: list[ReloadRequest] = []

    def on_query(query: Any) -> None:
        asked.append(decode(bytes(query.payload.to_bytes()), ReloadRequest))
        query.reply(key, answers.pop(0))

    queryable = hub.session.declare_queryable(key, on_query)
    try:
        failed = ReloadReply(ok=False, model_id="room@0123456789ab", error="boom", switched_ns=None)
        answers += [encode(failed), b"\x93not a reply"]
        got = request_reload(hub.session, keys.DEFAULT_ROBOT, 5.0)
        assert got["answered"] and got["ok"] is False and got["model_id"] == "room@0123456789ab"
        assert got["text"] == "the service did not switch: boom (still serving room@0123456789ab)"
        got = request_reload(hub.session, keys.DEFAULT_ROBOT, 5.0)
        assert got["answered"] and got["ok"] is False and "malformed reply" in got["error"]
    finally:
        queryable.undeclare()
    # The request names no folder: the service reloads its own, which the dashboard wrote.
    assert [a.model_dir for a in asked] == [None, None]
    assert {a.requested_by for a in asked} == {"dashboard"}


@contextlib.contextmanager
def _numpy_frames(state: DashboardState) -> Iterator[None]:
    """The dashboard feed's synthetic frames (a plain block on a wall) into ``state``, 10 Hz."""
    stop = threading.Event()

    def play() -> None:
        seq = 1
        while not stop.is_set():
            state.on_frame(encode(numpy_frame(1).model_copy(update={"seq": seq})))
            seq += 1
            stop.wait(0.1)

    t = threading.Thread(target=play, daemon=True)
    t.start()
    try:
        yield
    finally:
        stop.set()
        t.join(5)


def _stopped_by_the_timeout(api: Api) -> None:
    with _numpy_frames(api.srv.state):
        assert api.call("POST", "/api/enroll/start", {"label": "x", "seconds": 0.5})[0] == 202
        wait_for(lambda: api.job()["state"] == "failed", CHILD_S, "the job to be stopped")
    assert api.job()["error"] == "perception enroll did not finish within 0.5 s"
    assert api.enroller._proc is None


def test_an_enrolment_that_takes_too_long_is_stopped(tmp_path: Path) -> None:
    """``enroll_timeout_s`` bounds the child (here shorter than its imports)."""
    config = DashboardConfig(
        port=0, token=SecretStr(TOKEN), enroll_model=tmp_path / "model", enroll_timeout_s=0.5
    )
    for api in _serve(config):
        _stopped_by_the_timeout(api)


def test_work_left_by_a_dashboard_that_is_gone_is_removed(tmp_path: Path) -> None:
    gone = subprocess.Popen(["true"])
    gone.wait()
    stale = tmp_path / f".model.enroll-{gone.pid}-3-abc"
    live = tmp_path / f".model.enroll-{os.getpid()}-1-def"
    other = tmp_path / ".model.tmp-123"
    for d in (stale, live, other):
        (d / "pass").mkdir(parents=True)
    config = DashboardConfig(port=0, token=SecretStr(TOKEN), enroll_model=tmp_path / "model")
    Enroller(config, DashboardState(config))
    assert not stale.exists() and live.exists() and other.exists()
