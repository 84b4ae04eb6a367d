"""Service mode of the simulation: rendered frames through a real `perception serve` over Zenoh."""

from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from wheelchair_perception.bench.sim_report import summarize
from wheelchair_perception.bench.sim_service import ServiceDetections, ServiceLink, render_scene
from wheelchair_perception.bench.sim_trial import SimConfig, run_trial, trial_specs
from wheelchair_perception.bench.sim_world import SimCamera, world_for
from wheelchair_perception.clients.controller.config import ControllerConfig
from wheelchair_perception.clients.controller.geometry import Pose2


def test_rendered_door_is_the_world_s_door() -> None:
    """The open door is rendered without its leaf (the doorway the world models), the closed
    one with it (the leaf the world makes an obstacle): jambs and head kept in both."""
    from wheelchair_perception.drivers.synthetic.render import Renderer

    cfg = ControllerConfig()
    world = world_for("door", cfg.chair, distance_m=5.5, opening_width_m=1.2)
    shut = world_for("door", cfg.chair, distance_m=5.5, opening_width_m=1.2, variant="closed")
    scene = render_scene(world)
    assert scene is world.scene and render_scene(shut) is shut.scene
    door, orig = scene.objects[0], shut.scene.objects[0]
    assert door.mesh.n_triangles == orig.mesh.n_triangles - 12  # one cuboid: 6 faces × 2
    assert np.array_equal(scene.room.vertices, shut.scene.room.vertices)  # the same room
    cam = SimCamera()
    # Straight at the opening from 3 m: the centre pixel sees through it (no leaf) with the
    # open door, the closed leaf with the closed one.
    anchor = world.objects[0].anchor
    pose = anchor.forward(-3.0 - cam.mount.x_m)
    seen = {}
    for name, sc in (("open", scene), ("closed", shut.scene)):
        res = Renderer(sc, mount=cam.mount, noise=None).render(pose.as_tuple())
        h, w = res.depth_clean_m.shape
        seen[name] = float(np.nanmedian(res.depth_clean_m[h // 2 - 5 : h // 2 + 5, w // 2]))
    # Optical axis tilted 10° down: the door plane at 3 m is ~3.05 m along it.
    assert seen["closed"] < 3.2
    assert seen["open"] > 3.3


@pytest.fixture(scope="module")
def link(room_model: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServiceLink]:
    log = tmp_path_factory.mktemp("serve") / "serve.log"
    with ServiceLink(room_model, log) as lk:
        yield lk


def test_service_detects_a_rendered_desk_in_the_base_frame(link: ServiceLink) -> None:
    """One frame rendered in front of the (pedestal) desk the model was trained on comes back
    from the service as a desk at the ground-truth place in the chair's base frame."""
    cfg = ControllerConfig()
    world = world_for("desk", cfg.chair, distance_m=4.5, pedestal=True)
    truth = world.objects[0]
    src = ServiceDetections(link, timeout_s=30.0)
    src.reset(world, 0)
    pose = truth.anchor.forward(-2.5)
    sets = [src.detect(pose, 123_000 + i, seq=i) for i in range(3)]
    assert [s.seq for s in sets] == [0, 1, 2]
    assert all(s.stamp_ns == 123_000 + i for i, s in enumerate(sets))  # the sim's stamps
    st = src.summary()
    assert st["frames"] == 3 and st["sets"] == 3 and st["timeouts"] == 0
    desks = [d for s in sets for d in s.detections if d.label == "desk"]
    assert desks, [s.detections for s in sets]
    want = Pose2(*pose.as_tuple()).to_local(np.array([truth.center_xy]))[0]
    for d in desks:
        if d.base_position_m is None:
            continue
        got = np.asarray(d.base_position_m[:2])
        assert np.linalg.norm(got - want) < 0.15, (got, want)
        return
    pytest.fail(f"no desk with a base-frame box: {desks}")


def test_one_short_service_trial_end_to_end(link: ServiceLink) -> None:
    """A door trial, cut to 4 s, with every DetectionSet from the service in lockstep."""
    cfg = ControllerConfig()
    spec = trial_specs("door", 1, 0, cfg)[0]
    sim = SimConfig(timeout_s=4.0)
    src = ServiceDetections(link, timeout_s=30.0)
    res = run_trial(spec, cfg, sim, source=src)
    n_frames = math.floor(sim.timeout_s * sim.detection_rate_hz + 1e-9) + 1
    st = res.detection_stats
    assert st["frames"] == n_frames
    assert st["sets"] + st["timeouts"] == n_frames
    assert st["timeouts"] == 0
    assert st["round_trip_ms_p50"] is not None and st["round_trip_ms_p50"] > 0
    assert res.time_s > 0 and len(res.trajectory) > 0
    s = summarize([res])
    assert s["service"]["frames"] == n_frames
    assert 0.0 <= s["service"]["target_seen_rate"] <= 1.0


class _EchoLink:
    """Stands in for ServiceLink: records the frames, answers each with an empty set."""

    robot = "jiaolong"

    def __init__(self) -> None:
        self.stamps: list[int] = []

    def request(self, frame: Any, timeout_s: float) -> Any:
        from wheelchair_perception.schemas.detections import DetectionSet

        self.stamps.append(frame.stamp_ns)
        return DetectionSet(seq=frame.seq, stamp_ns=frame.stamp_ns)


def test_frames_run_on_a_virtual_clock_ahead_of_the_wall() -> None:
    """The service sees simulated time between frames (0.2 s), a gap longer than its tracker's
    time-to-live between trials, and stamps that its max-age check never finds stale."""
    import time

    from wheelchair_perception.bench.sim_service import CLOCK_LEAD_NS, TRACK_TTL_GAP_S

    cfg = ControllerConfig()
    world = world_for("desk", cfg.chair, distance_m=4.5, pedestal=False)
    link = _EchoLink()
    t_wall = time.time_ns()
    src = ServiceDetections(link, timeout_s=1.0)  # type: ignore[arg-type]
    pose = world.objects[0].anchor.forward(-2.5)
    for trial in range(2):
        src.reset(world, trial)
        for i in range(3):
            ds = src.detect(pose, 1_000_000_000 + i * 200_000_000, seq=i)
            assert ds.stamp_ns == 1_000_000_000 + i * 200_000_000  # the sim's stamp back
    d = np.diff(link.stamps)
    assert list(d[:2]) == [200_000_000, 200_000_000]
    assert d[2] == round(TRACK_TTL_GAP_S * 1e9)
    assert list(d[3:]) == [200_000_000, 200_000_000]
    assert link.stamps[0] >= t_wall + CLOCK_LEAD_NS
    assert src.summary()["frames"] == 3


def test_the_link_runs_the_service_in_its_default_tracked_mode(link: ServiceLink) -> None:
    """Two workers (one tracking every frame, one recognizing) and no --pipeline-mode: the
    service's default, tracked, is what the closed loop measures."""
    args = [str(a) for a in link.proc.args]  # type: ignore[union-attr]
    assert "--pipeline-mode" not in args
    assert args[args.index("--workers") + 1] == "2"
    assert {"serve-worker-0", "serve-worker-1"} <= link._alive


def test_a_lost_lockstep_frame_is_published_again(monkeypatch: pytest.MonkeyPatch) -> None:
    """The first put is lost (as a sample can be while a subscription propagates); the link
    publishes the frame again after resend_s and takes the answer to that."""
    import threading
    import types

    from wheelchair_perception.schemas.detections import DetectionSet as DSet

    link = object.__new__(ServiceLink)
    link._cond = threading.Condition()
    link._results = {}
    link._waiting = None
    link.resent = 0
    link.proc = types.SimpleNamespace(poll=lambda: None)
    puts: list[bytes] = []

    def put(payload: bytes) -> None:
        puts.append(payload)
        if len(puts) == 2:  # the second copy gets through and is answered
            with link._cond:
                link._results[7] = DSet(seq=7, stamp_ns=1)
                link._cond.notify_all()

    link._pub = types.SimpleNamespace(put=put)
    frame = types.SimpleNamespace(seq=7)
    monkeypatch.setattr("wheelchair_perception.bench.sim_service.encode", lambda f: b"frame")
    got = link.request(frame, timeout_s=5.0, resend_s=0.2)
    assert got is not None and got.seq == 7
    assert len(puts) == 2 and link.resent == 1
