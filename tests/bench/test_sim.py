"""Closed-loop simulation: door passing, desk docking, the CLI's outputs, the RESULTS section."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from wheelchair_perception.bench.sim import main
from wheelchair_perception.bench.sim_detections import GroundTruthDetections
from wheelchair_perception.bench.sim_report import (
    RESULTS_BEGIN,
    RESULTS_END,
    summarize,
    write_results_section,
)
from wheelchair_perception.bench.sim_trial import SimConfig, run_trial, trial_specs
from wheelchair_perception.bench.sim_world import (
    SimCamera,
    depth_scan,
    footprint_clearances,
    slice_mesh,
    world_for,
)
from wheelchair_perception.clients.controller.config import ChairConfig, ControllerConfig
from wheelchair_perception.clients.controller.geometry import Pose2

CFG = ControllerConfig()


def test_slicing_a_box_gives_its_outline() -> None:
    from wheelchair_perception.drivers.synthetic.materials import MaterialLibrary
    from wheelchair_perception.drivers.synthetic.mesh import cuboid

    box = cuboid(MaterialLibrary(), (1.0, 0.5, 0.8), (2.0, 0.0, 0.4))
    segs = slice_mesh(box.vertices, box.triangles, 0.05, 0.65)
    pts = segs.reshape(-1, 2)
    assert pts[:, 0].min() == pytest.approx(1.5) and pts[:, 0].max() == pytest.approx(2.5)
    assert pts[:, 1].min() == pytest.approx(-0.25) and pts[:, 1].max() == pytest.approx(0.25)
    assert slice_mesh(box.vertices, box.triangles, 0.9, 1.2).shape[0] == 0  # above the box


def test_door_world_frame_and_clearance() -> None:
    w = world_for("door", ChairConfig(), opening_width_m=1.2, distance_m=5.5)
    door = w.target("door")
    assert w.frame.shape == (2, 4, 2)
    # Centred and square in the doorway: (1.2 - 0.9) / 2 on each side.
    centre = Pose2(door.anchor.x - ChairConfig().centre_offset_m, door.anchor.y, door.anchor.yaw)
    clear, frame = footprint_clearances(w, ChairConfig(), centre)
    assert frame == pytest.approx(0.15, abs=1e-6)
    assert clear == pytest.approx(0.15, abs=1e-6)
    shifted = Pose2(centre.x, centre.y + 0.2, centre.yaw)
    assert footprint_clearances(w, ChairConfig(), shifted)[0] == 0.0  # in the jamb


def test_camera_field_of_view_and_range() -> None:
    w = world_for("door", ChairConfig(), opening_width_m=1.2, distance_m=5.5)
    src = GroundTruthDetections(ChairConfig(), SimCamera())
    src.reset(w, 0)
    door = w.target("door")
    facing = Pose2(door.anchor.x - 3.0, 0.0, 0.0)
    away = Pose2(door.anchor.x - 3.0, 0.0, math.radians(60))
    too_close = Pose2(door.anchor.x - 0.7, 0.0, 0.0)
    assert src.visible(door, facing)
    assert not src.visible(door, away)
    assert not src.visible(door, too_close)
    d = src.detect(facing, 0, 0)
    if d.detections:  # a 5 % miss is allowed
        det = d.detections[0]
        assert det.label == "door" and det.door is not None
        assert det.base_position_m is not None
        assert det.base_position_m[0] == pytest.approx(3.0, abs=0.2)
    scan = depth_scan(w, SimCamera(), facing, np.random.default_rng(0))
    assert scan.shape[0] > 50
    r = np.hypot(scan[:, 0] - 0.45, scan[:, 1])
    assert r.min() >= 0.45 and r.max() <= 4.6


def test_door_passing_from_a_few_starts() -> None:
    specs = trial_specs("door", 3, seed=5, cfg=CFG, opening_range=(1.2, 1.3))
    results = [run_trial(s, CFG) for s in specs]
    for r in results:
        assert r.outcome == "passed", (r.outcome, r.events)
        assert r.success
        assert r.behaviour_engaged
        assert r.min_frame_clearance_m is not None and r.min_frame_clearance_m >= 0.05
        assert r.lateral_offset_m is not None and abs(r.lateral_offset_m) < 0.05
    s = summarize(results)
    assert s["success_rate"] == 1.0
    assert s["cpu_ms_p50"] > 0.0  # measured (timings are reported, not asserted)


def test_desk_docking_within_the_targets() -> None:
    specs = trial_specs("desk", 2, seed=3, cfg=CFG)
    for s in specs:
        r = run_trial(s, CFG)
        assert r.outcome == "docked", (r.outcome, r.events)
        assert r.final_position_error_m is not None and r.final_position_error_m <= 0.05
        assert r.final_heading_error_deg is not None and abs(r.final_heading_error_deg) <= 5.0
        assert r.min_clearance_m > 0.0


def test_desk_without_recognition_cannot_dock() -> None:
    cfg = CFG.model_copy(update={"recognition": False, "obstacles_from_boxes": False})
    spec = trial_specs("desk", 1, seed=3, cfg=cfg)[0]
    r = run_trial(spec, cfg, SimConfig(timeout_s=30.0))
    assert not r.behaviour_engaged
    assert r.min_clearance_m > 0.0  # it stops short of the desk instead of hitting it
    assert r.final_position_error_m is not None and r.final_position_error_m > 0.2


def test_cli_writes_json_png_and_the_results_section(tmp_path) -> None:
    docs = tmp_path / "docs"
    docs.mkdir()
    (docs / "RESULTS.md").write_text("# Results\n\nother section\n")
    out = tmp_path / "out"
    rc = main(
        [
            "door",
            "--trials",
            "2",
            "--out",
            str(out),
            "--seed",
            "4",
            "--no-progress",
            "--docs",
            str(docs),
        ]
    )
    assert rc == 0
    rep = json.loads((out / "sim_door.json").read_text())
    assert rep["summary"]["recognition"]["trials"] == 2
    assert len(rep["results"]["recognition"]) == 2
    for name in ("sim_door.png", "sim_door_stats.png"):
        assert (out / name).stat().st_size > 10_000
        assert (docs / name).exists()
    text = (docs / "RESULTS.md").read_text()
    assert text.startswith("# Results\n\nother section\n")
    assert RESULTS_BEGIN in text and RESULTS_END in text
    assert "Door passing" in text and "sim_door.png" in text


def test_results_section_replaces_only_its_own_part(tmp_path) -> None:
    p = tmp_path / "RESULTS.md"
    write_results_section(p, "first\n")
    assert p.read_text() == f"{RESULTS_BEGIN}\nfirst\n{RESULTS_END}\n"
    p.write_text(f"head\n{RESULTS_BEGIN}\nold\n{RESULTS_END}\ntail\n")
    write_results_section(p, "new\n")
    assert p.read_text() == f"head\n{RESULTS_BEGIN}\nnew\n{RESULTS_END}\ntail\n"


def test_service_detections_need_recognition(capsys) -> None:
    """Shared control alone uses no detections: service mode refuses it before starting."""
    with pytest.raises(SystemExit) as exc:
        main(["door", "--detections", "service", "--no-recognition", "--no-progress"])
    assert exc.value.code == 2
    assert "needs recognition" in capsys.readouterr().err


@pytest.mark.slow
def test_door_and_desk_targets_over_many_starts() -> None:
    door = [run_trial(s, CFG) for s in trial_specs("door", 30, seed=11, cfg=CFG)]
    assert summarize(door)["success_rate"] >= 0.95
    desk = [run_trial(s, CFG) for s in trial_specs("desk", 20, seed=11, cfg=CFG)]
    assert summarize(desk)["within_5cm_5deg_rate"] >= 0.9
