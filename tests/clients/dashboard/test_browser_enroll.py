"""Enrolment from the page, end to end: real processes, Zenoh on loopback, Chromium.

A synthetic pass round a cabinet plays on the camera key; in the page a box is dragged round
the cabinet on the live colour image, a 3 s pass is recorded, the kept views appear as
thumbnails, and confirming writes the model folder the dashboard was given (a copy of the
room model: the new class is added to its classes). A real ``perception serve`` on that folder
switches to the new model (the dashboard's reload query, and its folder watch) and then
recognizes the cabinet under its new label.
"""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from wheelchair_perception.bench.screenshot import CHROMIUM, CHROMIUM_ARGS
from wheelchair_perception.clients.dashboard.config import TOKEN_ENV
from wheelchair_perception.clients.dashboard.enroll_files import model_id
from wheelchair_perception.schemas import keys
from wheelchair_perception.schemas.wire import encode

from tests.helpers import Listener, perception, start_serve, stop, wait_for, wait_ready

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
#: The dashboard's wait for the service's reload reply (its --config): fresh workers load the
#: model first (about 13 s on the loaded 2-core machine; the serve's own bound is 180 s).
RELOAD_TIMEOUT_S = 200.0
#: The new class recognized after the switch: a recognizer's turn on the repeated last frame
#: of the pass (one of the kept views' viewpoints), with a wide margin.
DETECTION_TIMEOUT_S = 120.0


@dataclass
class Running:
    proc: subprocess.Popen[bytes]
    url: str
    log: Path
    model: Path


@pytest.fixture()
def model(tmp_path: Path, room_model: Path) -> Path:
    """The serve's model folder, which the dashboard enrols into: a copy of the room model."""
    folder = tmp_path / "models" / "room"
    shutil.copytree(room_model, folder)
    return folder


@pytest.fixture()
def serve(model: Path, hub: Listener, tmp_path: Path) -> Iterator[subprocess.Popen[bytes]]:
    config = {"workers": 2, "metrics_period_s": 0.5, "watch_model": True}
    proc = start_serve(model, hub, tmp_path, config=config)
    try:
        wait_ready(hub, 2, proc, tmp_path / "serve.log")
        yield proc
    finally:
        stop(proc, signal.SIGINT, timeout_s=60)


@pytest.fixture()
def dashboard(
    tmp_path: Path, model: Path, hub: Listener, serve: subprocess.Popen[bytes]
) -> Iterator[Running]:
    log = tmp_path / "dashboard.log"
    config = tmp_path / "dashboard.json"
    config.write_text(json.dumps({"enroll_reload_timeout_s": RELOAD_TIMEOUT_S}))
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv(TOKEN_ENV, TOKEN)
        proc = perception(
            "dashboard",
            "--port",
            "0",
            "--config",
            str(config),
            "--connect",
            hub.endpoint,
            "--enroll-model",
            str(model),
            "--log-level",
            "INFO",
            log=log,
        )
    try:
        yield Running(proc, wait_for_url(proc, log, 30), log, model)
    finally:
        code = stop(proc, signal.SIGTERM)
        assert code == 0, log.read_text()[-3000:]


@pytest.fixture()
def player(hub: Listener) -> Iterator[Player]:
    cabinet_frames()  # rendered before the clock of any wait starts
    pub = hub.session.declare_publisher(keys.camera_rgbd())
    p = Player(lambda frame: pub.put(encode(frame)), rate_hz=10.0)
    try:
        yield p.start()
    finally:
        p.close()
        pub.undeclare()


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


#: Sampled on every animation frame for this long while the page updates (stage timings,
#: detection rows): the window spans many updates at the player's 10 Hz.
LAYOUT_WINDOW_MS = 2000

_LAYOUT_SAMPLES = """(ms) => new Promise((done) => {
  const seen = new Set(), t0 = performance.now(), u0 = dashboard.updates;
  const tick = () => {
    const r = document.getElementById("color").getBoundingClientRect();
    seen.add(`${document.body.scrollHeight} ${Math.round(r.top + window.scrollY)}`);
    if (performance.now() - t0 < ms) requestAnimationFrame(tick);
    else done([[...seen], dashboard.updates - u0]);
  };
  tick();
})"""


def _layout_holds_still(page: Any) -> None:
    """The page's height and the colour image's place on it do not change while the figures do:
    a scrolled page whose height changes moves the image under a pointer drawing a box (the
    stage-timing legend's line count once did, between tracked and full frames)."""
    seen, updates = page.evaluate(_LAYOUT_SAMPLES, LAYOUT_WINDOW_MS)
    assert updates > 0, "the page did not update while its layout was watched"
    assert len(seen) == 1, f"page height / image top changed as the page updated: {seen}"


def _drag_box(page: Any, box: tuple[float, float, float, float]) -> None:
    """Drag ``box`` (image pixels) on the colour canvas, as a user would: aiming at the image
    where it is at each step (the status line above the grid wraps as its figures change
    width, moving the canvas; measured once, the drag had landed 40 px off or missed it)."""
    width, height = page.evaluate("[dashboard.state.frame.width, dashboard.state.frame.height]")

    def at(u: float, v: float) -> tuple[float, float]:
        r = page.locator("#color").bounding_box()
        return r["x"] + u / width * r["width"], r["y"] + v / height * r["height"]

    page.click("#enroll-draw")
    page.mouse.move(*at(box[0], box[1]))
    page.mouse.down()
    page.mouse.move(*at((box[0] + box[2]) / 2, (box[1] + box[3]) / 2), steps=4)
    page.mouse.move(*at(box[2], box[3]), steps=4)
    page.mouse.up()


def test_enrol_from_the_page_and_the_service_switches(
    page: Any, dashboard: Running, player: Player, hub: Listener, tmp_path: Path
) -> None:
    base_classes = json.loads((dashboard.model / "manifest.json").read_text())["classes"]
    assert LABEL not in base_classes
    page.wait_for_function("dashboard.enroll.status.available === true", timeout=10_000)
    _layout_holds_still(page)
    _drag_box(page, CABINET_BOX)
    drawn = page.evaluate("dashboard.enroll.box")
    # The canvas is smaller than the image: a CSS pixel is more than one image pixel.
    assert all(abs(a - b) <= 3 for a, b in zip(drawn, CABINET_BOX, strict=True)), drawn
    # A refused request is said on the page (here: no label), and nothing starts.
    page.click("#enroll-record")
    page.wait_for_selector("#enroll-refused:not([hidden])", timeout=10_000)
    assert "label ''" in page.inner_text("#enroll-refused")
    page.fill("#enroll-label", LABEL)
    page.fill("#enroll-seconds", "3")
    page.click("#enroll-record")
    t_record = time.monotonic()
    player.go()  # the camera starts round the cabinet as the pass is recorded
    # The page stays live while the pass is enrolled (the work is in another process).
    page.wait_for_function(
        "document.getElementById('enroll-state').textContent === 'enrolling'", timeout=30_000
    )
    updates, seq = page.evaluate("[dashboard.updates, dashboard.frameSeq]")
    page.wait_for_function(
        f"dashboard.updates > {updates} + 10 && dashboard.frameSeq > {seq}", timeout=30_000
    )
    page.wait_for_function(
        "['ready', 'failed'].includes(document.getElementById('enroll-state').textContent)",
        timeout=ENROL_TIMEOUT_MS,
    )
    t_ready = time.monotonic()
    assert page.locator("#enroll-refused").is_hidden(), "the refusal is gone once one succeeds"
    job = page.evaluate("dashboard.enroll.status.job")
    assert job["state"] == "ready", (job, dashboard.log.read_text()[-3000:])
    assert job["box"] == pytest.approx(drawn, abs=0.1), "the drawn box went to the enroll command"
    assert job["summary"]["found_by"] == "box" and job["summary"]["label"] == LABEL
    assert job["frames"] >= 5, job["frames"]  # 26-29 of the 30 offered at load 12-15
    views = job["summary"]["views"]
    assert views >= 2 and job["thumbs"] == views, job["summary"]
    page.wait_for_function(
        f"[...document.querySelectorAll('#enroll-thumbs img')]"
        f".filter((i) => i.complete && i.naturalWidth > 0).length === {views}",
        timeout=15_000,
    )
    text = page.inner_text("#enroll-summary")
    assert "views kept" in text
    size = job["summary"]["size_lwh_m"]  # measured from the kept views' boxes
    assert size is not None and " × ".join(f"{v:.2f}" for v in size) in text, text
    stages = page.inner_text("#enroll-stages")
    for stage in ("record", "find", "follow", "train", "save"):
        assert stage in stages, stages
    # Nothing is written before the user confirms.
    assert json.loads((dashboard.model / "manifest.json").read_text())["classes"] == base_classes
    page.click("#enroll-confirm")
    t_confirm = time.monotonic()
    page.wait_for_function(
        "['done', 'failed'].includes(document.getElementById('enroll-state').textContent)",
        timeout=ENROL_TIMEOUT_MS,
    )
    t_done = time.monotonic()
    job = page.evaluate("dashboard.enroll.status.job")
    assert job["state"] == "done", job
    classes = json.loads((dashboard.model / "manifest.json").read_text())["classes"]
    assert set(classes) == {*base_classes, LABEL}
    assert not [p for p in dashboard.model.parent.iterdir() if p.name.startswith(".")]
    # The service answered the reload query once its new workers served the new model.
    reload = job["reload"]
    serve_log = (tmp_path / "serve.log").read_text()
    assert reload["answered"] and reload["ok"], (reload, serve_log[-3000:])
    assert reload["model_id"] == job["model_id"] == model_id(dashboard.model)
    switch = page.inner_text("#enroll-switch")
    assert f"the service switched to {job['model_id']}" in switch, switch
    assert "event=model_swapped" in serve_log
    page.wait_for_function(
        f"document.getElementById('enroll-meta').textContent.includes('{LABEL}')",
        timeout=10_000,
    )

    # And it recognizes the cabinet by its new name (the camera rests at the pass's end).
    def recognized() -> bool:
        with hub.lock:
            return any(d.label == LABEL for ds in hub.sets[-50:] for d in ds.detections)

    wait_for(recognized, DETECTION_TIMEOUT_S, f"a detection labelled {LABEL}")
    print(
        f"record {job['seconds']:g} s + enrol: ready {t_ready - t_record:.1f} s after Record "
        f"({job['frames']} frames, {views} views); confirm -> service switched (page shows "
        f"done) {t_done - t_confirm:.1f} s; first '{LABEL}' detection seen "
        f"{time.monotonic() - t_done:.1f} s after that"
    )
