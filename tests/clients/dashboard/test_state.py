"""Unit tests of the dashboard's state: latest-only frames, bounded histories, bad messages."""

from __future__ import annotations

import json
import logging
import math
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from wheelchair_perception.clients.dashboard import views
from wheelchair_perception.clients.dashboard.config import DashboardConfig
from wheelchair_perception.clients.dashboard.errors import ConfigError
from wheelchair_perception.clients.dashboard.feed import box_detection, demo_detections, numpy_frame
from wheelchair_perception.clients.dashboard.state import DashboardState, RateMeter
from wheelchair_perception.schemas.control import ControllerStatus, ControlMode, VelocityCommand
from wheelchair_perception.schemas.detections import Metrics, StageStats
from wheelchair_perception.schemas.frames import CameraMount
from wheelchair_perception.schemas.wire import encode


class FakeClock:
    """A monotonic clock the test moves by hand."""

    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def metrics(component: str, n: int = 0, stages: dict[str, float] | None = None) -> bytes:
    """A Metrics payload."""
    st = {k: StageStats(p50_ms=v, p95_ms=2 * v, count=10) for k, v in (stages or {}).items()}
    return encode(
        Metrics(
            component=component,
            stamp_ns=n + 1,
            uptime_s=n,
            fps_in=15.0,
            fps_out=14.5,
            dropped=0,
            queue_depth=0,
            stages=st,
            latency_ms=StageStats(p50_ms=60.0, p95_ms=90.0, count=10),
        )
    )


def test_frames_latest_only_and_encoded_lazily() -> None:
    clock = FakeClock()
    state = DashboardState(DashboardConfig(update_hz=20), clock=clock)
    assert state.image("color") is None
    for seq in range(1, 51):
        state.on_frame(encode(numpy_frame(seq)))
    frame = state.latest_frame()
    assert frame is not None and frame.seq == 50
    assert state.frame_rev == 50
    assert state.encodes["color"] == 0, "nothing is encoded until a page asks"

    img = state.image("color")
    assert img is not None and img.seq == 50 and img.data[:2] == b"\xff\xd8"
    assert state.image("color") is img, "the same frame is not encoded twice"
    # A newer frame within one update interval: the cached image is served (rate cap).
    state.on_frame(encode(numpy_frame(51)))
    clock.t += 0.01
    assert state.image("color") is img
    clock.t += 0.05
    newer = state.image("color")
    assert newer is not None and newer.seq == 51
    assert state.encodes["color"] == 2
    depth = state.image("depth")
    assert depth is not None and depth.seq == 51


def test_frame_memory_does_not_grow_with_frames() -> None:
    state = DashboardState()
    payloads = [encode(numpy_frame(seq)) for seq in range(1, 4)]
    state.on_frame(payloads[0])
    tracemalloc.start()
    try:
        base, _ = tracemalloc.get_traced_memory()
        for i in range(200):
            state.on_frame(payloads[i % 3])
            if i % 10 == 0:
                state.image("color")
        now, _ = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    grown_mb = (now - base) / 2**20
    print(f"state memory after 200 frames: +{grown_mb:.2f} MiB")
    assert grown_mb < 4.0, "one frame (1.5 MB) and one JPEG are all that may be held"


def test_histories_and_components_are_bounded() -> None:
    cfg = DashboardConfig(history_len=50, max_components=4, max_stages=5)
    state = DashboardState(cfg)
    many_stages = {f"s{i}": float(i) for i in range(40)}
    for n in range(500):
        state.on_metrics(metrics("perception", n, many_stages))
    assert state.history_lengths() == {"perception": 50}
    hist = state.history()["components"]["perception"]
    assert len(hist["t"]) == 50 and len(hist["fps_out"]) == 50
    assert list(hist["stages_p50_ms"]) == ["s0", "s1", "s2", "s3", "s4"]

    state.on_liveliness("capture", True)
    for i in range(20):
        state.on_metrics(metrics(f"gone-{i}"))
    names = state.component_names()
    assert len(names) == 4
    assert "capture" in names, "a live component is never evicted"


def test_bad_messages_are_counted_not_raised() -> None:
    state = DashboardState()
    state.on_frame(b"\x00garbage")
    state.on_detections(b"\xc1")
    state.on_detections(metrics("perception"))  # right codec, wrong schema
    state.on_metrics(b"")
    state.on_controller_status(b"\x93\x01\x02\x03")
    state.on_velocity(encode(numpy_frame(1)))
    for _ in range(20):
        state.on_metrics(b"junk")
    snap = json.loads(state.snapshot_json())
    by_source = snap["errors"]["by_source"]
    assert by_source == {
        "camera_rgbd": 1,
        "detections": 2,
        "metrics": 21,
        "controller_status": 1,
        "cmd_vel": 1,
    }
    assert snap["errors"]["total"] == 26
    assert len(snap["errors"]["recent"]) == 8
    assert snap["frame"]["seq"] is None and snap["detections"]["items"] == []


def test_snapshot_carries_detections_controller_and_health() -> None:
    clock = FakeClock()
    state = DashboardState(DashboardConfig(metrics_fresh_s=3, metrics_dead_s=10), clock=clock)
    frame = numpy_frame(7)
    state.on_frame(encode(frame))
    state.on_detections(encode(demo_detections(7, frame)))
    state.on_controller_status(
        encode(
            ControllerStatus(
                stamp_ns=1,
                mode=ControlMode.DOOR,
                message="through the door",
                target_id=3,
                safety=0.9,
                user_weight=0.6,
            )
        )
    )
    state.on_velocity(
        encode(VelocityCommand(stamp_ns=1, v_mps=0.4, omega_radps=-0.1, user_weight=0.6))
    )
    state.on_liveliness("serve", True)  # aliased to the service's metrics name
    state.on_metrics(metrics("perception"))
    state.on_metrics(metrics("capture"))
    state.on_liveliness("controller", True)
    state.on_liveliness("controller", False)

    snap = json.loads(state.snapshot_json())
    labels = {d["label"]: d for d in snap["detections"]["items"]}
    assert set(labels) == {"door", "desk"}
    door = labels["door"]
    assert door["size_m"] == [1.22, 0.14, 2.05]
    assert door["affordance"]["kind"] == "passable" and door["affordance"]["ok"] is True
    assert labels["desk"]["affordance"]["ok"] is False
    assert door["frame"] == "base" and len(door["footprint"]) == 4
    assert snap["controller"]["status"]["mode"] == "door"
    assert snap["controller"]["velocity"]["omega_radps"] == -0.1
    health = {c["name"]: c["health"] for c in snap["components"]}
    assert health == {"perception": "ok", "capture": "warn", "controller": "bad"}

    clock.t += 5  # metrics now 5 s old
    health = {c["name"]: c["health"] for c in state.snapshot()["components"]}
    assert health["perception"] == "warn"
    clock.t += 10
    health = {c["name"]: c["health"] for c in state.snapshot()["components"]}
    assert health["capture"] == "bad"


def test_health_rule() -> None:
    assert views.health(True, None)[0] == "ok"
    assert views.health(True, 1.0)[0] == "ok"
    assert views.health(True, 5.0)[0] == "warn"
    assert views.health(False, 0.5) == ("bad", "liveliness lost (metrics still arriving)")
    assert views.health(False, None)[0] == "bad"
    assert views.health(None, 1.0)[0] == "warn"
    assert views.health(None, 60.0)[0] == "bad"


def test_footprint_paths_agree() -> None:
    """Corners through the mount and the service's base pose give the same floor box."""
    mount = CameraMount(height_m=1.1, tilt_deg=12.0, x_m=0.3)
    det = box_detection("desk", 1, (3.0, -0.8), (1.2, 0.6, 0.74), 30.0, mount=mount)
    c2b = mount.camera_to_base()
    from_corners, centre_a, frame_a = views.footprint(det, c2b)
    from_pose, centre_b, frame_b = views.footprint(det.model_copy(update={"corners_m": None}), c2b)
    assert frame_a == frame_b == "base"
    assert from_corners is not None and from_pose is not None
    assert centre_a is not None and centre_b is not None
    assert np.allclose(sorted(map(tuple, from_corners)), sorted(map(tuple, from_pose)), atol=1e-3)
    assert np.allclose(centre_a, [3.0, -0.8], atol=1e-3)
    assert np.allclose(centre_b, [3.0, -0.8], atol=1e-3)
    # Without a mount nor a base pose: the camera frame laid flat, forward is camera +z.
    bare = det.model_copy(update={"base_position_m": None, "base_yaw_deg": None})
    flat, centre, frame = views.footprint(bare, None)
    assert frame == "camera" and flat is not None and centre is not None and centre[0] > 2.0


def test_numbers_are_json_safe() -> None:
    assert views.num(float("nan")) is None
    assert views.num(math.inf) is None
    assert views.num(None) is None
    assert views.num(1.23456, 2) == 1.23


def test_depth_colour_map() -> None:
    depth = np.array([[0, 500, 5900]], dtype=np.uint16)
    bgr = views.colorize_depth(depth, 1000.0, 6.0)
    assert tuple(bgr[0, 0]) == views.NO_DEPTH_BGR
    near, far = bgr[0, 1].astype(int), bgr[0, 2].astype(int)
    assert near[2] > near[0], "near is warm (red)"
    assert far[0] > far[2], "far is cool (blue)"
    assert views.depth_legend_png()[:4] == b"\x89PNG"


def test_rate_meter() -> None:
    meter = RateMeter(window_s=2.0)
    t = 0.0
    for _ in range(60):
        t += 1 / 15
        meter.tick(t)
    assert meter.rate_hz(t) == pytest.approx(15.0, rel=0.02)
    assert meter.rate_hz(t + 0.5) < 15.0 * 0.8, "a silence pulls the rate down"
    assert meter.rate_hz(t + 3.0) == 0.0


def test_config_file_and_overrides(tmp_path: Path) -> None:
    path = tmp_path / "dash.json"
    path.write_text(json.dumps({"history_len": 20, "port": 9000}))
    cfg = DashboardConfig.load(path, port=9100, robot=None)
    assert cfg.history_len == 20 and cfg.port == 9100 and cfg.robot == "jiaolong"
    with pytest.raises(ConfigError, match="robot"):
        DashboardConfig.load(robot="bad/robot")
    with pytest.raises(ConfigError, match="does not exist"):
        DashboardConfig.load(tmp_path / "missing.json")


HOUR_NS = 3600 * 10**9


class FakeWall:
    """A wall clock (UNIX ns) the test moves by hand."""

    def __init__(self) -> None:
        self.ns = 1_700_000_000 * 10**9

    def __call__(self) -> int:
        return self.ns


def detection_set(seq: int, stamp_ns: int) -> bytes:
    frame = numpy_frame(seq)
    dets = demo_detections(seq, frame)
    return encode(dets.model_copy(update={"stamp_ns": stamp_ns, "published_ns": stamp_ns}))


def test_a_future_stamp_is_refused_and_never_makes_later_messages_look_old() -> None:
    clock, wall = FakeClock(), FakeWall()
    cfg = DashboardConfig(future_tolerance_s=0.5)
    state = DashboardState(cfg, clock=clock, wall_ns=wall)
    state.on_detections(detection_set(1, wall.ns + HOUR_NS))  # a sender's clock 1 h ahead
    snap = state.snapshot()
    assert snap["detections"]["seq"] is None and snap["detections"]["count"] == 0
    assert snap["errors"]["by_source"] == {"detections.future_stamp": 1}
    assert "3600.000 s ahead" in snap["errors"]["recent"][0]["message"]
    assert state.bad_input.counts == {"detections.future_stamp": 1}

    # Normal sets at 20 Hz follow: every one is taken, fresh by this host's receive time.
    for seq in range(2, 22):
        clock.t += 0.05
        wall.ns += 50_000_000
        state.on_detections(detection_set(seq, wall.ns - 30_000_000))
        snap = state.snapshot()
        assert snap["detections"]["seq"] == seq
        assert snap["detections"]["age_s"] == 0.0
    assert snap["detections"]["count"] == 20
    assert snap["detections"]["e2e_ms"] == pytest.approx(30.0)
    clock.t += 0.4
    assert state.snapshot()["detections"]["age_s"] == pytest.approx(0.4)

    # A sender whose clock stepped back 30 s: still the newest message, judged by receipt.
    state.on_detections(detection_set(22, wall.ns - 30 * 10**9))
    snap = state.snapshot()
    assert snap["detections"]["seq"] == 22 and snap["detections"]["age_s"] == 0.0
    assert snap["errors"]["total"] == 1

    # Within the tolerance is clock skew between hosts, not an error.
    state.on_detections(detection_set(23, wall.ns + 400_000_000))
    assert state.snapshot()["detections"]["seq"] == 23


def test_every_stream_refuses_future_stamps() -> None:
    wall = FakeWall()
    state = DashboardState(wall_ns=wall)
    ahead = wall.ns + 10 * 365 * 24 * HOUR_NS  # +10 years
    frame = numpy_frame(5).model_copy(update={"stamp_ns": ahead})
    state.on_frame(encode(frame))
    m = Metrics(
        component="capture",
        stamp_ns=ahead,
        uptime_s=1.0,
        fps_in=1.0,
        fps_out=1.0,
        dropped=0,
        queue_depth=0,
    )
    state.on_metrics(encode(m))
    state.on_controller_status(encode(ControllerStatus(stamp_ns=ahead, mode=ControlMode.DOOR)))
    state.on_velocity(encode(VelocityCommand(stamp_ns=ahead, v_mps=0.5, omega_radps=0.0)))
    snap = state.snapshot()
    assert snap["errors"]["by_source"] == {
        "camera_rgbd.future_stamp": 1,
        "metrics.future_stamp": 1,
        "controller_status.future_stamp": 1,
        "cmd_vel.future_stamp": 1,
    }
    assert snap["frame"]["seq"] is None and state.frame_rev == 0
    assert snap["components"] == [] and state.history_lengths() == {}
    assert snap["controller"] == {"status": None, "velocity": None}


def test_a_flood_of_bad_input_logs_one_line_per_kind(caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO, logger="wheelchair_perception.clients.dashboard")
    wall = FakeWall()
    state = DashboardState(DashboardConfig(bad_input_log_interval_s=60.0), wall_ns=wall)
    for _ in range(500):
        state.on_detections(b"\xc1 not msgpack")
        state.on_detections(detection_set(1, wall.ns + HOUR_NS))
    lines = [
        r.getMessage()
        for r in caplog.records
        if r.name == "wheelchair_perception.clients.dashboard.state"
    ]
    assert len(lines) == 2, lines  # one per kind, not 1000 (nor one per 100th)
    assert all(r.levelno == logging.WARNING for r in caplog.records)
    assert lines[0].startswith("event=bad_input kind=detections error=")
    assert lines[1].startswith("event=bad_input kind=detections.future_stamp error=")
    assert state.bad_input.counts == {"detections": 500, "detections.future_stamp": 500}
    assert state.snapshot()["errors"]["by_source"] == state.bad_input.counts
