"""QuadTracker: recognized quadrilaterals carried through frames by optical flow."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from wheelchair_perception.service.vision2d.geometry import corner_error_fraction
from wheelchair_perception.service.vision2d.quadtrack import QuadTracker, QuadTrackerConfig, box_iou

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
