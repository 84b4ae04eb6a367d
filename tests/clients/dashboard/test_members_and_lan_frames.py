"""The dashboard with a cluster's members (own tokens and Metrics) and LAN-coded frames."""

from __future__ import annotations

from wheelchair_perception.clients.dashboard.feed import numpy_frame
from wheelchair_perception.clients.dashboard.state import DashboardState
from wheelchair_perception.schemas import keys
from wheelchair_perception.schemas.detections import Metrics
from wheelchair_perception.schemas.wire import encode


def _metrics(component: str, n: int) -> bytes:
    return encode(
        Metrics(
            component=component,
            stamp_ns=n + 1,
            uptime_s=float(n),
            fps_in=3.0,
            fps_out=3.0,
            dropped=0,
            queue_depth=0,
        )
    )


def test_each_member_is_one_row_and_one_leaving_leaves_the_other() -> None:
    state = DashboardState()
    for m in ("m-a", "m-b"):
        name = keys.serve_component(m)
        state.on_liveliness(name, True)
        state.on_liveliness(keys.serve_worker_component(0, m), True)
        state.on_metrics(_metrics(name, 1))
    rows = {c["name"]: c for c in state.snapshot()["components"]}
    assert {"serve-m-a", "serve-m-b"} <= set(rows)
    assert rows["serve-m-a"]["alive"] is True and rows["serve-m-b"]["alive"] is True
    state.on_liveliness("serve-m-a", False)
    state.on_metrics(_metrics("serve-m-b", 2))
    rows = {c["name"]: c for c in state.snapshot()["components"]}
    assert rows["serve-m-a"]["alive"] is False and rows["serve-m-b"]["alive"] is True


def test_lan_coded_frames_are_shown() -> None:
    state = DashboardState()
    state.on_frame(encode(numpy_frame(7).encoded("png", "jpeg")))
    assert state.snapshot()["frame"]["seq"] == 7
    for kind in ("color", "depth"):
        img = state.image(kind)
        assert img is not None and bytes(img.data[:2]) == b"\xff\xd8"
