"""Cluster members declare liveliness and publish Metrics under their own member id.

Two real ``perception serve --cluster`` members on Zenoh loopback; one leaves, the other stays
visible (its tokens and its metrics), which the shared ``alive/serve`` and metrics key of before
could not show.
"""

from __future__ import annotations

import signal
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from wheelchair_perception.bench.cluster import member_args
from wheelchair_perception.schemas import keys
from wheelchair_perception.schemas.detections import Metrics
from wheelchair_perception.schemas.wire import decode

from tests.helpers import WORKER_START_S, Listener, perception, stop, wait_for

#: Metrics come about once a second (ServeConfig.metrics_period_s).
METRICS_WAIT_S = 10.0


class MemberMetrics:
    """Every member's Metrics, on the hub, through keys.member_metrics()."""

    def __init__(self, hub: Listener) -> None:
        self.lock = threading.Lock()
        self.seen: dict[str, list[float]] = {}
        self.sub = hub.session.declare_subscriber(keys.member_metrics(), self._on)

    def _on(self, sample: Any) -> None:
        m = decode(bytes(sample.payload.to_bytes()), Metrics)
        assert str(sample.key_expr) == keys.metrics(m.robot, m.component)
        with self.lock:
            self.seen.setdefault(m.component, []).append(time.monotonic())

    def count(self, component: str) -> int:
        with self.lock:
            return len(self.seen.get(component, []))


def test_keys_of_members() -> None:
    assert keys.serve_component() == "serve"
    assert keys.serve_component("m-a") == "serve-m-a"
    assert keys.serve_worker_component(0) == "serve-worker-0"
    assert keys.serve_worker_component(2, "m-a") == "serve-m-a-worker-2"
    assert keys.member_metrics("r1", "m-a") == "wheelchair/r1/serve-m-a/metrics"
    with pytest.raises(ValueError, match="at most 48"):
        keys.serve_component("x" * 49)
    with pytest.raises(ValueError, match="member id"):
        keys.serve_component("a/b")


@pytest.mark.timeout(400)
def test_one_member_leaving_leaves_the_other_visible(
    room_model: Path, hub: Listener, tmp_path: Path
) -> None:
    metrics = MemberMetrics(hub)
    procs = {
        m: perception(
            *member_args(m, room_model, 3000, hub.endpoint, "tcp/127.0.0.1:0"),
            log=tmp_path / f"{m}.log",
        )
        for m in ("m-a", "m-b")
    }
    mine = {"serve-m-a", "serve-m-a-worker-0", "serve-m-b", "serve-m-b-worker-0"}
    try:

        def both() -> bool:
            for m, p in procs.items():
                assert p.poll() is None, (tmp_path / f"{m}.log").read_text()[-3000:]
            with hub.lock:
                alive = set(hub.alive)
            return mine <= alive and metrics.count("serve-m-a") and metrics.count("serve-m-b")

        wait_for(both, 2 * WORKER_START_S, "both members' tokens and metrics")
        with hub.lock:
            assert "serve" not in hub.alive and not any(
                n.startswith("serve-worker") for n in hub.alive
            )
            assert not hub.metrics, "members publish no metrics on the shared perception key"

        assert stop(procs["m-a"], signal.SIGTERM, timeout_s=60) == 0
        wait_for(lambda: "serve-m-a" not in hub.alive, 10, "m-a's token to go")
        wait_for(lambda: "serve-m-a-worker-0" not in hub.alive, 10, "m-a's worker token to go")
        n_b = metrics.count("serve-m-b")
        wait_for(
            lambda: metrics.count("serve-m-b") >= n_b + 2, METRICS_WAIT_S, "m-b's metrics to go on"
        )
        with hub.lock:
            assert {"serve-m-b", "serve-m-b-worker-0"} <= hub.alive, hub.alive
        assert procs["m-b"].poll() is None
    finally:
        metrics.sub.undeclare()
        for p in procs.values():
            if p.poll() is None:
                stop(p, signal.SIGTERM, timeout_s=60)
