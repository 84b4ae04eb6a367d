"""QuadTracker: recognized quadrilaterals carried through frames by optical flow."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from wheelchair_perception.service.vision2d.geometry import corner_error_fraction
from wheelchair_perception.service.vision2d.quadtrack import (
    QuadTracker,
    QuadTrackerConfig,
    as_dicts,
    box_iou,
)

W, H = 640, 480


@pytest.fixture(scope="module")
def sequence(photos: dict[str, np.ndarray]) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """A photo on a textured background, moving and turning: frames and true corners.

    The object (the coffee photo, 200 px wide) slides right and down, grows (the camera comes
    closer) and turns in perspective: each frame is the photo warped by a known homography.
    """
    rng = np.random.default_rng(3)
    bg = cv2.GaussianBlur(rng.integers(0, 255, (H, W, 3), dtype=np.uint8), (0, 0), 3)
    obj = cv2.resize(photos["coffee"], (200, 134))
    h, w = obj.shape[:2]
    src = np.float32([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]])
    frames, corners = [], []
    for i in range(40):
        s = 1.0 + 0.01 * i
        x, y = 150 + 4.0 * i, 120 + 2.0 * i
        skew = 0.6 * i  # the right side grows: perspective turn
        dst = np.float32(
            [
                [x, y],
                [x + w * s, y - skew],
                [x + w * s, y + h * s + skew],
                [x, y + h * s],
            ]
        )
        M = cv2.getPerspectiveTransform(src, dst)
        img = bg.copy()
        warped = cv2.warpPerspective(obj, M, (W, H))
        mask = cv2.warpPerspective(np.full((h, w), 255, np.uint8), M, (W, H))
        img[mask > 0] = warped[mask > 0]
        frames.append(img)
        corners.append(dst.astype(np.float64))
    return frames, corners


def _det(label: str, corners: np.ndarray, score: float = 0.9) -> dict[str, object]:
    return {"label": label, "score": score, "corners_px": corners, "inliers": 40}


def test_follows_a_moving_object(sequence: tuple[list[np.ndarray], list[np.ndarray]]) -> None:
    frames, truth = sequence
    qt = QuadTracker()
    qt.step(0, frames[0])
    qt.recognized(0, [_det("coffee", truth[0])])
    errors = []
    for i in range(1, len(frames)):
        tracks = qt.step(i, frames[i])
        assert len(tracks) == 1 and tracks[0].label == "coffee"
        errors.append(corner_error_fraction(tracks[0].corners_px, truth[i]))
    # 39 frames later (the object moved 160 px, grew 40 % and turned), still within 1 %.
    assert max(errors) < 0.01, max(errors)
    assert tracks[0].recognized_seq == 0 and tracks[0].seq == len(frames) - 1


def test_late_recognition_is_carried_to_the_current_frame(
    sequence: tuple[list[np.ndarray], list[np.ndarray]],
) -> None:
    frames, truth = sequence
    qt = QuadTracker()
    for i in range(12):
        qt.step(i, frames[i])
    # The recognizer worked on frame 3; its result arrives while frame 11 is the latest.
    qt.recognized(3, [_det("coffee", truth[3])])
    assert len(qt.tracks) == 1
    assert corner_error_fraction(qt.tracks[0].corners_px, truth[11]) < 0.01
    tracks = qt.step(12, frames[12])
    assert corner_error_fraction(tracks[0].corners_px, truth[12]) < 0.01


def test_a_recognition_older_than_the_history_is_dropped_and_counted(
    sequence: tuple[list[np.ndarray], list[np.ndarray]],
) -> None:
    frames, truth = sequence
    qt = QuadTracker(QuadTrackerConfig(history=5))
    for i in range(10):
        qt.step(i, frames[i])
    qt.recognized(2, [_det("coffee", truth[2])])
    assert qt.tracks == [] and qt.stats["late_dropped"] == 1


def test_a_confirming_recognition_reanchors_without_duplicating(
    sequence: tuple[list[np.ndarray], list[np.ndarray]],
) -> None:
    frames, truth = sequence
    qt = QuadTracker()
    qt.step(0, frames[0])
    qt.recognized(0, [_det("coffee", truth[0], score=0.6)])
    key = qt.tracks[0].key
    for i in range(1, 8):
        qt.step(i, frames[i])
    qt.recognized(7, [_det("coffee", truth[7], score=0.8)])
    assert len(qt.tracks) == 1
    t = qt.tracks[0]
    assert t.key == key and t.score == 0.8 and t.recognized_seq == 7
    # Another label at the same place is another object.
    qt.recognized(7, [_det("coffee", truth[7]), _det("chelsea", truth[7])])
    assert sorted(x.label for x in qt.tracks) == ["chelsea", "coffee"]


def test_the_known_size_of_the_last_recognition_goes_to_the_3d_stage(
    sequence: tuple[list[np.ndarray], list[np.ndarray]],
) -> None:
    """An enrolled instance's size rides with its track (the 3D stage completes the box with
    it); a re-anchoring recognition brings its own (a swapped model may know another)."""
    frames, truth = sequence
    qt = QuadTracker()
    qt.step(0, frames[0])
    qt.recognized(0, [{**_det("coffee", truth[0]), "known_size_m": (0.3, 0.2, 0.1)}])
    qt.step(1, frames[1])
    assert [d["known_size_m"] for d in as_dicts(qt.tracks)] == [(0.3, 0.2, 0.1)]
    qt.recognized(1, [_det("coffee", truth[1])])
    assert [d["known_size_m"] for d in as_dicts(qt.tracks)] == [None]


def test_missed_recognitions_end_a_track(
    sequence: tuple[list[np.ndarray], list[np.ndarray]],
) -> None:
    frames, truth = sequence
    qt = QuadTracker(QuadTrackerConfig(miss_limit=2))
    qt.step(0, frames[0])
    qt.recognized(0, [_det("coffee", truth[0])])
    for i in range(1, 5):
        qt.step(i, frames[i])
        qt.recognized(i, [])
        assert (len(qt.tracks) == 1) == (i <= 2), i
    assert qt.stats["lost_missed"] == 1


def test_an_object_that_leaves_is_lost(
    sequence: tuple[list[np.ndarray], list[np.ndarray]],
) -> None:
    frames, truth = sequence
    qt = QuadTracker()
    qt.step(0, frames[0])
    qt.recognized(0, [_det("coffee", truth[0])])
    blank = cv2.GaussianBlur(
        np.random.default_rng(9).integers(0, 255, (H, W, 3), np.uint8), (0, 0), 3
    )
    assert qt.step(1, blank) == []
    assert qt.stats["lost_points"] + qt.stats["lost_shape"] == 1


def test_a_detection_on_a_textureless_region_starts_no_track() -> None:
    qt = QuadTracker()
    flat = np.full((H, W, 3), 128, np.uint8)
    qt.step(0, flat)
    qt.recognized(0, [_det("coffee", np.array([[100, 100], [300, 100], [300, 250], [100, 250]]))])
    assert qt.tracks == []


def test_box_iou() -> None:
    a = np.array([[0, 0], [10, 0], [10, 10], [0, 10]], float)
    assert box_iou(a, a) == pytest.approx(1.0)
    assert box_iou(a, a + 5) == pytest.approx(25 / 175)
    assert box_iou(a, a + 20) == 0.0


def test_a_degenerate_or_resized_frame_drops_the_tracks_and_tracking_resumes(
    sequence: tuple[list[np.ndarray], list[np.ndarray]],
) -> None:
    # A 1 px high frame made cv2.resize raise, and any size change broke the optical flow
    # for every later frame (its previous image had the other size).
    frames, corners = sequence
    tracker = QuadTracker()
    tracker.step(0, frames[0])
    tracker.recognized(0, [_det("coffee", corners[0])])
    assert len(tracker.step(1, frames[1])) == 1
    for i, shape in enumerate([(1, W, 3), (1, 1, 3), (H // 2, W // 2, 3)], start=2):
        assert tracker.step(i, np.zeros(shape, np.uint8)) == []
    assert tracker.stats["lost_resized"] == 1
    tracker.step(5, frames[5])
    tracker.recognized(5, [_det("coffee", corners[5])])
    [t] = tracker.step(6, frames[6])
    assert corner_error_fraction(t.corners_px, corners[6]) < 0.05


# -- the recognition's inliers, carried as the 3D stage's seeds ----------------------------------


def _homography(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    return cv2.getPerspectiveTransform(src.astype(np.float32), dst.astype(np.float32))


def _grown(c: np.ndarray, f: float = 0.3) -> np.ndarray:
    centre = c.mean(axis=0)
    return centre + (c - centre) * (1.0 + 2.0 * f)


def _inliers(frame: np.ndarray, corners: np.ndarray, n: int = 60) -> np.ndarray:
    """Corner points well inside the object's true outline (what a homography's inliers are)."""
    mask = np.zeros(frame.shape[:2], np.uint8)
    cv2.fillConvexPoly(mask, np.round(_grown(corners, -0.1)).astype(np.int32), 255)
    gray = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
    pts = cv2.goodFeaturesToTrack(gray, n, 0.01, 6, mask=mask)
    return pts.reshape(-1, 2).astype(np.float64)


def _back_to_first(seeds: np.ndarray, truth: list[np.ndarray], i: int) -> np.ndarray:
    """Seeds of frame i mapped to frame 0 by the true motion."""
    H = _homography(truth[i], truth[0])
    return cv2.perspectiveTransform(seeds.reshape(1, -1, 2).astype(np.float64), H).reshape(-1, 2)


def _on_object(pts: np.ndarray, corners: np.ndarray) -> np.ndarray:
    quad = corners.astype(np.float32).reshape(-1, 1, 2)
    return np.array([cv2.pointPolygonTest(quad, (float(u), float(v)), True) >= -1 for u, v in pts])


def test_the_inliers_are_carried_as_the_seeds(
    sequence: tuple[list[np.ndarray], list[np.ndarray]],
) -> None:
    frames, truth = sequence
    inl = _inliers(frames[0], truth[0])
    qt = QuadTracker()
    qt.step(0, frames[0])
    # A quadrilateral grown 30 % on every side: its margin is the textured background.
    qt.recognized(0, [_det("coffee", _grown(truth[0])) | {"seeds_px": inl.tolist()}])
    [t] = qt.tracks
    assert t.is_seed.sum() == len(inl) and (~t.is_seed).sum() > 0  # inliers and corners
    np.testing.assert_allclose(as_dicts([t])[0]["seeds_px"], inl, atol=0.05)
    for i in range(1, 20):
        [t] = qt.step(i, frames[i])
        [d] = as_dicts([t], qt.config.scale)
        seeds = np.asarray(d["seeds_px"])
        assert qt.config.min_points <= len(seeds) <= len(inl)
        # Every seed is on the object, and is one of the inliers carried with it: mapped back
        # by the true motion, it is within the flow's drift of one (19 frames, the object
        # moved 160 px and grew 40 %: about 1 px, full-size, the spacing of the inliers is 6).
        assert _on_object(seeds, truth[i]).all()
        back = _back_to_first(seeds, truth, i)
        nearest = np.linalg.norm(back[:, None] - inl[None], axis=2).min(axis=1)
        assert np.median(nearest) < 1.5 and nearest.max() < 3.0, np.percentile(nearest, [50, 100])


def test_a_late_recognition_carries_its_inliers_to_the_current_frame(
    sequence: tuple[list[np.ndarray], list[np.ndarray]],
) -> None:
    frames, truth = sequence
    qt = QuadTracker()
    for i in range(12):
        qt.step(i, frames[i])
    inl = _inliers(frames[3], truth[3])
    qt.recognized(3, [_det("coffee", _grown(truth[3])) | {"inlier_xy": inl.astype(np.float32)}])
    [d] = as_dicts(qt.tracks, qt.config.scale)
    seeds = np.asarray(d["seeds_px"])
    assert len(seeds) >= 0.8 * len(inl) and _on_object(seeds, truth[11]).all()
    # In frame 11's coordinates: mapped back to frame 3 they are the inliers.
    back = cv2.perspectiveTransform(
        seeds.reshape(1, -1, 2), _homography(truth[11], truth[3])
    ).reshape(-1, 2)
    assert np.median(np.linalg.norm(back[:, None] - inl[None], axis=2).min(axis=1)) < 1.0


def test_the_inliers_survive_reanchoring_and_a_new_recognition_replaces_them(
    sequence: tuple[list[np.ndarray], list[np.ndarray]],
) -> None:
    frames, truth = sequence
    # Re-anchor on every lost point: only the generic corners are re-seeded.
    qt = QuadTracker(QuadTrackerConfig(reseed_fraction=1.0))
    qt.step(0, frames[0])
    inl = _inliers(frames[0], truth[0])
    qt.recognized(0, [_det("coffee", _grown(truth[0])) | {"seeds_px": inl.tolist()}])
    counts = []
    for i in range(1, 10):
        [t] = qt.step(i, frames[i])
        counts.append(int(t.is_seed.sum()))
        assert _on_object(t.seeds / qt.config.scale, truth[i]).all()
    assert counts == sorted(counts, reverse=True) and counts[-1] >= 0.5 * len(inl)
    # The next recognition's inliers replace the carried ones (no duplicates).
    new = _inliers(frames[9], truth[9], n=25)
    qt.recognized(9, [_det("coffee", _grown(truth[9])) | {"seeds_px": new.tolist()}])
    [t] = qt.tracks
    np.testing.assert_allclose(t.seeds / qt.config.scale, new, atol=0.01)


def test_without_inliers_no_seeds_and_malformed_ones_are_counted(
    sequence: tuple[list[np.ndarray], list[np.ndarray]],
) -> None:
    frames, truth = sequence
    qt = QuadTracker()
    qt.step(0, frames[0])
    bad = _det("chelsea", truth[0]) | {"seeds_px": [[1.0, 2.0, 3.0]]}
    qt.recognized(0, [_det("coffee", truth[0]), bad])
    assert qt.stats["bad_seeds"] == 1
    # Both tracked (by the generic corners), neither gives seeds: its quad decides alone.
    assert [d["seeds_px"] for d in as_dicts(qt.step(1, frames[1]))] == [None, None]
    # Inliers outside the image are left out; max_seeds bounds them.
    qt = QuadTracker(QuadTrackerConfig(max_seeds=10))
    qt.step(0, frames[0])
    inl = _inliers(frames[0], truth[0])
    qt.recognized(0, [_det("coffee", truth[0]) | {"seeds_px": [[-5, 10], *inl.tolist()]}])
    [t] = qt.tracks
    assert int(t.is_seed.sum()) == 10 and (t.seeds >= 0).all()


def test_each_seed_keeps_its_identity_through_steps_reanchoring_and_a_new_recognition(
    sequence: tuple[list[np.ndarray], list[np.ndarray]],
) -> None:
    """Seed identities pair the same points of the object across frames (what carries a 3D
    box by its points' motion): kept while a point is tracked, through a re-anchoring, and
    taken over by a new recognition's inlier that lands on an old seed."""
    frames, truth = sequence
    qt = QuadTracker(QuadTrackerConfig(reseed_fraction=1.0))
    qt.step(0, frames[0])
    inl = _inliers(frames[0], truth[0])
    qt.recognized(0, [_det("coffee", _grown(truth[0])) | {"seeds_px": inl.tolist()}])
    [t] = qt.tracks
    first = dict(zip(t.seed_ids.tolist(), (t.seeds / qt.config.scale).tolist(), strict=True))
    assert len(first) == len(inl) and len(set(t.ids.tolist())) == len(t.ids), "unique ids"
    for i in range(1, 8):
        [t] = qt.step(i, frames[i])
        [d] = as_dicts([t], qt.config.scale)
        assert d["track_key"] == t.key and len(d["seed_ids"]) == len(d["seeds_px"])
        # Each seed, mapped back by the true motion, is the inlier of frame 0 of its id.
        back = _back_to_first(np.asarray(d["seeds_px"]), truth, i)
        origin = np.array([first[k] for k in d["seed_ids"]])
        assert np.median(np.linalg.norm(back - origin, axis=1)) < 1.0
    # A new recognition with the frame's seeds again (the same keypoints found): same ids;
    # with points elsewhere: new ids.
    [d] = as_dicts([t], qt.config.scale)
    again = np.asarray(d["seeds_px"])
    qt.recognized(7, [_det("coffee", _grown(truth[7])) | {"seeds_px": again.tolist()}])
    [t2] = qt.tracks
    assert t2.key == t.key
    shared = set(t2.seed_ids.tolist()) & set(d["seed_ids"])
    assert len(shared) >= 0.9 * len(again)
    other = _inliers(frames[7], truth[7], n=25) + 3.0
    qt.recognized(7, [_det("coffee", _grown(truth[7])) | {"seeds_px": other.tolist()}])
    [t3] = qt.tracks
    assert not set(t3.seed_ids.tolist()) & set(d["seed_ids"])
