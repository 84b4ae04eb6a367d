"""Targets from the structure detectors (source 'geometry' / 'both'): doors by their state,
their reason and the clear width they give; the remembered obstacles beside a stopped chair."""

from __future__ import annotations

import math

import numpy as np
import pytest
from wheelchair_perception.clients.controller.behaviours import refusal_reason
from wheelchair_perception.clients.controller.config import (
    BehaviourConfig,
    ChairConfig,
    ControllerConfig,
)
from wheelchair_perception.clients.controller.geometry import Pose2
from wheelchair_perception.clients.controller.memory import CameraView, ObstacleMemory
from wheelchair_perception.clients.controller.targets import (
    TargetTracker,
    box_obstacle_points,
    target_kind,
    target_obstacle_points,
)
from wheelchair_perception.schemas.control import ControlMode
from wheelchair_perception.schemas.detections import Detection, DoorInfo, Pose2D

from .conftest import Feeder, desk_detection, door_detection


def _drive(feeder: Feeder, n: int, **kw):
    out = None
    for _ in range(n):
        out = feeder.tick(**kw)
    return out


def geometric_door(
    distance_m: float = 3.0,
    opening_m: float = 1.3,
    *,
    state: str = "open",
    clear_m: float | None = None,
    passage_y_m: float = 0.0,
    reason: str | None = None,
    label: str = "door",
    source: str = "geometry",
) -> Detection:
    """A door ahead as the structure detectors report it (base frame, plane across the path).

    clear_m: the clear width (an ajar leaf's passage; default the opening); passage_y_m: its
    centre's lateral position, carried by the approach pose.
    """
    clear = opening_m if clear_m is None else clear_m
    closed = state == "closed"
    passable = not closed and reason is None and clear >= 1.0
    return Detection(
        id=7,
        label=label,
        score=0.8,
        corners_px=[(0, 0), (10, 0), (10, 10), (0, 10)],
        source=source,  # type: ignore[arg-type]
        size_m=(opening_m + 0.12, 0.14, 2.05),
        base_position_m=(distance_m, 0.0, 1.0),
        base_yaw_deg=90.0,
        distance_m=distance_m,
        door=DoorInfo(
            opening_width_m=clear,
            required_width_m=1.0,
            closed=closed,
            passable=passable,
            approach=Pose2D(x_m=distance_m - 1.0, y_m=passage_y_m, yaw_deg=0.0),
            state=state,  # type: ignore[arg-type]
            reason=reason if reason is not None else (None if passable else "too_narrow"),
        ),
    )


def test_kind_by_label_or_by_the_affordance_of_a_measured_detection() -> None:
    assert target_kind(geometric_door()) == "door"
    # Fused with a 2D detection: the 2D label names the instance, the geometry measures it.
    assert target_kind(geometric_door(label="office_door", source="both")) == "door"
    named = desk_detection().model_copy(update={"label": "oak_desk", "source": "geometry"})
    assert target_kind(named) == "desk"
    # An appearance-only detection of another class is no target, whatever it carries.
    other = desk_detection().model_copy(update={"label": "oak_desk"})
    assert target_kind(other) is None


def test_a_geometric_door_engages_door_passing(feeder: Feeder) -> None:
    out = _drive(feeder, 30, v=0.5, detections=[geometric_door()])
    assert out.status.mode == ControlMode.DOOR
    assert out.status.target_label == "door" and out.status.target_id == 7
    assert out.status.refused is None


def test_a_fused_door_with_an_instance_label_is_a_door_target(feeder: Feeder) -> None:
    det = geometric_door(label="office_door", source="both")
    out = _drive(feeder, 30, v=0.5, detections=[det])
    assert out.status.mode == ControlMode.DOOR
    assert out.status.target_label == "door"
    assert list(feeder.ctrl.tracker.targets) == [("door", 7)]


def test_closed_geometric_door_is_refused_with_the_reason_in_the_status(
    feeder: Feeder,
) -> None:
    det = geometric_door(state="closed", reason="closed")
    out = _drive(feeder, 40, v=0.5, detections=[det])
    assert out.status.mode == ControlMode.SHARED
    assert out.status.refused == "door closed: open it first"
    assert out.status.refused in out.status.message
    assert out.status.target_label == "door"


def test_blocked_door_is_refused_with_why(feeder: Feeder) -> None:
    det = geometric_door(reason="blocked")
    out = _drive(feeder, 40, v=0.5, detections=[det])
    assert out.status.mode == ControlMode.SHARED
    assert out.status.refused is not None and "blocked" in out.status.refused


def test_ajar_door_too_narrow_beside_its_leaf_is_refused(feeder: Feeder) -> None:
    det = geometric_door(opening_m=1.3, state="ajar", clear_m=0.62, passage_y_m=-0.3)
    out = _drive(feeder, 40, v=0.5, detections=[det])
    assert out.status.mode == ControlMode.SHARED
    assert out.status.refused is not None
    assert "too narrow" in out.status.refused and "0.62" in out.status.refused
    assert "leaf" in out.status.refused and "1.00" in out.status.refused


def test_ajar_door_wide_enough_is_passed_on_its_clear_passage(feeder: Feeder) -> None:
    """The behaviour lines up with the passage the leaf leaves (the detection's approach),
    not with the opening's centre; the leaf's side of the opening is an obstacle."""
    det = geometric_door(opening_m=1.3, state="ajar", clear_m=1.12, passage_y_m=-0.09)
    out = _drive(feeder, 30, v=0.5, detections=[det])
    assert out.status.mode == ControlMode.DOOR and out.status.refused is None
    (t,) = feeder.ctrl.tracker.targets.values()
    assert t.anchor.y == pytest.approx(-0.09, abs=1e-6)
    assert t.values["opening_width_m"] == pytest.approx(1.12)
    pts = target_obstacle_points(t, ChairConfig())
    y = pts[:, 1]
    # The passage, -0.65 .. +0.47 m, is free; the leaf's side (+0.47 .. +0.71) is blocked.
    assert not np.any((y > -0.09 - 0.56 + 0.01) & (y < -0.09 + 0.56 - 0.01))
    assert np.any((y > 0.5) & (y < 0.7))
    assert np.any(y < -0.66)


def test_a_closed_door_is_one_obstacle_and_an_open_one_keeps_its_opening() -> None:
    chair = ChairConfig()
    closed = box_obstacle_points(geometric_door(state="closed", reason="closed"), chair)
    assert np.any(np.abs(closed[:, 1]) < 0.05)  # across the opening
    opened = box_obstacle_points(geometric_door(), chair)
    assert not np.any(np.abs(opened[:, 1]) < 0.64)


def test_a_door_shut_while_passing_stops_the_behaviour(feeder: Feeder) -> None:
    out = _drive(feeder, 30, v=0.5, detections=[geometric_door()])
    assert out.status.mode == ControlMode.DOOR
    shut = geometric_door(state="closed", reason="closed")
    out = feeder.tick(v=0.5, detections=[shut])
    assert out.status.mode == ControlMode.DOOR  # one odd frame is not believed
    out = feeder.tick(v=0.5, detections=[shut])
    assert out.status.mode == ControlMode.SHARED  # two in a row are
    assert out.status.refused == "door closed: open it first"
    assert out.info.v_ref == 0.0  # that tick: no push from the plan nor the user, braking
    assert "failed" in out.info.events


def test_width_noise_at_the_limit_does_not_stop_a_started_behaviour(feeder: Feeder) -> None:
    out = _drive(feeder, 30, v=0.5, detections=[geometric_door(opening_m=1.02)])
    assert out.status.mode == ControlMode.DOOR
    out = _drive(feeder, 5, v=0.5, detections=[geometric_door(opening_m=0.99)])
    assert out.status.mode == ControlMode.DOOR


def test_geometric_target_boxes_are_not_counted_twice_as_obstacles() -> None:
    """With recognition on, a geometric door is a tracked target (its jambs come from the
    target); with it off, the same detection's box outline is an obstacle."""
    det = geometric_door(label="office_door", source="both")
    on = Feeder()
    on.tick(detections=[det])
    assert on.ctrl._box_points_odom.shape[0] == 0
    off = Feeder(ControllerConfig(recognition=False))
    off.tick(detections=[det])
    assert off.ctrl._box_points_odom.shape[0] > 0


def test_obstacles_out_of_view_near_a_stopped_chair_are_kept() -> None:
    """A chair stopped longer than the memory must still know the wall beside it (turning on
    the spot would sweep into it); what the camera sees again, or what is far, is not kept."""
    mem = ObstacleMemory(memory_s=15.0, keep_near_m=1.5, view=CameraView())
    pose = Pose2(0.0, 0.0, 0.0)
    side = np.array([[0.3, 0.8, 0.35]])  # beside the chair: out of the 57° view
    ahead = np.array([[1.2, 0.0, 0.35]])  # in view, nothing there any more
    far = np.array([[-3.0, 0.0, 0.35]])  # behind, far
    for p in (side, ahead, far):
        mem.add(0.0, p)
    got = mem.points(10.0, pose)
    assert got.shape[0] == 3
    got = mem.points(30.0, pose)
    assert got.shape[0] == 1 and got[0, :2] == pytest.approx([0.3, 0.8])
    # Driven away, the kept cell ages out like the others.
    assert mem.points(31.0, Pose2(5.0, 0.0, 0.0)).shape[0] == 0
    assert len(mem) == 0


def test_keep_near_off_is_the_plain_time_memory() -> None:
    mem = ObstacleMemory(memory_s=15.0)
    mem.add(0.0, np.array([[0.3, 0.8, 0.35]]))
    assert mem.points(30.0, Pose2(0.0, 0.0, 0.0)).shape[0] == 0


def test_camera_view_from_ahead_of_the_axle() -> None:
    view = CameraView(x_m=0.45, half_fov_rad=math.radians(28.5), min_range_m=0.5)
    pts = np.array([[2.0, 0.0], [1.0, 0.5], [0.7, 0.0], [3.0, 1.2]])
    # (1.0, 0.5) is 27° off the axle's heading but 42° off the camera's: not seen.
    assert view.sees(pts).tolist() == [True, False, False, True]


def test_tracker_votes_the_door_state_over_its_sightings() -> None:
    tracker = TargetTracker(BehaviourConfig())
    tracker.update([geometric_door()], Pose2(0, 0, 0), 0.0)
    tracker.update([geometric_door(reason="blocked")], Pose2(0, 0, 0), 0.2)
    (t,) = tracker.targets.values()
    assert t.flags["door_reason"] is None and t.flags["passable"]  # one frame: no
    for _ in range(2):
        tracker.update([geometric_door(state="closed", reason="closed")], Pose2(0, 0, 0), 0.4)
    assert t.flags["closed"] and t.flags["door_state"] == "closed"
    assert t.flags["door_reason"] == "closed" and not t.flags["passable"]
    for i in range(4):
        tracker.update([geometric_door()], Pose2(0, 0, 0), 0.6 + 0.2 * i)
    assert not t.flags["closed"] and t.flags["door_state"] == "open"
    assert t.flags["door_reason"] is None


def test_one_odd_blocked_frame_does_not_refuse_a_door(feeder: Feeder) -> None:
    dets = [geometric_door() for _ in range(29)]
    dets[20] = geometric_door(reason="blocked")
    out = None
    for d in dets:
        out = feeder.tick(v=0.5, detections=[d])
    assert out is not None and out.status.mode == ControlMode.DOOR
    assert out.status.refused is None


def test_a_door_seen_through_a_door_is_another_target() -> None:
    """The walls behind an open doorway can show a second opening 0.8 m further on: it is no
    sighting of the first door (whose flags it would otherwise set)."""
    tracker = TargetTracker(BehaviourConfig())
    tracker.update([geometric_door(3.0)], Pose2(0, 0, 0), 0.0)
    behind = geometric_door(3.8, state="ajar", clear_m=0.5).model_copy(update={"id": 8})
    tracker.update([behind], Pose2(0, 0, 0), 0.2)
    assert sorted(tracker.targets) == [("door", 7), ("door", 8)]
    assert tracker.targets[("door", 7)].flags["passable"]
    # Beside it in its own plane (a duplicate report of the same opening): the same door.
    beside = geometric_door(3.05).model_copy(update={"id": 9})
    tracker.update([beside], Pose2(0, 0, 0), 0.4)
    assert ("door", 9) not in tracker.targets


def test_appearance_door_without_state_still_works(feeder: Feeder) -> None:
    """A wire-version-1 door (state 'unknown', no reason) is judged by its width as before."""
    out = _drive(feeder, 30, v=0.5, detections=[door_detection(3.0, 1.2)])
    assert out.status.mode == ControlMode.DOOR


def test_ajar_door_centre_line_is_not_pulled_toward_the_leaf() -> None:
    """By the wall plane the depth sees a jamb and the leaf's hinged end; the passage is
    bounded by the leaf's edge out in the room, so the line stays on the detection's passage
    (an open door's line is refined from the same kind of points: the test above)."""
    from wheelchair_perception.clients.controller.behaviours import DoorPassing

    tracker = TargetTracker(BehaviourConfig())
    det = geometric_door(opening_m=1.3, state="ajar", clear_m=1.14, passage_y_m=-0.08)
    tracker.update([det], Pose2(0, 0, 0), 0.0)
    (t,) = tracker.targets.values()
    beh = DoorPassing(t, ControllerConfig())
    ys = np.round(np.arange(-1.8, 1.81, 0.02), 4)
    near = ys[(ys <= -0.65) | (ys >= 0.61)]  # the jamb at -0.65, the leaf's hinge end at +0.61
    pts = np.stack([np.full_like(near, 2.93), near, np.full_like(near, 0.35)], 1)
    for _ in range(40):
        beh.observe(pts, Pose2(0.0, 0.0, 0.0), t)
    assert beh.centre_line(t).y == pytest.approx(-0.08, abs=1e-6)
    assert beh.measured_opening_m is None


def test_a_track_id_that_jumps_off_the_door_plane_is_not_that_door() -> None:
    """The service's tracker can carry a door's id over to a false opening seen through it:
    the controller keeps the door it had and makes the other a target of its own."""
    tracker = TargetTracker(BehaviourConfig())
    tracker.update([geometric_door(3.0)], Pose2(0, 0, 0), 0.0)
    jumped = geometric_door(3.6, state="ajar", clear_m=0.9, reason="too_narrow")
    tracker.update([jumped], Pose2(0, 0, 0), 0.2)  # the same id 7, 0.6 m behind the plane
    assert len(tracker.targets) == 2
    door = tracker.targets[("door", 7)]
    assert door.centre_xy[0] == pytest.approx(3.0, abs=1e-6) and door.flags["passable"]


def test_outline_obstacles_only_from_targets_seen_often_or_active() -> None:
    f = Feeder()
    # A door seen twice, standing still: not yet an obstacle outline.
    for _ in range(2):
        f.tick(v=0.0, detections=[geometric_door(2.0)])
    pose = Pose2(0.0, 0.0, 0.0)
    few = f.ctrl.obstacle_points(f.t_ns, pose)
    for _ in range(4):
        f.tick(v=0.0, detections=[geometric_door(2.0)])
    many = f.ctrl.obstacle_points(f.t_ns, pose)
    assert many.shape[0] > few.shape[0]
    at_door = np.abs(many[:, 0] - 2.0) < 0.1
    assert np.any(at_door) and not np.any(np.abs(few[:, 0] - 2.0) < 0.1)


def _bed(side: str, approach: bool) -> Detection:
    """A geometric bed ahead, long axis along the chair's heading, its parking spot on the
    right when its free side is seen."""
    from wheelchair_perception.schemas.detections import BedInfo

    return Detection(
        id=11,
        label="bed",
        score=0.8,
        corners_px=[(0, 0), (10, 0), (10, 10), (0, 10)],
        source="geometry",
        size_m=(2.0, 0.9, 0.55),
        base_position_m=(3.5, 0.3, 0.27),
        base_yaw_deg=0.0,
        distance_m=2.5,
        bed=BedInfo(
            free_side=side,
            free_space_m=2.0 if side != "unknown" else 0.0,
            accostable=side != "unknown",
            approach=Pose2D(x_m=3.5, y_m=-0.8, yaw_deg=0.0) if approach else None,
        ),
    )


def test_a_bed_whose_free_side_is_not_seen_yet_keeps_or_waits_for_its_parking_spot() -> None:
    tracker = TargetTracker(BehaviourConfig())
    tracker.update([_bed("unknown", False)], Pose2(0, 0, 0), 0.0)
    (t,) = tracker.targets.values()
    reason = refusal_reason(t, ChairConfig())
    assert reason is not None and "not seen yet" in reason
    # Seen from closer: the parking spot replaces the box-centre guess of the first sighting.
    tracker.update([_bed("right", True)], Pose2(0, 0, 0), 0.2)
    (t,) = tracker.targets.values()
    assert (t.anchor.x, t.anchor.y) == pytest.approx((3.5, -0.8))
    assert refusal_reason(t, ChairConfig()) is None
    # Then unseen again (the chair turned): the spot and the free side stand.
    tracker.update([_bed("unknown", False)], Pose2(0, 0, 0), 0.4)
    (t,) = tracker.targets.values()
    assert (t.anchor.x, t.anchor.y) == pytest.approx((3.5, -0.8))
    assert t.flags["free_side"] == "right" and t.last_seen_s == 0.4


def test_one_frame_saying_no_side_is_free_does_not_refuse_a_known_bed() -> None:
    tracker = TargetTracker(BehaviourConfig())
    tracker.update([_bed("right", True)], Pose2(0, 0, 0), 0.0)
    tracker.update([_bed("none", False)], Pose2(0, 0, 0), 0.2)
    (t,) = tracker.targets.values()
    assert t.flags["free_side"] == "right" and refusal_reason(t, ChairConfig()) is None
    tracker.update([_bed("none", False)], Pose2(0, 0, 0), 0.4)  # twice in a row: believed
    (t,) = tracker.targets.values()
    reason = refusal_reason(t, ChairConfig())
    assert reason is not None and "no free side" in reason


def _cut_desk(knee_width_m: float) -> Detection:
    """A desk whose knee space runs out of the image: its width is a lower bound."""
    det = desk_detection(3.0, knee_width_m=knee_width_m)
    assert det.desk is not None
    return det.model_copy(
        update={"desk": det.desk.model_copy(update={"knee_width_complete": False})}
    )


def test_a_desk_cut_by_the_view_is_not_refused_for_the_width_it_does_not_show(
    feeder: Feeder,
) -> None:
    # 0.81 m seen of a 1.10 m knee space (the rest out of the image): no width to judge yet.
    tracker = TargetTracker(BehaviourConfig())
    tracker.update([_cut_desk(0.81)], Pose2(0, 0, 0), 0.0)
    (t,) = tracker.targets.values()
    assert "knee_width_m" not in t.values and "dockable" not in t.flags
    assert refusal_reason(t, ChairConfig()) is None
    out = _drive(feeder, 40, v=0.5, detections=[_cut_desk(0.81)])
    assert out.status.mode == ControlMode.DESK and out.status.refused is None


def test_a_desk_started_unjudged_is_judged_once_its_knee_space_is_seen_whole(
    feeder: Feeder,
) -> None:
    out = _drive(feeder, 40, v=0.5, detections=[_cut_desk(0.6)])
    assert out.status.mode == ControlMode.DESK
    # Seen whole now, and too narrow for the chair: the behaviour stops and says why.
    out = feeder.tick(v=0.5, detections=[desk_detection(3.0, knee_width_m=0.75)])
    assert out.status.mode == ControlMode.SHARED
    assert out.status.refused is not None and "too narrow: 0.75 m" in out.status.refused
    assert feeder.ctrl.manager.completed[-1] == ("desk", "failed")


def test_a_desk_seen_whole_keeps_its_width_when_later_views_cut_it() -> None:
    tracker = TargetTracker(BehaviourConfig())
    tracker.update([desk_detection(3.0, knee_width_m=1.1)], Pose2(0, 0, 0), 0.0)
    tracker.update([_cut_desk(0.5)], Pose2(0, 0, 0), 0.2)
    (t,) = tracker.targets.values()
    assert t.values["knee_width_m"] == pytest.approx(1.1)
    assert refusal_reason(t, ChairConfig()) is None


def test_a_desk_cut_by_the_view_barely_moves_where_the_whole_desk_was_seen() -> None:
    # Close to the desk the view cuts it: the part seen is off to one side of the whole.
    tracker = TargetTracker(BehaviourConfig())
    tracker.update([desk_detection(3.0)], Pose2(0, 0, 0), 0.0)
    (t,) = tracker.targets.values()
    y0 = t.anchor.y
    cut = _cut_desk(0.6)
    assert cut.base_position_m is not None and cut.desk is not None and cut.desk.approach
    shifted = cut.model_copy(
        update={
            "base_position_m": (cut.base_position_m[0], 0.3, cut.base_position_m[2]),
            "desk": cut.desk.model_copy(
                update={"approach": cut.desk.approach.model_copy(update={"y_m": 0.3})}
            ),
        }
    )
    for k in range(5):
        tracker.update([shifted], Pose2(0, 0, 0), 0.2 * (k + 1))
    (t,) = tracker.targets.values()
    assert abs(t.anchor.y - y0) < 0.08, t.anchor
