"""2D evidence reaches the 3D selection: inliers when recognized, tracked points when tracked."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from wheelchair_perception.drivers.synthetic import Renderer, build_scene, camera_path
from wheelchair_perception.service.daemon.workers import MAX_SEEDS, _seeds_of
from wheelchair_perception.service.pipeline import Pipeline, TrackedPipeline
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


def _frames(n: int) -> list[Any]:
    renderer = Renderer(build_scene("room"), seed=0)
    poses = camera_path("drive_to_desk", 30)[10 : 10 + n]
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


def test_tracking_gives_the_tracked_points_in_full_size_pixels(room_model: Path, seen) -> None:
    pipe = Pipeline.from_model(room_model)
    tracked = TrackedPipeline(pipe)
    frames = _frames(3)
    tracked.track(frames[0])
    tracked.recognized(frames[0].seq, pipe.detect_2d(frames[0], {}))
    for f in frames[1:]:
        out = tracked.process(f)
    assert out.detections and seen
    s = seen[-1]
    assert s is not None and s.shape[0] >= tracked.tracker.config.min_points
    # Full-size pixels on the object: inside its (tracked) quadrilateral.
    assert _inside(s, out.detections[-1].corners_px) > 0.95


def test_the_recognizer_sends_at_most_max_seeds() -> None:
    class Det:
        inlier_xy = np.arange(1000, dtype=float).reshape(500, 2)

    s = _seeds_of(Det())
    assert s.shape == (MAX_SEEDS, 2)
    np.testing.assert_array_equal(s[[0, -1]], [[0, 1], [998, 999]])
    assert _seeds_of(object()).shape == (0, 2)
