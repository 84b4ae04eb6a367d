"""2D evidence reaches the 3D selection: the inliers, when recognized and when tracked."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from wheelchair_perception.drivers.synthetic import Renderer, build_scene, camera_path
from wheelchair_perception.service.daemon.workers import MAX_SEEDS, _seeds_of
from wheelchair_perception.service.pipeline import Pipeline, PipelineConfig, TrackedPipeline
from wheelchair_perception.service.vision2d.quadtrack import as_dicts
from wheelchair_perception.service.vision3d import locate as locate_mod


@pytest.fixture
def seen(monkeypatch: pytest.MonkeyPatch) -> list[np.ndarray | None]:
    """The seeds every extraction was given."""
    calls: list[np.ndarray | None] = []
    real = locate_mod.extract_object

    def spy(*args: Any, **kwargs: Any) -> Any:
        s = kwargs.get("seeds_px")
        calls.append(None if s is None else np.asarray(s, dtype=float).reshape(-1, 2))
        return real(*args, **kwargs)

    monkeypatch.setattr(locate_mod, "extract_object", spy)
    return calls


def _frames(n: int, path_frames: int = 30) -> list[Any]:
    """Frames 1/3 of the way to the desk, 30 Hz stamps; the path in `path_frames` steps (30:
    about 25 cm between frames, 300: 2.5 cm, a chair at 0.75 m/s)."""
    renderer = Renderer(build_scene("room"), seed=0)
    start = path_frames // 3
    poses = camera_path("drive_to_desk", path_frames)[start : start + n]
    return [
        renderer.render(p, frame_index=i).frame(i, (i + 1) * 33_333_333)
        for i, p in enumerate(poses)
    ]


def _inside(seeds: np.ndarray, corners: Any) -> float:
    c = np.asarray(corners, dtype=float)
    (u0, v0), (u1, v1) = c.min(axis=0), c.max(axis=0)
    ok = (seeds[:, 0] >= u0 - 1) & (seeds[:, 0] <= u1 + 1)
    ok &= (seeds[:, 1] >= v0 - 1) & (seeds[:, 1] <= v1 + 1)
    return float(ok.mean())


def test_recognition_gives_the_homography_inliers(room_model: Path, seen) -> None:
    pipe = Pipeline.from_model(room_model)
    [frame] = _frames(1)
    dets2d = pipe.detect_2d(frame, {})
    assert dets2d, "the room frame shows the desk"
    out = pipe.process(frame)
    assert len(seen) == len(out.detections) >= 1
    for d2, s in zip(dets2d, seen, strict=False):
        assert s is not None and s.shape[0] == d2.inliers
        np.testing.assert_allclose(s, d2.inlier_xy)


def test_tracking_gives_the_recognition_inliers_carried_in_full_size_pixels(
    room_model: Path, seen
) -> None:
    # The 3D stage on every frame (no box carried between): each frame's seeds are seen.
    pipe = Pipeline.from_model(room_model, PipelineConfig(locate_hz=0))
    tracked = TrackedPipeline(pipe)
    frames = _frames(3)
    tracked.track(frames[0])
    dets = pipe.detect_2d(frames[0], {})
    tracked.recognized(frames[0].seq, dets)
    for f in frames[1:]:
        out = tracked.process(f)
    tracks, scale = tracked.tracker.tracks, tracked.tracker.config.scale
    assert out.detections and tracks and len(seen) >= len(tracks)
    inliers = {d.label: d.inliers for d in dets}
    for t, s in zip(tracks, seen[-len(tracks) :], strict=True):
        assert s is not None and 0 < s.shape[0] <= inliers[t.label]
        # The recognition's inliers the tracker carried (full-size pixels), not its generic
        # corners: the seeds are exactly the tracked points marked as inliers.
        np.testing.assert_allclose(s, t.seeds / scale, atol=0.051)
        assert int(t.is_seed.sum()) < len(t.pts)
        assert _inside(s, t.corners_px) > 0.95


def _box_after_one_frame(room_model: Path, keep: slice) -> Any:
    """The box located one frame after a recognition that gave only `keep` of its inliers."""
    pipe = Pipeline.from_model(room_model)
    tracked = TrackedPipeline(pipe)
    f0, f1 = _frames(2)
    tracked.track(f0)
    dets = [
        dataclasses.replace(d, inlier_xy=d.inlier_xy[keep]) if d.label == "box" else d
        for d in pipe.detect_2d(f0, {})
    ]
    assert any(d.label == "box" for d in dets), "the room frame shows the box"
    tracked.recognized(f0.seq, dets)
    [box] = [d for d in tracked.process(f1).detections if d.label == "box"]
    return box


def test_few_tracked_seeds_confirm_the_quad_choice_and_too_few_are_a_reason(
    room_model: Path,
) -> None:
    full = _box_after_one_frame(room_model, slice(None))
    assert full.reason is None and full.size_m is not None
    # A tenth of the inliers: the quad-based choice holds them, the box is the same.
    few = _box_after_one_frame(room_model, slice(None, None, 10))
    assert few.reason is None and few.size_m is not None
    np.testing.assert_allclose(few.size_m, full.size_m, atol=0.01)
    # Fewer than min_seeds (4): a reason, not a guess.
    three = _box_after_one_frame(room_model, slice(0, 3))
    assert three.size_m is None and three.reason is not None
    assert three.reason.startswith("too_few_seeds"), three.reason


def test_the_recognizer_sends_at_most_max_seeds() -> None:
    class Det:
        inlier_xy = np.arange(1000, dtype=float).reshape(500, 2)

    s = _seeds_of(Det())
    assert s.shape == (MAX_SEEDS, 2)
    np.testing.assert_array_equal(s[[0, -1]], [[0, 1], [998, 999]])
    assert _seeds_of(object()).shape == (0, 2)


class _Conn:
    """A worker's pipe: the messages to receive, the ones sent."""

    def __init__(self, *msgs: bytes) -> None:
        self.inbox, self.sent = list(msgs), []

    def recv_bytes(self) -> bytes:
        if not self.inbox:
            raise EOFError
        return self.inbox.pop(0)

    def send_bytes(self, b: bytes) -> None:
        self.sent.append(b)


def test_a_forwarded_recognition_brings_its_inliers_to_the_tracker(room_model: Path) -> None:
    # The recognizer's message, as the service forwards it to the tracking worker.
    from wheelchair_perception.schemas.wire import encode
    from wheelchair_perception.service.daemon.config import ServeConfig
    from wheelchair_perception.service.daemon.workers import (
        JOB_RECOGNIZE,
        TAG_RECOGNIZED,
        _serve_jobs,
    )

    pipe = Pipeline.from_model(room_model)
    # As if each class had been enrolled: its size goes with its recognitions.
    pipe.recognizer.known_sizes = {
        c: (1.0 + i, 0.5, 0.7) for i, c in enumerate(pipe.recognizer.classes)
    }
    [f0] = _frames(1)
    rec = _Conn(JOB_RECOGNIZE, encode(f0))
    _serve_jobs(rec, ServeConfig(), 1, pipe, None, None)
    [msg] = rec.sent
    assert msg[:1] == TAG_RECOGNIZED
    tracked = TrackedPipeline(pipe)
    tracked.track(f0)
    _serve_jobs(_Conn(msg), ServeConfig(), 0, pipe, tracked, None)
    dets = {d.label: d for d in pipe.detect_2d(f0, {})}
    assert tracked.tracker.tracks and tracked.tracker.stats["bad_seeds"] == 0
    for t in tracked.tracker.tracks:
        want = _seeds_of(dets[t.label])
        np.testing.assert_allclose(t.seeds / tracked.tracker.config.scale, want, atol=0.051)
        assert tuple(t.known_size_m) == pipe.recognizer.known_sizes[t.label]
    # A malformed message is logged, never fatal; the tracks stay.
    _serve_jobs(_Conn(TAG_RECOGNIZED + b"{not json"), ServeConfig(), 0, pipe, tracked, None)
    assert tracked.tracker.tracks


def test_between_two_3d_stages_a_tracked_box_is_carried_where_the_3d_stage_puts_it(
    room_model: Path,
) -> None:
    """Tracked mode at 30 Hz: each tracked object's 3D stage on at most `locate_hz` (10)
    frames a second; on the frames between, its box is carried by its seeds' motion, and lands
    where the 3D stage, run on that frame all the same for the comparison, puts it (no
    structure detectors: a fused desk would take the geometry's box)."""
    pipe = Pipeline.from_model(room_model, PipelineConfig(structures=None))
    tracked = TrackedPipeline(pipe)
    frames = _frames(10, path_frames=300)
    tracked.track(frames[0])
    tracked.recognized(frames[0].seq, pipe.detect_2d(frames[0], {}))
    gaps = []
    for f in frames[1:]:
        out = tracked.process(f)
        measured = {}
        for d2 in as_dicts(tracked.tracker.tracks, tracked.tracker.config.scale):
            det, _ = pipe.locate_one(pipe.prepare_3d(f), d2)
            measured[d2["label"]] = det
        for d in out.detections:
            m = measured.get(d.label)
            if d.center_m is not None and m is not None and m.center_m is not None:
                gaps.append(float(np.linalg.norm(np.subtract(d.center_m, m.center_m))))
    stats = tracked.carrier.stats
    n_tracks = len(tracked.tracker.tracks)
    assert n_tracks >= 1 and stats["carried"] >= 4 * n_tracks, stats
    assert stats["located"] <= 4 * n_tracks, "the 3D stage on frames 1, 4 and 7 (and 10)"
    assert gaps and np.median(gaps) < 0.02 and max(gaps) < 0.05, np.round(gaps, 3)
