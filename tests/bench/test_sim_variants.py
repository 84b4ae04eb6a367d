"""Scenario variants of the closed-loop simulation: open, ajar and closed doors, desks with and
without a pedestal, beds under a plain cover; refusing a door the chair must not take."""

from __future__ import annotations

import math

import pytest
from wheelchair_perception.bench.sim import main
from wheelchair_perception.bench.sim_detections import GroundTruthDetections
from wheelchair_perception.bench.sim_report import summarize
from wheelchair_perception.bench.sim_service import render_scene
from wheelchair_perception.bench.sim_trial import (
    SimConfig,
    door_passable,
    run_trial,
    trial_specs,
)
from wheelchair_perception.bench.sim_variants import parse_variants
from wheelchair_perception.bench.sim_world import (
    SimCamera,
    footprint_clearances,
    world_for,
)
from wheelchair_perception.clients.controller.config import ChairConfig, ControllerConfig
from wheelchair_perception.clients.controller.geometry import Pose2

CFG = ControllerConfig()
CHAIR = ChairConfig()


def _door(variant: str, **kw: float):
    return world_for(
        "door", CHAIR, distance_m=5.5, opening_width_m=kw.pop("opening", 1.3), variant=variant, **kw
    )


def test_door_states_in_the_world_and_in_the_rendered_scene() -> None:
    open_, closed = _door("open"), _door("closed")
    ajar = _door("ajar_wide", leaf_open_deg=84.0)
    assert open_.objects[0].affordance["state"] == "open"
    assert closed.objects[0].affordance["state"] == "closed"
    a = ajar.objects[0].affordance
    assert a["state"] == "ajar"
    # The builder's passage: opening - gap - leaf width·cos θ - thickness·sin θ.
    th = math.radians(84.0)
    want = 1.3 - 0.004 - (1.3 - 0.008) * math.cos(th) - 0.04 * math.sin(th)
    assert a["clear_width_m"] == pytest.approx(want, abs=1e-6)
    # The open door's scene has no leaf; the closed one's leaf is an obstacle in the world.
    n_open = render_scene(open_).objects[0].mesh.n_triangles
    assert render_scene(closed).objects[0].mesh.n_triangles == n_open + 12
    assert closed.low.shape[0] > open_.low.shape[0]
    door = closed.objects[0]
    through = Pose2(door.anchor.x - CHAIR.centre_offset_m, door.anchor.y, door.anchor.yaw)
    assert footprint_clearances(closed, CHAIR, through)[0] == 0.0  # the leaf is in the way
    assert footprint_clearances(open_, CHAIR, through)[0] > 0.1


def test_ajar_anchor_is_the_centre_of_the_passage_beside_the_leaf() -> None:
    ajar = _door("ajar_wide", leaf_open_deg=86.0)
    door = ajar.objects[0]
    clear = door.affordance["clear_width_m"]
    off = (1.3 - clear) / 2
    # The door faces the room (yaw -90°): its +x axis is world -y, the hinge at world +y.
    assert door.anchor.y == pytest.approx(-off, abs=1e-9)
    centred = Pose2(door.anchor.x - CHAIR.centre_offset_m, door.anchor.y, door.anchor.yaw)
    clearance, _ = footprint_clearances(ajar, CHAIR, centred)
    assert clearance == pytest.approx((clear - CHAIR.width_m) / 2, abs=0.005)
    assert door_passable(door, CHAIR)
    assert not door_passable(_door("ajar", leaf_open_deg=40.0).objects[0], CHAIR)
    assert not door_passable(_door("closed").objects[0], CHAIR)


def test_ground_truth_door_detection_reports_state_reason_and_clear_width() -> None:
    cam = SimCamera()
    for variant, state, passable, reason in (
        ("open", "open", True, None),
        ("closed", "closed", False, "closed"),
        ("ajar", "ajar", False, "too_narrow"),
    ):
        w = _door(variant, leaf_open_deg=45.0) if variant == "ajar" else _door(variant)
        src = GroundTruthDetections(CHAIR, cam)
        src.reset(w, 0)
        src.noise = type(src.noise)(miss_probability=0.0)
        door = w.objects[0]
        pose = Pose2(door.anchor.x - 3.0, door.anchor.y, 0.0)
        (det,) = src.detect(pose, 0, 0).detections
        assert det.door is not None
        assert (det.door.state, det.door.passable, det.door.reason) == (state, passable, reason)
        assert det.door.closed == (state == "closed")
        want = 1.3 if state != "ajar" else door.affordance["clear_width_m"]
        assert det.door.opening_width_m == pytest.approx(want, abs=0.05)
        assert det.door.approach is not None
        assert det.door.approach.y_m == pytest.approx(0.0, abs=0.1)  # the passage ahead


def test_desk_and_bed_variants() -> None:
    plain = world_for("desk", CHAIR, distance_m=4.5, variant="plain").objects[0]
    ped = world_for("desk", CHAIR, distance_m=4.5, variant="pedestal").objects[0]
    assert not plain.affordance["pedestal"] and ped.affordance["pedestal"]
    assert ped.affordance["knee_width_m"] >= CHAIR.required_width_m  # it can dock
    assert ped.size_lwh[0] == pytest.approx(1.6)
    bed = world_for("bed", CHAIR, distance_m=3.0, against="left", variant="plain").objects[0]
    printed = world_for("bed", CHAIR, distance_m=3.0, against="left", variant="printed")
    assert bed.affordance.get("cover") in ("plain", None)
    assert bed.affordance["free_side"] == printed.objects[0].affordance["free_side"]


def test_variants_are_dealt_in_turn_with_the_same_starts() -> None:
    mixed = trial_specs("door", 6, 0, CFG, variants=("open", "ajar", "closed"))
    plain = trial_specs("door", 6, 0, CFG)
    assert [s.params["variant"] for s in mixed] == ["open", "ajar", "closed"] * 2
    # The same draws: the same user, the same start where the target is where it was (an
    # ajar door's passage, the start's reference, lies beside the opening's centre).
    assert [s.user for s in mixed] == [s.user for s in plain]
    assert [s.start for s in mixed[::3]] == [s.start for s in plain[::3]]
    assert all(25.0 <= s.params["leaf_open_deg"] <= 60.0 for s in mixed[1::3])
    assert "variant" not in plain[0].params


def test_parse_variants_names_the_known_ones() -> None:
    assert parse_variants("door", "open, closed") == ("open", "closed")
    assert parse_variants("bed", None) == ("printed",)
    with pytest.raises(ValueError, match="door variants are open, ajar, ajar_wide, closed"):
        parse_variants("door", "open,shut")


def test_cli_refuses_an_unknown_variant(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["desk", "--variants", "standing", "--no-progress"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "desk variants are plain, pedestal" in err and "Traceback" not in err


def test_closed_door_is_refused_and_the_chair_stays_out_of_the_frame() -> None:
    spec = trial_specs("door", 3, 0, CFG, variants=("open", "ajar", "closed"))[2]
    r = run_trial(spec, CFG, SimConfig(give_up_s=4.0))
    assert r.outcome == "refused", (r.outcome, r.refused, r.events)
    assert r.success
    assert r.refused and r.refused[0] == "door closed: open it first"
    assert r.min_clearance_m > 0.0
    assert not r.behaviour_engaged
    s = summarize([r])
    assert s["by_variant"]["closed"] == {"n": 1, "success": 1, "outcomes": {"refused": 1}}


def test_ajar_door_wide_enough_is_passed_beside_its_leaf() -> None:
    spec = trial_specs("door", 2, 0, CFG, variants=("ajar_wide",))[1]
    spec.params.update(opening_width_m=1.3, leaf_open_deg=85.0)
    r = run_trial(spec, CFG)
    assert r.outcome == "passed", (r.outcome, r.refused, r.events)
    assert r.behaviour_engaged and r.min_clearance_m > 0.02
    assert r.lateral_offset_m is not None and abs(r.lateral_offset_m) < 0.05


def test_bed_success_is_also_counted_over_the_starts_that_saw_it() -> None:
    from wheelchair_perception.bench.sim_trial import TrialResult

    def res(success: bool, seen: bool) -> TrialResult:
        z = (0.0, 0.0, 0.0)
        return TrialResult(
            "bed", 0, True, "parked" if success else "stopped", success, {}, z, 1.0, 0.1,
            None, None, None, 0.0, 0.0, 0.0, 0.0, success, [], [], z, z, 1.0,
            target_in_view=seen,
        )  # fmt: skip

    s = summarize([res(True, True), res(False, True), res(False, False)])
    assert s["in_view"] == {"n": 2, "success": 1}
    assert s["success_rate"] == pytest.approx(1 / 3)


def test_service_block_reports_variants_sources_and_door_states() -> None:
    from dataclasses import asdict

    from wheelchair_perception.bench.sim_report import service_markdown
    from wheelchair_perception.bench.sim_trial import TrialResult

    z = (0.0, 0.0, 0.0)

    def res(i: int, variant: str, outcome: str, success: bool) -> TrialResult:
        stats = {
            "frames": 10, "sets": 10, "timeouts": 0, "with_target": 4, "target_usable": 2,
            "sources": {"geometry": 3, "both": 1}, "door_states": {"open": 3, "closed": 1},
            "render_ms_p50": 50.0, "round_trip_ms_p50": 80.0, "round_trip_ms_p95": 90.0,
        }  # fmt: skip
        return TrialResult(
            "door", i, True, outcome, success, {"opening_width_m": 1.2, "variant": variant},
            z, 1.0, 0.1, 0.1, None, None, None, None, None, None, True, [],
            ["door closed: open it first"] if outcome == "refused" else [], z, z, 1.0,
            detection_stats=stats, target_in_view=True,
        )  # fmt: skip

    results = [res(0, "open", "passed", True), res(1, "closed", "refused", True)]
    report = {
        "command": "perception sim door --detections service --variants open,closed",
        "task": "door",
        "model": "/m/synthetic-x",
        "pipeline_mode": "tracked",
        "summary": {"recognition": summarize(results)},
        "gt_same_starts": summarize(results),
        "results": {"recognition": [asdict(r) for r in results]},
    }
    text = service_markdown([report], [])
    assert "mode tracked" in text
    assert "| door | service | 2/2 passed or refused | open 1/1, closed 1/1 |" in text
    assert "by source: both 2, geometry 6" in text
    assert "door states reported: closed 2, open 6" in text
    assert "trials with a refusal: door closed (1)" in text
