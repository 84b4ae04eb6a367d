"""Enrolment from the page, end to end: a real dashboard process, Zenoh on loopback, Chromium.

A synthetic pass round a cabinet plays on the camera key; in the page a box is dragged round
the cabinet on the live colour image, a 3 s pass is recorded, the kept views appear as
thumbnails, and confirming writes the model folder the dashboard was given (a copy of the
room model: the new class is added to its classes).
"""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import zenoh
from wheelchair_perception.bench.screenshot import CHROMIUM, CHROMIUM_ARGS
from wheelchair_perception.clients.dashboard.config import TOKEN_ENV
from wheelchair_perception.plumbing.bus import zenoh_config
from wheelchair_perception.schemas import keys
from wheelchair_perception.schemas.wire import encode

from tests.helpers import free_port, perception, stop

from .enroll_pass import CABINET_BOX, Player, cabinet_frames
from .helpers import wait_for_url

pytestmark = pytest.mark.skipif(
    not Path(CHROMIUM).exists(), reason=f"{CHROMIUM} missing (Debian package chromium)"
)
sync_api = pytest.importorskip("playwright.sync_api", reason="playwright not installed")

TOKEN = "enroll-browser-token-0123456789"
LABEL = "my_cabinet"
#: Recording (3 s) plus `perception enroll` in a child (imports, find, follow, add the class
#: to the room model: about 10 s on a quiet machine), with a wide margin for a loaded one.
ENROL_TIMEOUT_MS = 240_000


@dataclass
class Running:
    proc: subprocess.Popen[bytes]
    url: str
    endpoint: str
    log: Path
    model: Path


@pytest.fixture()
def dashboard(tmp_path: Path, room_model: Path) -> Iterator[Running]:
    model = tmp_path / "model"
    shutil.copytree(room_model, model)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    log = tmp_path / "dashboard.log"
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv(TOKEN_ENV, TOKEN)
        proc = perception(
            "dashboard",
            "--port",
            "0",
            "--listen",
            endpoint,
            "--enroll-model",
            str(model),
            "--log-level",
            "INFO",
            log=log,
        )
    try:
        yield Running(proc, wait_for_url(proc, log, 30), endpoint, log, model)
    finally:
        code = stop(proc, signal.SIGTERM)
        assert code == 0, log.read_text()[-3000:]


@pytest.fixture()
def player(dashboard: Running) -> Iterator[Player]:
    cabinet_frames()  # rendered before the clock of any wait starts
    zenoh.init_log_from_env_or("error")
    session = zenoh.open(zenoh_config(connect=[dashboard.endpoint]))
    pub = session.declare_publisher(keys.camera_rgbd())
    p = Player(lambda frame: pub.put(encode(frame)), rate_hz=10.0)
    try:
        yield p.start()
    finally:
        p.close()
        pub.undeclare()
        session.close()


@pytest.fixture()
def page(dashboard: Running, player: Player, tmp_path: Path) -> Iterator[Any]:
    with sync_api.sync_playwright() as p:
        ctx = p.chromium.launch_persistent_context(
            str(tmp_path / "chromium-profile"),
            executable_path=CHROMIUM,
            args=CHROMIUM_ARGS,
            headless=True,
            viewport={"width": 1400, "height": 1100},
            bypass_csp=True,  # Playwright's waits evaluate strings; the page keeps its CSP
        )
        try:
            pg = ctx.pages[0] if ctx.pages else ctx.new_page()
            errors: list[str] = []
            pg.on("pageerror", lambda exc: errors.append(str(exc)))
            pg.goto(f"{dashboard.url}#token={TOKEN}")
            pg.wait_for_function(
                "dashboard.frameSeq !== null && dashboard.enroll.polls > 0", timeout=30_000
            )
            yield pg
            assert not errors, f"JavaScript errors on the page: {errors}"
        finally:
            ctx.close()


def _drag_box(page: Any, box: tuple[float, float, float, float]) -> None:
    """Drag ``box`` (image pixels) on the colour canvas, as a user would."""
    width, height = page.evaluate("[dashboard.state.frame.width, dashboard.state.frame.height]")
    r = page.locator("#color").bounding_box()

    def at(u: float, v: float) -> tuple[float, float]:
        return r["x"] + u / width * r["width"], r["y"] + v / height * r["height"]

    page.click("#enroll-draw")
    page.mouse.move(*at(box[0], box[1]))
    page.mouse.down()
    page.mouse.move(*at((box[0] + box[2]) / 2, (box[1] + box[3]) / 2), steps=4)
    page.mouse.move(*at(box[2], box[3]), steps=4)
    page.mouse.up()


def test_enrol_from_the_page(page: Any, dashboard: Running, player: Player) -> None:
    base_classes = json.loads((dashboard.model / "manifest.json").read_text())["classes"]
    assert LABEL not in base_classes
    page.wait_for_function("dashboard.enroll.status.available === true", timeout=10_000)
    _drag_box(page, CABINET_BOX)
    drawn = page.evaluate("dashboard.enroll.box")
    # The canvas is smaller than the image: a CSS pixel is more than one image pixel.
    assert all(abs(a - b) <= 3 for a, b in zip(drawn, CABINET_BOX, strict=True)), drawn
    page.fill("#enroll-label", LABEL)
    page.fill("#enroll-seconds", "3")
    page.click("#enroll-record")
    player.go()  # the camera starts round the cabinet as the pass is recorded
    page.wait_for_function(
        "['ready', 'failed'].includes(document.getElementById('enroll-state').textContent)",
        timeout=ENROL_TIMEOUT_MS,
    )
    job = page.evaluate("dashboard.enroll.status.job")
    assert job["state"] == "ready", (job, dashboard.log.read_text()[-3000:])
    assert job["box"] == pytest.approx(drawn, abs=0.1), "the drawn box went to the enroll command"
    assert job["summary"]["found_by"] == "box" and job["summary"]["label"] == LABEL
    assert job["frames"] >= 10, job["frames"]
    views = job["summary"]["views"]
    assert views >= 2 and job["thumbs"] == views, job["summary"]
    page.wait_for_function(
        f"[...document.querySelectorAll('#enroll-thumbs img')]"
        f".filter((i) => i.complete && i.naturalWidth > 0).length === {views}",
        timeout=15_000,
    )
    assert "views kept" in page.inner_text("#enroll-summary")
    stages = page.inner_text("#enroll-stages")
    for stage in ("record", "find", "follow", "train", "save"):
        assert stage in stages, stages
    # Nothing is written before the user confirms.
    assert json.loads((dashboard.model / "manifest.json").read_text())["classes"] == base_classes
    page.click("#enroll-confirm")
    page.wait_for_function(
        "['done', 'failed'].includes(document.getElementById('enroll-state').textContent)",
        timeout=ENROL_TIMEOUT_MS,
    )
    job = page.evaluate("dashboard.enroll.status.job")
    assert job["state"] == "done", job
    classes = json.loads((dashboard.model / "manifest.json").read_text())["classes"]
    assert classes == sorted([*base_classes, LABEL]) or set(classes) == {*base_classes, LABEL}
    switch = page.inner_text("#enroll-switch")
    assert job["model_id"] in switch
    # No service runs here: the reload query finds nobody, and the page says so.
    assert "no service answered" in switch, switch
    assert not [p for p in dashboard.model.parent.iterdir() if p.name.startswith(".model")]
    page.wait_for_function(
        f"document.getElementById('enroll-meta').textContent.includes('{LABEL}')",
        timeout=10_000,
    )
