"""Target behaviours: intention, refusal with a reason, the user's override, the motion laws."""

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
from wheelchair_perception.clients.controller.geometry import Pose2, integrate_unicycle
from wheelchair_perception.clients.controller.motion import lane_control, lane_state, pose_control
from wheelchair_perception.clients.controller.targets import TargetTracker
from wheelchair_perception.schemas.control import ControlMode

from .conftest import Feeder, desk_detection, door_detection


def _drive(feeder: Feeder, n: int, **kw):
    out = None
    for _ in range(n):
        out = feeder.tick(**kw)
    return out


def test_pointing_at_a_door_engages_door_passing(feeder: Feeder) -> None:
    door = door_detection(3.0, 1.2)
    out = _drive(feeder, 10, v=0.5, detections=[door])
    assert out.status.mode == ControlMode.SHARED  # not yet: the dwell time is 1 s
    out = _drive(feeder, 20, v=0.5, detections=[door])
    assert out.status.mode == ControlMode.DOOR
    assert out.status.target_label == "door" and out.status.target_id == 1
    assert "door" in out.status.message
    assert out.status.refused is None


def test_pointing_away_does_not_engage(feeder: Feeder) -> None:
    door = door_detection(3.0, 1.2, lateral_m=2.5)  # 40° to the left
    out = _drive(feeder, 60, v=0.5, omega=-0.3, detections=[door])
    assert out.status.mode == ControlMode.SHARED


def test_standing_still_does_not_engage(feeder: Feeder) -> None:
    out = _drive(feeder, 60, v=0.0, detections=[door_detection(3.0, 1.2)])
    assert out.status.mode == ControlMode.SHARED


def test_too_narrow_door_is_refused_with_a_reason(feeder: Feeder) -> None:
    door = door_detection(3.0, 0.80)  # a 0.90 m chair needs 1.00 m
    out = _drive(feeder, 40, v=0.5, detections=[door])
    assert out.status.mode == ControlMode.SHARED
    assert out.status.refused is not None
    assert "too narrow" in out.status.refused
    assert "0.80" in out.status.refused and "1.00" in out.status.refused
    assert out.status.refused in out.status.message
    assert out.status.target_label == "door"


def test_too_low_desk_is_refused_with_a_reason(feeder: Feeder) -> None:
    desk = desk_detection(3.0, knee_height_m=0.55)
    out = _drive(feeder, 40, v=0.5, detections=[desk])
    assert out.status.mode == ControlMode.SHARED
    assert out.status.refused is not None and "too low" in out.status.refused
    assert "0.55" in out.status.refused


def test_too_narrow_desk_is_refused() -> None:
    tracker = TargetTracker(BehaviourConfig())
    tracker.update([desk_detection(3.0, knee_width_m=0.75)], Pose2(0, 0, 0), 0.0)
    (t,) = tracker.targets.values()
    reason = refusal_reason(t, ChairConfig())
    assert reason is not None and "too narrow" in reason


def test_dockable_desk_engages_docking(feeder: Feeder) -> None:
    out = _drive(feeder, 40, v=0.5, detections=[desk_detection(3.0)])
    assert out.status.mode == ControlMode.DESK
    assert out.status.refused is None


def test_pulling_back_cancels_the_behaviour(feeder: Feeder) -> None:
    door = door_detection(3.0, 1.2)
    out = _drive(feeder, 30, v=0.5, detections=[door])
    assert out.status.mode == ControlMode.DOOR
    out = _drive(feeder, 12, v=-0.3, detections=[door])
    assert out.status.mode == ControlMode.SHARED
    assert "cancelled" in out.status.message or out.status.mode == ControlMode.SHARED
    # Cancelled targets are not offered again at once.
    out = _drive(feeder, 30, v=0.5, detections=[door])
    assert out.status.mode == ControlMode.SHARED


def test_strong_opposite_turn_cancels_the_behaviour() -> None:
    f = Feeder()
    door = door_detection(3.0, 1.2, lateral_m=0.6)  # the plan turns left toward it
    out = _drive(f, 30, v=0.5, omega=0.2, detections=[door])
    assert out.status.mode == ControlMode.DOOR
    events = []
    for _ in range(15):
        out = f.tick(v=0.4, omega=-1.0, detections=[door])
        events += out.info.events
    assert out.status.mode == ControlMode.SHARED
    assert "cancelled" in events


def test_releasing_the_joystick_holds_then_ends(feeder: Feeder) -> None:
    door = door_detection(3.0, 1.2)
    before = _drive(feeder, 30, v=0.5, detections=[door])
    out = feeder.tick(v=0.0, detections=[door])
    assert out.status.mode == ControlMode.DOOR
    assert "hold the joystick" in out.status.message
    assert out.command.v_mps < before.command.v_mps  # braking
    out = _drive(feeder, 10, v=0.0, detections=[door])
    assert out.status.mode == ControlMode.DOOR and out.command.v_mps == 0.0
    out = _drive(feeder, 50, v=0.0, detections=[door])
    assert out.status.mode == ControlMode.SHARED
    assert out.command.v_mps == 0.0


@pytest.mark.parametrize(
    "start",
    [(-3.0, 0.8, 0.3), (-2.5, -1.2, -0.4), (-4.0, 0.2, 0.0), (-2.0, 1.0, 1.0)],
)
def test_pose_law_converges(start: tuple[float, float, float]) -> None:
    cfg = BehaviourConfig()
    p = Pose2(*start)
    goal = Pose2(0.0, 0.0, 0.0)
    rho = 1.0
    for _ in range(2000):
        v, w, rho = pose_control(p, goal, cfg, 0.5, 1.0)
        if rho < cfg.switch_distance_m:
            break
        p = integrate_unicycle(p, v, w, 0.05)
    assert rho < cfg.switch_distance_m
    assert abs(p.yaw) < math.radians(45)


def test_lane_law_converges_within_a_metre() -> None:
    # Critically damped with distance (6 /m): 10 cm and 8° are gone after a metre.
    cfg = BehaviourConfig()
    lane = Pose2(0.0, 0.0, 0.0)
    p = Pose2(-1.2, 0.10, math.radians(8))
    for _ in range(int(1.0 / (0.3 * 0.05))):
        st = lane_state(p, lane)
        w = lane_control(st, 0.3, cfg, 1.0)
        p = integrate_unicycle(p, 0.3, w, 0.05)
    st = lane_state(p, lane)
    assert abs(st.lateral_m) < 0.005
    assert abs(st.heading_rad) < math.radians(1.0)


def test_tracker_fuses_sightings_and_averages_noise() -> None:
    tracker = TargetTracker(BehaviourConfig())
    rng = np.random.default_rng(0)
    for i in range(40):
        d = door_detection(3.0 + rng.normal(0, 0.03), 1.2, lateral_m=rng.normal(0, 0.03))
        tracker.update([d], Pose2(0, 0, 0), i * 0.2)
    (t,) = tracker.targets.values()
    assert t.anchor.x == pytest.approx(3.0, abs=0.02)
    assert t.anchor.y == pytest.approx(0.0, abs=0.02)
    assert abs(t.anchor.yaw) < 0.02  # heading through the door, away from the chair
    assert t.values["opening_width_m"] == pytest.approx(1.2)
    assert t.n_seen == 40


def test_controller_only_obeys_with_recognition_off() -> None:
    f = Feeder(ControllerConfig(recognition=False))
    out = _drive(f, 60, v=0.5, detections=[door_detection(3.0, 0.8)])
    assert out.status.mode == ControlMode.SHARED
    assert out.status.refused is None


def test_door_centre_line_is_refined_from_depth_points() -> None:
    from wheelchair_perception.clients.controller.behaviours import DoorPassing

    # The fused door is 4 cm off to the right and turned 2°: the depth camera sees the truth.
    tracker = TargetTracker(BehaviourConfig())
    det = door_detection(3.0, 1.2, lateral_m=-0.04)
    tracker.update([det], Pose2(0, 0, 0), 0.0)
    (t,) = tracker.targets.values()
    t.anchor = Pose2(t.anchor.x, t.anchor.y, math.radians(-2.0))
    beh = DoorPassing(t, ControllerConfig())
    # Truth: the door at x = 3.0, centred on y = 0, its wall's face at x = 2.94.
    ys = np.round(np.arange(-1.8, 1.81, 0.02), 4)
    wall = ys[np.abs(ys) >= 0.6]  # the jambs' inner faces at ±0.60 m
    pts = np.stack([np.full_like(wall, 2.93), wall, np.full_like(wall, 0.35)], 1)
    for _ in range(40):
        beh.observe(pts, Pose2(0.0, 0.0, 0.0), t)
    line = beh.centre_line(t)
    assert line.y == pytest.approx(0.0, abs=0.01)
    assert line.yaw == pytest.approx(0.0, abs=math.radians(0.3))
    assert beh.measured_opening_m == pytest.approx(1.2, abs=0.05)


def test_closed_door_is_refused(feeder: Feeder) -> None:
    door = door_detection(3.0, 1.2)
    assert door.door is not None
    door = door.model_copy(
        update={"door": door.door.model_copy(update={"closed": True, "passable": False})}
    )
    out = _drive(feeder, 40, v=0.5, detections=[door])
    assert out.status.mode == ControlMode.SHARED
    assert out.status.refused is not None and "closed" in out.status.refused
