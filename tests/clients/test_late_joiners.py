"""Late joiners and gaps in the clients: the controller, the dashboard and echo (real loopback
Zenoh sessions; the link between them cut for real by `tests.plumbing.linkcut.CuttableLink`)."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from typing import Any

import zenoh
from wheelchair_perception.clients.controller.config import ControllerConfig
from wheelchair_perception.clients.controller.node import ControllerNode
from wheelchair_perception.clients.dashboard.config import DashboardConfig
from wheelchair_perception.clients.dashboard.feed import Feed
from wheelchair_perception.clients.dashboard.server import Dashboard
from wheelchair_perception.clients.tools import record
from wheelchair_perception.plumbing import bus
from wheelchair_perception.schemas import keys
from wheelchair_perception.schemas.control import ControllerStatus, ControlMode
from wheelchair_perception.schemas.detections import DetectionSet
from wheelchair_perception.schemas.wire import decode, encode

from tests.helpers import REPO, free_port, wait_for
from tests.plumbing.linkcut import BOUND_S, cut_while, dets, wait_matched

KEY = keys.detections()


def test_controller_and_dashboard_count_the_detection_sets_they_missed(linked) -> None:
    service, clients, link = linked
    pub = bus.declare_advanced_publisher(service, KEY)  # serve's: the last 10 sets cached
    statuses: list[ControllerStatus] = []
    status_sub = service.declare_subscriber(
        keys.controller_status(),
        lambda s: statuses.append(decode(bus.payload_bytes(s), ControllerStatus)),
    )
    node = ControllerNode(clients, ControllerConfig(), use_depth=False)
    dashboard = Dashboard(DashboardConfig(port=0), clients).start()
    try:
        wait_matched(service, KEY)
        for i in range(5):
            pub.put(dets(i))
        wait_for(
            lambda: (
                dashboard.state.snapshot()["detections"]["seq"] == 4
                and node.inbox.received.get("detections", 0) > 0
            ),
            BOUND_S,
            "the first sets at the controller and the dashboard",
        )
        n_lost = 20  # twice the cache: history (1) brings the last back, 19 are missed
        cut_while(service, clients, link, lambda: [pub.put(dets(i)) for i in range(5, 5 + n_lost)])
        wait_for(
            lambda: node.misses.total > 0 and dashboard.state.misses.total > 0,
            BOUND_S,
            "both sample-miss reports",
        )
        assert node.misses.total == n_lost - 1
        snap = dashboard.state.snapshot()
        assert snap["samples_missed"] == {"total": n_lost - 1, "by_key": {KEY: n_lost - 1}}
        assert snap["detections"]["seq"] == 4 + n_lost  # the last set, from the cache
        # The controller says so in its status, to the dashboard and to anyone else.
        node.tick()
        wait_for(lambda: any(s.samples_missed for s in statuses), BOUND_S, "a status")
        assert statuses[-1].samples_missed == n_lost - 1
        wait_for(
            lambda: (
                (dashboard.state.snapshot()["controller"]["status"] or {}).get("samples_missed")
                == n_lost - 1
            ),
            BOUND_S,
            "the controller's count on the dashboard",
        )
    finally:
        dashboard.close()
        node.close()
        status_sub.undeclare()
        pub.undeclare()


def test_record_gets_a_gap_back_from_the_cache_and_counts_the_rest(linked) -> None:
    service, clients, link = linked
    pub = bus.declare_advanced_publisher(service, KEY)  # 10 cached
    got: list[int] = []
    misses = bus.MissCounter()
    subs = record._subscribe(
        clients,
        keys.DEFAULT_ROBOT,
        lambda _kind, p: got.append(decode(p, DetectionSet).seq),
        misses,
    )
    try:
        wait_matched(service, KEY)
        for i in range(5):
            pub.put(dets(i))
        wait_for(lambda: got[-1:] == [4], BOUND_S, "the first sets")
        before = list(got)
        cut_while(service, clients, link, lambda: [pub.put(dets(i)) for i in range(5, 25)])
        wait_for(lambda: misses.total > 0, BOUND_S, "a sample-miss report")
        pub.put(dets(25))
        wait_for(lambda: got[-1:] == [25], BOUND_S, "the set after the gap")
        # No history: the heartbeat's recovery query gets the whole cache back, 10 of the 20.
        assert got == [*before, *range(15, 25), 25]
        assert misses.total == 10
    finally:
        for s in subs:
            s.undeclare()
        pub.undeclare()


def missing(snap: dict[str, Any]) -> list[str]:
    """What a dashboard snapshot does not show yet of the feed's state."""
    out = [] if snap["detections"]["seq"] is not None else ["detections"]
    out += [] if snap["controller"]["status"] is not None else ["controller status"]
    have = sorted(c["name"] for c in snap["components"] if "fps_out" in c)
    return out + ([] if len(have) == 3 else [f"metrics (have {have})"])


def test_a_dashboard_opened_late_shows_the_state_at_once(linked) -> None:
    service, clients, link = linked
    # One tick every 20 s: the first at start; the test ends long before the second.
    feed = Feed(service, rate_hz=0.05, metrics_hz=0.05)
    seen: dict[str, int] = {}

    # Advanced probes see tick 1 even when Zenoh drops the first put of a just-declared
    # publisher to a remote subscriber (plain publishers do it too): the heartbeat brings it
    # back from the cache.
    def count(_payload: bytes, key: str) -> None:
        seen[key] = seen.get(key, 0) + 1

    probes = [
        bus.subscribe_advanced(clients, k, count, bus.MissCounter())
        for k in (KEY, keys.controller_status(), keys.metrics_all())
    ]
    late = None
    try:
        feed.start()
        wait_for(lambda: len(seen) == 5, BOUND_S, "tick 1 (detections, status, 3 metrics)")
        # A dashboard started after the tick, in its own session (its own process, in life).
        late = zenoh.open(bus.zenoh_config(connect=[f"tcp/127.0.0.1:{link.target_port}"]))
        dashboard = Dashboard(DashboardConfig(port=0), late).start()
        try:
            shown = dashboard.state.snapshot
            try:
                wait_for(lambda: not missing(shown()), BOUND_S, "the cached state on the page")
            except AssertionError as exc:
                raise AssertionError(f"{exc}: missing {missing(shown())}") from None
            snap = shown()
            assert feed.seq == 1, "a second tick came: the test cannot tell cache from live"
            assert snap["detections"]["seq"] == 1 and len(snap["detections"]["items"]) == 2
            assert snap["controller"]["status"]["mode"] == ControlMode.DOOR.value
            assert snap["frame"]["seq"] is None  # frames are not cached
            assert snap["samples_missed"]["total"] == 0
        finally:
            dashboard.close()
    finally:
        feed.close()
        for p in probes:
            p.undeclare()
        if late is not None:
            late.close()


def test_echo_started_late_prints_the_cached_sample_and_exits() -> None:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    session = zenoh.open(bus.zenoh_config(listen=[endpoint]))
    pub = bus.declare_advanced_publisher(session, keys.controller_status())
    try:
        pub.put(encode(ControllerStatus(stamp_ns=time.time_ns(), message="docked")))
        # Published once, before echo starts: only the cache can answer it.
        echo = subprocess.run(
            [
                *(sys.executable, "-m", "wheelchair_perception.cli", "echo"),
                *(keys.controller_status(), "--json", "--count", "1", "--duration", "120"),
                *("--connect", endpoint),
            ],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=180,
        )
        assert echo.returncode == 0, echo.stderr
        lines = echo.stdout.splitlines()
        assert len(lines) == 1, (echo.stdout, echo.stderr)
        lines = [json.loads(x) for x in lines]
        assert lines[0]["schema"] == "ControllerStatus"
        assert lines[0]["message"]["message"] == "docked"
    finally:
        pub.undeclare()
        session.close()
