"""`perception dashboard` end to end: a real process, real Zenoh on loopback, headless Chromium.

The dashboard runs with an access token (from ``WHEELCHAIR_DASHBOARD_TOKEN``), so every test of
the page also shows that the page carries the token to its API calls and its event stream.
"""

from __future__ import annotations

import json
import signal
import subprocess
import time
import urllib.request
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import zenoh
from wheelchair_perception.bench.screenshot import CHROMIUM, CHROMIUM_ARGS
from wheelchair_perception.clients.dashboard.config import TOKEN_ENV
from wheelchair_perception.clients.dashboard.feed import Feed
from wheelchair_perception.plumbing.bus import zenoh_config
from wheelchair_perception.schemas import keys

from tests.helpers import free_port, perception, stop

from .helpers import wait_for_url

pytestmark = pytest.mark.skipif(
    not Path(CHROMIUM).exists(), reason=f"{CHROMIUM} missing (Debian package chromium)"
)
sync_api = pytest.importorskip("playwright.sync_api", reason="playwright not installed")

HISTORY_LEN = 20
SOAK_S = 20.0
TOKEN = "browser-test-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


@dataclass
class Running:
    """The dashboard process under test."""

    proc: subprocess.Popen[bytes]
    url: str
    endpoint: str
    log: Path

    def get_json(self, path: str) -> dict[str, Any]:
        req = urllib.request.Request(self.url + path, headers=AUTH)
        with urllib.request.urlopen(req, timeout=5) as r:
            data: dict[str, Any] = json.loads(r.read())
            return data

    def state(self) -> dict[str, Any]:
        return self.get_json("api/state")

    def rss_mb(self) -> float:
        for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
        raise AssertionError("no VmRSS in /proc status")


@pytest.fixture(scope="module")
def dashboard(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Running]:
    tmp = tmp_path_factory.mktemp("dashboard")
    config = tmp / "dashboard.json"
    # A short history, so that the soak below runs into the bound instead of stopping short.
    config.write_text(json.dumps({"history_len": HISTORY_LEN}))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    log = tmp / "dashboard.log"
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv(TOKEN_ENV, TOKEN)  # read by the child at its start
        proc = perception(
            "dashboard",
            "--port",
            "0",
            "--config",
            str(config),
            "--listen",
            endpoint,
            "--log-level",
            "INFO",
            log=log,
        )
    try:
        yield Running(proc, wait_for_url(proc, log, 30), endpoint, log)
    finally:
        code = stop(proc, signal.SIGTERM)
        assert code == 0, log.read_text()[-3000:]


@pytest.fixture(scope="module")
def feed(dashboard: Running) -> Iterator[Feed]:
    zenoh.init_log_from_env_or("error")
    session = zenoh.open(zenoh_config(connect=[dashboard.endpoint]))
    f = Feed(session, rate_hz=15.0, metrics_hz=2.0, tokens=("capture", "serve", "controller"))
    try:
        yield f.start()
    finally:
        f.close()
        session.close()


@pytest.fixture(scope="module")
def page(dashboard: Running, feed: Feed, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    profile = tmp_path_factory.mktemp("chromium-profile")
    with sync_api.sync_playwright() as p:
        ctx = p.chromium.launch_persistent_context(
            str(profile),
            executable_path=CHROMIUM,
            args=CHROMIUM_ARGS,
            headless=True,
            viewport={"width": 1400, "height": 900},
            bypass_csp=True,  # Playwright's waits evaluate strings; the page itself keeps its CSP
        )
        try:
            pg = ctx.pages[0] if ctx.pages else ctx.new_page()
            errors: list[str] = []
            pg.on("pageerror", lambda exc: errors.append(str(exc)))
            pg.goto(f"{dashboard.url}#token={TOKEN}")
            pg.wait_for_function("window.dashboard && dashboard.updates > 0", timeout=15_000)
            assert TOKEN not in pg.url, "the token is taken out of the address bar"
            yield pg
            assert not errors, f"JavaScript errors on the page: {errors}"
        finally:
            ctx.close()


def test_table_shows_the_published_detections(page: Any) -> None:
    page.wait_for_selector('#det-body tr[data-label="door"]', timeout=10_000)
    door = page.inner_text('#det-body tr[data-label="door"]')
    desk = page.inner_text('#det-body tr[data-label="desk"]')
    assert "1.22 × 0.14 × 2.05" in door and "passable" in door and "TARGET" in door.upper()
    assert "1.20 × 0.60 × 0.74" in desk and "dockable" in desk
    assert page.inner_text("#ctl-mode").strip().lower() == "door"


def test_image_updates(page: Any) -> None:
    page.wait_for_function("dashboard.frameSeq !== null", timeout=10_000)
    first = page.evaluate("dashboard.frameSeq")
    shown = page.inner_text("#frame-seq")
    page.wait_for_function(f"dashboard.frameSeq > {first} + 5", timeout=10_000)
    page.wait_for_function(f"document.getElementById('frame-seq').textContent !== '{shown}'")
    print(f"frame shown: #{first} -> #{page.evaluate('dashboard.frameSeq')}")


def test_page_update_rate(page: Any) -> None:
    page.wait_for_timeout(2500)  # a full 2 s window of the page's own rate meter
    hz = float(page.inner_text("#update-rate"))
    measured = page.evaluate("dashboard.updateHz")
    image_hz = page.evaluate("dashboard.imageHz")
    print(f"page update rate: {measured:.1f} Hz (shown {hz}); images {image_hz:.1f} fps")
    assert hz >= 10.0 and measured >= 10.0


def test_bad_payload_is_counted_on_the_page(page: Any, feed: Feed) -> None:
    before = int(page.inner_text("#error-count"))
    feed.put_raw(keys.detections(), b"\xc1 not msgpack")
    feed.put_raw(keys.metrics(component="capture"), b"\x92\x01\x02")
    page.wait_for_function(
        f"+document.getElementById('error-count').textContent >= {before + 2}", timeout=10_000
    )
    assert "detections" in page.inner_text("#errors")


def test_the_samples_missed_count_is_shown(page: Any) -> None:
    """The state's count of samples the caches could not refill (counted over a real link
    cut in tests/clients/test_late_joiners.py) is in the Components card."""
    page.wait_for_function("dashboard.state && dashboard.state.samples_missed", timeout=10_000)
    total = page.evaluate("dashboard.state.samples_missed.total")
    assert int(page.inner_text("#missed-count")) == total == 0  # a healthy loopback feed


def test_memory_stays_bounded(page: Any, dashboard: Running) -> None:
    samples = [(0.0, dashboard.rss_mb())]
    t0 = time.monotonic()
    while time.monotonic() - t0 < SOAK_S:
        time.sleep(2.0)
        samples.append((time.monotonic() - t0, dashboard.rss_mb()))
    state = dashboard.state()
    figures = " ".join(f"{t:.0f}s={mb:.1f}" for t, mb in samples)
    first, last = samples[0][1], samples[-1][1]
    print(f"dashboard RSS MiB over {SOAK_S:.0f} s: {figures}; growth {last - first:+.1f} MiB")
    print(
        f"frames received {state['received'].get('camera_rgbd')}, "
        f"JPEG encodes {state['server']['encodes']}, updates shown "
        f"{page.evaluate('dashboard.updates')}"
    )
    lengths = {c: len(h["t"]) for c, h in dashboard.get_json("api/history")["components"].items()}
    assert lengths and all(n == HISTORY_LEN for n in lengths.values()), lengths
    assert last - first < 12.0, f"RSS grew {last - first:.1f} MiB in {SOAK_S} s: {figures}"


def test_health_turns_red_when_the_token_goes(page: Any, feed: Feed) -> None:
    comp = '#components [data-component="capture"]'
    page.wait_for_selector(f'{comp}[data-health="ok"]', timeout=10_000)
    page.wait_for_selector('#components [data-component="perception"][data-health="ok"]')
    feed.undeclare_token("capture")
    page.wait_for_selector(f'{comp}[data-health="bad"]', timeout=10_000)
    assert "liveliness lost" in page.inner_text(comp)


def test_a_reload_keeps_the_token(page: Any) -> None:
    page.reload()  # the address no longer holds it: the tab's session storage does
    page.wait_for_function("dashboard.updates > 0 && dashboard.connected", timeout=15_000)
    assert page.evaluate("dashboard.hasToken")


def test_a_page_without_the_token_says_so(page: Any, dashboard: Running) -> None:
    other = page.context.new_page()  # a new tab: no token in its address nor its storage
    try:
        other.goto(dashboard.url)
        other.wait_for_selector('#conn[data-state="auth"]', timeout=15_000)
        assert other.inner_text("#conn").strip() == "token needed"
        assert other.evaluate("dashboard.updates") == 0
    finally:
        other.close()
    assert page.evaluate("dashboard.connected"), "the page with the token stays live"
    assert dashboard.state()["errors"]["by_source"].get("http.auth", 0) >= 1
