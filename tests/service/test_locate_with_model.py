"""`perception locate --model`: the 2D model and the 3D stage on one color/depth pair."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2

from tests.helpers import REPO


def test_locate_with_a_trained_model(room_model: Path, tmp_path: Path) -> None:
    from wheelchair_perception.drivers.synthetic import Renderer, build_scene, camera_path

    res = Renderer(build_scene("room"), seed=3).render(
        camera_path("room_tour", 300)[260], frame_index=260
    )
    frame = res.frame(0, 0)
    cv2.imwrite(str(tmp_path / "c.png"), res.color)
    cv2.imwrite(str(tmp_path / "d.png"), res.depth)
    (tmp_path / "K.json").write_text(json.dumps(frame.intrinsics.model_dump()))
    assert frame.mount is not None
    (tmp_path / "M.json").write_text(json.dumps(frame.mount.model_dump()))
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "wheelchair_perception.cli",
            "locate",
            "--model",
            str(room_model),
            "--color",
            str(tmp_path / "c.png"),
            "--depth",
            str(tmp_path / "d.png"),
            "--intrinsics",
            str(tmp_path / "K.json"),
            "--mount",
            str(tmp_path / "M.json"),
            "--json",
            "--cloud",
            str(tmp_path / "desk.ply"),
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    desk = [d for d in json.loads(out.stdout)["detections"] if d["label"] == "desk"]
    truth = res.object("desk")
    assert desk and truth is not None
    for got, want in zip(desk[0]["size_m"], truth.size_lwh, strict=True):
        assert abs(got - want) < 0.03, (desk[0]["size_m"], truth.size_lwh)
    assert abs(desk[0]["distance_m"] - truth.distance_m) < 0.01 + 0.01 * truth.distance_m
    assert desk[0]["desk"]["knee_height_m"] > 0.6
    assert (tmp_path / "desk.ply").stat().st_size > 1000
