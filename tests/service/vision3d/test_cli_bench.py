"""The `perception locate` command on files, its bad-input exits, and `bench 3d --quick`."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from wheelchair_perception.service.cli3d import locate_main

from tests.service.vision3d.scenes import box_scene

K_JSON = {"fx": 525.0, "fy": 525.0, "cx": 319.5, "cy": 239.5, "width": 640, "height": 480,
          "depth_scale": 1000.0}  # fmt: skip


@pytest.fixture
def files(tmp_path: Path, render) -> dict[str, Path]:
    r = render(box_scene(2.0, 30.0), noise=True)
    depth = np.nan_to_num(r.depth_m * 1000.0).astype(np.uint16)
    color = np.full((480, 640, 3), 90, np.uint8)
    paths = {
        "color": tmp_path / "c.png",
        "depth": tmp_path / "d.png",
        "K": tmp_path / "K.json",
        "M": tmp_path / "M.json",
    }
    cv2.imwrite(str(paths["color"]), color)
    cv2.imwrite(str(paths["depth"]), depth)
    paths["K"].write_text(json.dumps(K_JSON))
    paths["M"].write_text(json.dumps({"height_m": 1.0, "tilt_deg": 10.0}))
    q = r.quad.round(1).ravel()
    paths["corners"] = Path("box:" + ",".join(str(v) for v in q))
    return paths


def _args(f: dict[str, Path], *extra: str) -> list[str]:
    return ["--color", str(f["color"]), "--depth", str(f["depth"]), "--intrinsics",
            str(f["K"]), *extra]  # fmt: skip


def test_locate_cli_json(files, tmp_path: Path, capsys) -> None:
    ply, png = tmp_path / "o.ply", tmp_path / "o.png"
    rc = locate_main(
        _args(
            files,
            "--mount",
            str(files["M"]),
            "--corners",
            str(files["corners"]),
            "--json",
            "--cloud",
            str(ply),
            "--annotate",
            str(png),
            "--corners",
            "far:600,10,630,10,630,40,600,40",
        )
    )
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    box, far = out["detections"]
    assert box["label"] == "box" and box["reason"] is None
    np.testing.assert_allclose(box["size_m"], [0.8, 0.5, 0.6], atol=0.03)
    assert abs(box["yaw_deg"] - 30.0) < 3
    assert len(box["corners_m"]) == 8 and len(box["center_m"]) == 3
    assert box["n_points"] > 100 and box["distance_m"] > 1.0
    assert far["size_m"] is None and far["reason"]
    assert ply.read_text().startswith("ply") and "element edge 12" in ply.read_text()
    assert cv2.imread(str(png)) is not None


def test_locate_cli_table(files, capsys) -> None:
    assert locate_main(_args(files, "--corners", str(files["corners"]))) == 0
    text = capsys.readouterr().out
    assert "box" in text and "label" in text


@pytest.mark.parametrize(
    "break_it",
    [
        "missing_color",
        "missing_depth",
        "bad_k_keys",
        "k_not_json",
        "depth_8bit",
        "bad_corners",
        "no_2d",
    ],
)
def test_locate_cli_bad_input_exits_2(files, tmp_path: Path, capsys, break_it: str) -> None:
    args = _args(files, "--corners", str(files["corners"]))
    if break_it == "missing_color":
        args[1] = str(tmp_path / "nope.png")
    elif break_it == "missing_depth":
        args[3] = str(tmp_path / "nope.png")
    elif break_it == "bad_k_keys":
        files["K"].write_text(json.dumps({"f": 525.0, "cx": 1, "cy": 1}))
    elif break_it == "k_not_json":
        files["K"].write_text("{not json")
    elif break_it == "depth_8bit":
        cv2.imwrite(str(files["depth"]), np.zeros((480, 640), np.uint8))
    elif break_it == "bad_corners":
        args[-1] = "box:1,2,3"
    elif break_it == "no_2d":  # no model, no corners and the geometric detectors off
        args = [*args[:-2], "--no-structures"]
    assert locate_main(args) == 2
    err = capsys.readouterr().err
    assert "perception locate:" in err
    if break_it in ("missing_color", "missing_depth", "depth_8bit"):
        assert "nope.png" in err or "d.png" in err
    if break_it in ("bad_k_keys", "k_not_json"):
        assert "K.json" in err


def test_bench_quick(tmp_path: Path) -> None:
    pytest.importorskip(
        "wheelchair_perception.drivers.synthetic.render",
        reason="drivers.synthetic is not importable",
    )
    from wheelchair_perception.bench.vision3d import main

    out = tmp_path / "bench"
    md = tmp_path / "RESULTS.md"
    md.write_text("# Results\n\n<!-- BEGIN 2D -->\nkeep me\n<!-- END 2D -->\n")
    assert main(["--out", str(out), "--quick", "--results-md", str(md)]) == 0
    data = json.loads((out / "bench_3d.json").read_text())
    assert data["meta"]["quick"] is True and data["rows"]
    assert any(k.startswith("image|noise") for k in data["summary"]["groups"])
    assert (out / "results_3d_error_vs_distance.png").exists()
    text = md.read_text()
    assert "keep me" in text and "<!-- BEGIN 3D -->" in text and "| method |" in text
    # The clutter sweep: the room along its paths, GT and perturbed quads (no model: --quick
    # does not train one).
    rows = data["room_rows"]
    assert rows and {r["quad"] for r in rows} == {"gt", "pert10"}
    assert any(r.get("errors") for r in rows)
    assert "In clutter: the synthetic room" in text
    assert (out / "results_3d_room.png").exists()


def test_room_poses_and_summary() -> None:
    pytest.importorskip(
        "wheelchair_perception.drivers.synthetic.render",
        reason="drivers.synthetic is not importable",
    )
    from wheelchair_perception.bench import room3d as bench_room
    from wheelchair_perception.drivers.synthetic import build_scene

    scene = build_scene("room")
    poses = bench_room.random_poses(scene, 10, seed=1)
    assert len(poses) == 10
    for x, y, _ in poses:
        assert bench_room.ROOM_X_M[0] <= x <= bench_room.ROOM_X_M[1]
        assert bench_room.ROOM_Y_M[0] <= y <= bench_room.ROOM_Y_M[1]
    err = {m: 0.01 for m in bench_room.METRICS}
    rows = [
        {"sweep": "room", "method": "image", "quad": q, "label": "desk", "gt_distance_m": d,
         "full_view": True, "detected_2d": True, "errors": err, "cpu_ms": 5.0, "ms": 6.0,
         "reason": None}
        for q in ("gt", "pert10") for d in (2.0, 3.5)
    ]  # fmt: skip
    rows.append(dict(rows[0], quad="model", detected_2d=False, reason="not_detected_2d"))
    s = bench_room.summarize_room(rows)
    assert s["groups"]["image|gt|le3m|full"]["size_l"]["median"] == pytest.approx(0.01)
    assert s["detection_2d"]["desk"]["detected"] == 0.0
    md = bench_room.room_markdown(s, {"room_frames": 3, "room_random": 1})
    assert "| image | ground truth | le3m | full |" in md


def test_locate_errors_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    missing = tmp_path / "nothing.png"
    rc = locate_main(
        [
            "--color",
            str(missing),
            "--depth",
            str(missing),
            "--intrinsics",
            str(tmp_path / "k.json"),
            "--corners",
            "x:0,0,10,0,10,10,0,10",
        ]
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(err) == 1 and err[0].startswith("perception locate: error:"), err
