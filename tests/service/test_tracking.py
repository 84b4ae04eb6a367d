"""Tracker: stable ids across frames, smoothing, time-to-live."""

from __future__ import annotations

from wheelchair_perception.schemas.detections import Detection
from wheelchair_perception.service.tracking import Tracker, TrackerConfig


def det(label: str, x: float, z: float = 2.0, yaw: float = 10.0, u: float = 100.0) -> Detection:
    return Detection(
        label=label,
        score=0.9,
        corners_px=[(u, 100.0), (u + 50, 100.0), (u + 50, 150.0), (u, 150.0)],
        center_m=(x, 0.0, z),
        size_m=(1.2, 0.6, 0.74),
        yaw_deg=yaw,
    )


def test_ids_are_stable_and_distinct_per_object() -> None:
    tr = Tracker()
    a = tr.update([det("desk", 0.0), det("desk", 2.0, u=400)], stamp_ns=0)
    b = tr.update([det("desk", 2.05, u=405), det("desk", 0.03, u=102)], stamp_ns=33_000_000)
    assert {d.id for d in a} == {1, 2}
    assert b[0].id == a[1].id and b[1].id == a[0].id


def test_labels_never_share_a_track() -> None:
    tr = Tracker()
    a = tr.update([det("desk", 0.0)], stamp_ns=0)
    b = tr.update([det("door", 0.0)], stamp_ns=1)
    assert a[0].id != b[0].id


def test_jump_beyond_gate_starts_a_new_track() -> None:
    tr = Tracker(TrackerConfig(gate_m=0.5, apparent_speed_mps=1.0))
    a = tr.update([det("box", 0.0)], stamp_ns=0)
    b = tr.update([det("box", 1.0, u=400.0)], stamp_ns=1)
    assert a[0].id != b[0].id


def test_smoothing_moves_toward_the_measurement() -> None:
    tr = Tracker(TrackerConfig(alpha=0.5))
    tr.update([det("desk", 0.0)], stamp_ns=0)
    out = tr.update([det("desk", 0.2)], stamp_ns=1)[0]
    assert out.center_m is not None
    assert abs(out.center_m[0] - 0.1) < 1e-9


def test_yaw_smoothing_wraps_modulo_180() -> None:
    tr = Tracker(TrackerConfig(alpha=0.5))
    tr.update([det("desk", 0.0, yaw=88.0)], stamp_ns=0)
    out = tr.update([det("desk", 0.0, yaw=-88.0)], stamp_ns=1)[0]
    assert out.yaw_deg is not None and abs(abs(out.yaw_deg) - 90.0) < 1.0


def test_2d_only_detections_associate_in_image_space() -> None:
    tr = Tracker()
    d0 = Detection(
        label="door", score=0.5, corners_px=[(0, 0), (10, 0), (10, 10), (0, 10)], reason="no depth"
    )
    d1 = d0.model_copy(update={"corners_px": [(5, 0), (15, 0), (15, 10), (5, 10)]})
    assert tr.update([d0], 0)[0].id == tr.update([d1], 1)[0].id


def test_time_to_live_withdraws_the_latest_entry() -> None:
    tr = Tracker(TrackerConfig(ttl_s=1.0))
    tr.update([det("bed", 0.0)], stamp_ns=0)
    assert "bed" in tr.latest_by_label()
    gone = tr.expire(now_ns=2_000_000_000)
    assert [t.label for t in gone] == ["bed"]
    assert tr.latest_by_label() == {}


def test_gate_grows_with_time_since_last_seen() -> None:
    tr = Tracker(TrackerConfig(gate_m=0.5, apparent_speed_mps=1.0))
    a = tr.update([det("box", 0.0)], stamp_ns=0)
    # 0.9 m after 0.5 s: within 0.5 + 1.0 * 0.5 = 1.0 m.
    b = tr.update([det("box", 0.9)], stamp_ns=500_000_000)
    assert a[0].id == b[0].id


def test_a_clock_set_back_does_not_keep_a_track_alive() -> None:
    """A track seen before the wall clock went back an hour is withdrawn after ttl_s anyway."""
    mono = [100.0]
    tr = Tracker(TrackerConfig(ttl_s=1.5), clock=lambda: mono[0])
    t0 = 1_800_000_000 * 10**9
    tr.update([det("desk", 0.0)], stamp_ns=t0)
    tolerance = 500_000_000
    back = t0 - 3600 * 10**9  # the wall clock after the step: the track is an hour "ahead"
    assert tr.expire(back, tolerance) == []  # just seen, by the monotonic clock
    mono[0] += 1.6
    assert [t.label for t in tr.expire(back + 1_600_000_000, tolerance)] == ["desk"]
    assert tr.latest_by_label() == {}


def test_stamps_within_the_tolerance_age_by_stamp() -> None:
    """A virtual clock ahead of the wall (the sim's, with a tolerance that allows it): the
    stamps alone decide, however long the receiver waited between frames."""
    mono = [0.0]
    tr = Tracker(TrackerConfig(ttl_s=1.5), clock=lambda: mono[0])
    day = 86_400 * 10**9
    t0 = 1_800_000_000 * 10**9
    tr.update([det("desk", 0.0)], stamp_ns=t0 + day)
    mono[0] += 60.0
    assert tr.expire(t0 + 60 * 10**9, 2 * day) == []
    assert tr.expire(t0 + day + 1_600_000_000) != []  # 1.6 s later on its own timeline
