"""Scoring a DetectionSet stream against ground truth (pure)."""

from __future__ import annotations

import pytest
from wheelchair_perception.bench.accuracy import (
    compare,
    first_detection_delays,
    in_view,
    inside_fraction,
    score_stream,
)
from wheelchair_perception.schemas.detections import Detection, DetectionSet

SIZE = (640, 480)


def _gt(label: str, box: tuple[float, float, float, float], **kw: object) -> dict[str, object]:
    x0, y0, x1, y1 = box
    obj: dict[str, object] = {
        "label": label,
        "corners_px": [[x0, y0], [x1, y0], [x1, y1], [x0, y1]],
        "center_cam": [0.0, 0.0, 2.0],
        "size_lwh": [1.2, 0.6, 0.74],
        "yaw_deg": 10.0,
        "distance_m": 1.8,
        "visible_fraction": 1.0,
        "in_front": True,
    }
    obj.update(kw)
    return obj


def _det(label: str, centre: tuple[float, float], **kw: object) -> Detection:
    u, v = centre
    quad = [(u - 10, v - 10), (u + 10, v - 10), (u + 10, v + 10), (u - 10, v + 10)]
    return Detection(label=label, score=0.9, corners_px=quad, **kw)  # type: ignore[arg-type]


def test_matching_precision_recall_and_errors() -> None:
    truth = [
        [
            _gt("desk", (100, 100, 300, 300)),
            _gt("door", (400, 0, 600, 470)),
            _gt("bed", (0, 0, 50, 50), visible_fraction=0.2),  # mostly hidden: not in view
        ]
    ]
    ds = DetectionSet(
        seq=0,
        stamp_ns=1,
        detections=[
            _det(
                "desk",
                (200, 200),
                center_m=(0.0, 0.0, 2.01),
                size_m=(1.21, 0.58, 0.74),
                yaw_deg=12.0,
                distance_m=1.85,
            ),
            _det("desk", (210, 210)),  # a second desk at the same place: one object, one match
            _det("astronaut", (450, 100)),  # a class that is not in the room: false
            _det("door", (10, 10)),  # right label, wrong place
        ],
    )
    s = score_stream([ds], truth, SIZE)
    assert s["in_view"] == 2 and s["detections"] == 4 and s["matched"] == 1
    assert s["precision"] == pytest.approx(0.25) and s["recall"] == pytest.approx(0.5)
    assert s["center_m"]["mean"] == pytest.approx(0.01)
    assert s["size_m"]["mean"] == pytest.approx((0.01 + 0.02 + 0.0) / 3)
    assert s["yaw_deg"]["mean"] == pytest.approx(2.0)
    assert s["distance_m"]["mean"] == pytest.approx(0.05)


def test_stream_frames_wrap_around_the_recording() -> None:
    truth = [[_gt("desk", (100, 100, 300, 300))], [_gt("desk", (400, 100, 600, 300))]]
    sets = [
        DetectionSet(seq=seq, stamp_ns=1, detections=[_det("desk", (500, 200))])
        for seq in (1, 3, 2)  # seq 3 is frame 1 of the second loop, seq 2 frame 0
    ]
    s = score_stream(sets, truth, SIZE)
    assert s["frames"] == 3 and s["matched"] == 2 and s["in_view"] == 3


def test_in_view_and_compare() -> None:
    assert in_view(_gt("desk", (0, 0, 1, 1)))
    assert not in_view(_gt("desk", (0, 0, 1, 1), distance_m=6.0))
    assert not in_view(_gt("desk", (0, 0, 1, 1), in_front=False))
    slow = {"precision": 0.7, "recall": 0.6, "center_m": {"mean": 0.030}}
    fast = {"precision": 0.76, "recall": 0.8, "center_m": {"mean": 0.027}}
    d = compare(slow, fast)
    assert d["precision_points"] == pytest.approx(6.0)
    assert d["recall_points"] == pytest.approx(20.0)
    assert d["center_mm"] == pytest.approx(-3.0)


def test_paired_comparison_uses_the_objects_both_modes_matched() -> None:
    truth = [[_gt("desk", (100, 100, 300, 300)), _gt("door", (400, 0, 600, 470))]]
    box = {"size_m": (1.2, 0.6, 0.74), "yaw_deg": 10.0, "distance_m": 1.8}
    slow = DetectionSet(
        seq=0, stamp_ns=1, detections=[_det("desk", (200, 200), center_m=(0, 0, 2.01), **box)]
    )
    fast = DetectionSet(
        seq=0,
        stamp_ns=1,
        detections=[
            _det("desk", (200, 200), center_m=(0, 0, 2.02), **box),
            _det("door", (500, 200), center_m=(0, 0, 2.5), **box),  # a harder extra match
        ],
    )
    d = compare(score_stream([slow], truth, SIZE), score_stream([fast], truth, SIZE))
    assert d["paired"] == 1
    assert d["paired_center_mm"] == pytest.approx(10.0)
    assert d["center_mm"] == pytest.approx((0.02 + 0.5) / 2 * 1e3 - 10.0)


def test_time_to_first_detection_of_objects_entering_the_view() -> None:
    period = 33_333_333
    desk = _gt("desk", (100, 100, 200, 200))
    gone = _gt("desk", (100, 100, 200, 200), visible_fraction=0.1)
    door = _gt("door", (300, 100, 400, 300))
    # Frames 0-2: nothing in view; the desk enters at 3, the door at 5 (never detected).
    truth = [[gone], [gone], [gone], [desk], [desk], [desk, door], [desk, door], [desk, door]]
    sets = []
    for s in range(8):
        dets = [_det("desk", (150, 150))] if s >= 5 else []  # the desk first found in frame 5
        stamp = 1_000_000_000 + s * period
        sets.append(DetectionSet(seq=s, stamp_ns=stamp, published_ns=stamp + 40_000_000,
                                 detections=dets))  # fmt: skip
    got = first_detection_delays(sets, truth, 30.0, max_wait_s=0.5)
    assert got["entries"] == 2 and got["detected"] == 1 and got["missed"] == 1
    assert got["by_label"] == {
        "desk": {"entries": 1, "detected": 1},
        "door": {"entries": 1, "detected": 0},
    }
    # Entered at frame 3, first held by frame 5's set, published 40 ms after its capture.
    assert got["p50_ms"] == pytest.approx(2 * period / 1e6 + 40.0, abs=0.01)


def test_time_to_first_detection_dates_frames_whose_set_was_lost() -> None:
    period = 33_333_333
    truth = [[_gt("desk", (0, 0, 10, 10), visible_fraction=0.0)], [_gt("desk", (0, 0, 10, 10))]]
    truth += [[_gt("desk", (0, 0, 10, 10))]] * 3
    sets = [
        DetectionSet(seq=0, stamp_ns=0, published_ns=10),
        # frame 1 (the entry) never arrived; frame 2's set holds the desk
        DetectionSet(
            seq=2,
            stamp_ns=2 * period,
            published_ns=2 * period + 50_000_000,
            detections=[_det("desk", (5, 5))],
        ),
    ]
    got = first_detection_delays(sets, truth, 30.0)
    assert got["detected"] == 1
    assert got["p50_ms"] == pytest.approx(period / 1e6 + 50.0, abs=0.01)


def test_time_to_first_detection_starts_when_half_the_object_is_inside_the_image() -> None:
    period = 33_333_333
    # A desk 200 px wide turning into view from the right edge (640): 10 %, 40 %, 60 %, 100 %.
    truth = [[]] + [[_gt("desk", (x, 100, x + 200, 300))] for x in (620, 560, 520, 400)]
    sets = [
        DetectionSet(
            seq=s,
            stamp_ns=s * period,
            published_ns=s * period + 30_000_000,
            detections=[_det("desk", (600, 200))] if s == 4 else [],
        )
        for s in range(5)
    ]
    # Without the image size the clock starts at the first column (frame 1), with it at 60 %.
    assert first_detection_delays(sets, truth, 30.0)["p50_ms"] == pytest.approx(
        3 * period / 1e6 + 30.0, abs=0.01
    )
    got = first_detection_delays(sets, truth, 30.0, size=SIZE)
    assert got["entries"] == 1 and got["p50_ms"] == pytest.approx(period / 1e6 + 30.0, abs=0.01)
    assert inside_fraction(truth[2][0], SIZE) == pytest.approx(79 / 200)
