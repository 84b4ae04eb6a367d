"""perception bench structures: the quick set end to end with an oracle, nothing, the real one."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip(
    "wheelchair_perception.drivers.synthetic.render", reason="drivers.synthetic is not importable"
)

from wheelchair_perception.bench import structures as sb
from wheelchair_perception.bench import structures_report as sr
from wheelchair_perception.schemas.detections import BedInfo, DeskInfo, Detection, DoorInfo

CHAIR = sb.CHAIR


def oracle(_prepared: Any, rec: dict[str, Any]) -> list[Detection]:
    """The truth as Detections: every figure of the scoring must come out perfect."""
    t = rec.get("truth")
    if rec["label"] is None or t is None:
        return []
    kw: dict[str, Any] = {}
    if "door" in t:
        d = t["door"]
        closed = d["state"] == "closed"
        kw["door"] = DoorInfo(
            opening_width_m=d["clear_width_m"],
            required_width_m=CHAIR.required_width_m,
            closed=closed,
            passable=d["passable"],
            state=d["state"],
            opening_height_m=d["opening_height_m"] if d["head_in_view"] else None,
            reason=None if d["passable"] else ("closed" if closed else "too_narrow"),
        )
    if "desk" in t:
        k = t["desk"]
        kw["desk"] = DeskInfo(
            knee_height_m=k["knee_height_m"],
            knee_width_m=k["knee_width_m"],
            required_height_m=CHAIR.knee_height_m,
            required_width_m=CHAIR.required_width_m,
            dockable=k["dockable"],
            top_height_m=k["top_height_m"],
            knee_depth_m=k["knee_depth_m"],
        )
    if "bed" in t:
        b = t["bed"]
        kw["bed"] = BedInfo(
            free_side=b["free_side"],
            free_space_m=b["free_space_m"],
            accostable=b["accostable"],
            top_height_m=b["top_height_m"],
        )
    det = Detection(
        label=rec["label"],
        score=1.0,
        corners_px=[tuple(p) for p in t["corners_px"]],
        source="geometry",
        center_m=tuple(t["center_cam"]),
        size_m=tuple(t["size_lwh"]),
        distance_m=t["distance_m"],
        base_position_m=tuple(t["center_base"]),
        **kw,
    )
    return [det]


def nothing(_prepared: Any, _rec: dict[str, Any]) -> list[Detection]:
    return []


def door_everywhere(_prepared: Any, rec: dict[str, Any]) -> list[Detection]:
    """A door 2 m straight ahead of every frame: false wherever there is no door there."""
    return [
        Detection(
            label="door",
            score=0.5,
            corners_px=[(0, 0), (1, 0), (1, 1), (0, 1)],
            source="geometry",
            base_position_m=(2.0, 0.0, 1.0),
        )
    ]


@pytest.fixture(scope="module")
def frames() -> list[sb.BenchFrame]:
    """The quick set rendered once (about 10-20 s), scored by each detector below."""
    return list(sb.bench_frames(sb.structure_sets(quick=True)))


def _run(tmp_path: Path, frames: list[sb.BenchFrame], detector: Any) -> tuple[dict, Path]:
    md = tmp_path / "RESULTS.md"
    md.write_text("# R\n\n<!-- BEGIN 3D CLUTTER -->\nclutter\n<!-- END 3D CLUTTER -->\n\ntail\n")
    out = tmp_path / "out"
    sb.run_bench(out, quick=True, detector=detector, frames=frames, results_md=md)
    return json.loads((out / "bench_structures.json").read_text()), md


def test_quick_set_covers_every_set_and_truth(frames: list[sb.BenchFrame]) -> None:
    recs = [f.truth for f in frames]
    assert {r["set"] for r in recs} == {"door", "desk", "bed", "negative", "tilt"}
    doors = [r for r in recs if r["label"] == "door" and r["truth"]]
    assert {r["truth"]["door"]["state"] for r in doors} == {"open", "ajar", "closed"}
    assert {r["kind"] for r in recs if r["set"] == "negative"} == {
        "flat_wall", "clutter", "room", "people", "real"
    }  # fmt: skip
    assert {r.get("cover") for r in recs if r["set"] == "bed"} == {"plain", "printed"}
    # Clear width: the swung leaf's passage when open / ajar, the frame's inner width closed.
    for r in doors:
        d = r["truth"]["door"]
        assert (d["clear_width_m"] == d["opening_width_m"]) == (d["state"] == "closed")
    # The door's head: in view at 2.5 m level (tilt 0), not at 20° down.
    tilt = {r["tilt_deg"]: r["truth"]["door"]["head_in_view"] for r in doors if r["set"] == "tilt"}
    assert tilt == {0.0: True, 20.0: False}


def test_oracle_gives_perfect_figures(tmp_path: Path, frames: list[sb.BenchFrame]) -> None:
    data, md = _run(tmp_path, frames, oracle)
    s = data["summary"]
    for set_name, groups in (("door", "by_state"), ("desk", "by_kind"), ("bed", "by_cover")):
        assert s[set_name]["all"]["measured"]["rate"] == 1.0
        assert s[set_name]["all"]["approaches"]["rate"] == 1.0
        for g in s[set_name][groups].values():
            assert g["measured"]["rate"] == 1.0
    assert s["door"]["state_accuracy"]["rate"] == 1.0
    assert s["door"]["width_err_cm"]["all"]["max"] == pytest.approx(0.0, abs=1e-6)
    assert s["door"]["passable"]["rate"] == 1.0
    assert s["door"]["height_reported_out_of_view"] == 0
    for k in ("top_err_cm", "knee_h_err_cm", "knee_w_err_cm", "knee_d_err_cm"):
        assert s["desk"][k]["n"] > 0 and s["desk"][k]["max"] == pytest.approx(0.0, abs=1e-6)
    assert s["bed"]["free_side"]["rate"] == 1.0 and s["bed"]["accostable"]["rate"] == 1.0
    assert s["bed"]["free_err_cm"]["n"] > 0 and s["bed"]["free_err_cm"]["max"] < 1e-6
    assert s["negative"]["false_per_frame"] == 0.0 and s["negative"]["extra_on_positives"] == 0
    assert all(v["rate"] == 0.0 for v in s["negative"]["without_label"].values())
    assert all(v["all"]["rate"] == 1.0 for lab in ("door", "desk")
               for v in s["tilt"][lab].values())  # fmt: skip
    h0 = s["tilt"]["height_err_cm"]["0"]  # level: the door's head is in view at 2.5 m
    assert h0["head_in_view"] == h0["reported"] == 1 and h0["error"]["max"] < 1e-6
    assert s["tilt"]["height_err_cm"]["20"]["reported"] == 0
    assert s["time"]["cpu_ms"]["n"] == sum(r.get("kind") != "real" for r in data["rows"])
    assert s["detector_errors"] == 0
    for png in ("rate", "errors", "time", "tilt"):
        assert (tmp_path / "out" / f"results_structures_{png}.png").exists()
    text = md.read_text()
    assert text.index("<!-- END 3D CLUTTER -->") < text.index(sr.BEGIN) < text.index("tail")
    assert "| door open | 100% (" in text and "### Camera tilt" in text


def test_summarize_again_from_the_json(tmp_path: Path, frames: list[sb.BenchFrame]) -> None:
    data, _ = _run(tmp_path, frames, oracle)
    md = tmp_path / "again.md"
    src = tmp_path / "out" / "bench_structures.json"
    assert (
        sb.main(["--summarize", str(src), "--out", str(tmp_path / "b"), "--results-md", str(md)])
        == 0
    )
    again = json.loads((tmp_path / "b" / "bench_structures.json").read_text())
    assert again["summary"] == data["summary"] and sr.BEGIN in md.read_text()


def test_summarize_a_missing_file_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    assert sb.main(["--summarize", str(tmp_path / "none.json"), "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("perception bench structures: error: --summarize")


def test_nothing_gives_zero_rates(tmp_path: Path, frames: list[sb.BenchFrame]) -> None:
    s = _run(tmp_path, frames, nothing)[0]["summary"]
    for set_name in ("door", "desk", "bed"):
        assert s[set_name]["all"]["measured"]["rate"] == 0.0
        assert s[set_name]["all"]["approaches"]["rate"] == 0.0
    assert s["door"]["width_err_cm"]["all"] == {"n": 0}
    assert s["negative"]["false_per_frame"] == 0.0


def test_false_detections_are_counted(tmp_path: Path, frames: list[sb.BenchFrame]) -> None:
    data = _run(tmp_path, frames, door_everywhere)[0]
    s = data["summary"]
    n = s["negative"]
    assert n["false_per_frame"] == 1.0 and n["frames_with_false"] == n["n_frames"]
    assert n["without_label"]["door"]["rate"] == 1.0
    synthetic_negatives = [
        r for r in data["rows"] if r["set"] == "negative" and r.get("kind") != "real"
    ]
    want = [{"label": "door", "xy": [2.0, 0.0], "size_m": None}]
    assert all(r["false"] == want for r in synthetic_negatives)
    assert n["without_label"]["desk"]["rate"] == 0.0
    # The quick doors stand 1.5, 2.5 or 3 m ahead: 2 m is outside each one's tolerance, so
    # none is found and the door reported on every positive frame is an extra detection.
    assert s["door"]["all"]["measured"]["rate"] == 0.0
    assert n["extra_by_set"]["desk"] == {"door": s["desk"]["n_frames"]}
    positives = sum(s[k]["n_frames"] for k in ("door", "desk", "bed"))
    assert n["extra_on_positives"] == positives


def test_centre_tolerance(frames: list[sb.BenchFrame]) -> None:
    fr = next(f for f in frames if f.truth["set"] == "door" and f.truth["truth"])
    det = oracle(fr.prepared, fr.truth)[0]
    t = fr.truth["truth"]
    tol = sb.tolerance_m(t["centre_ground_m"])
    assert tol == max(0.3, 0.15 * t["centre_ground_m"])
    for shift, found in ((tol - 0.01, True), (tol + 0.01, False)):
        xyz = np.add(t["center_base"], [0.0, shift, 0.0])
        moved = det.model_copy(update={"base_position_m": tuple(xyz)})
        row = sb.score_frame(fr, [moved])
        assert row["detected"] is found
        assert row["false_labels"] == ([] if found else ["door"])
    # A desk where a door is: not the door, and a false desk.
    desk = det.model_copy(update={"label": "desk"})
    row = sb.score_frame(fr, [desk])
    assert not row["detected"] and row["false_labels"] == ["desk"]


def test_the_real_detector_runs_the_quick_set(tmp_path: Path, frames: list[sb.BenchFrame]) -> None:
    data, _ = _run(tmp_path, frames, sb.real_detector())
    s = data["summary"]
    assert s["detector_errors"] == 0, [r["error"] for r in data["rows"] if r.get("error")]
    assert s["n_rows"] == len(frames)


def test_bad_sets_is_one_line_and_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert sb.main(["--out", str(tmp_path), "--sets", "door,windows"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("perception bench structures: error: --sets")


@pytest.mark.slow
def test_quick_command_line(tmp_path: Path) -> None:
    md = tmp_path / "RESULTS.md"
    assert sb.main(["--out", str(tmp_path / "o"), "--quick", "--results-md", str(md)]) == 0
    assert sr.BEGIN in md.read_text()
    assert (tmp_path / "o" / "bench_structures.json").exists()
