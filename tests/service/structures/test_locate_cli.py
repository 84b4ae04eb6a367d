"""`perception locate` without a 2D model: the geometric detectors alone on one frame."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import pytest
from wheelchair_perception.service.cli3d import locate_main

from .conftest import render


@pytest.fixture
def door_files(tmp_path: Path) -> list[str]:
    _, res = render("door", opening_width_m=1.1, open_angle_deg=90.0, distance_m=2.5)
    paths = {k: tmp_path / n for k, n in (("c", "c.png"), ("d", "d.png"), ("K", "K.json"))}
    cv2.imwrite(str(paths["c"]), res.color)
    cv2.imwrite(str(paths["d"]), res.depth)
    paths["K"].write_text(res.intrinsics.model_dump_json())
    (tmp_path / "M.json").write_text(res.mount.model_dump_json())
    return ["--color", str(paths["c"]), "--depth", str(paths["d"]), "--intrinsics",
            str(paths["K"]), "--mount", str(tmp_path / "M.json")]  # fmt: skip


def test_locate_without_a_model_prints_the_structures_as_detections(door_files, capsys) -> None:
    assert locate_main([*door_files, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    doors = [d for d in out["detections"] if d["label"] == "door"]
    assert len(doors) == 1
    d = doors[0]
    assert d["source"] == "geometry" and d["door"]["state"] == "open"
    assert d["door"]["passable"] is True and d["base_position_m"] is not None
    assert 0.95 < d["door"]["opening_width_m"] < 1.1


def test_locate_table_says_the_source_and_the_door_state(door_files, capsys) -> None:
    assert locate_main(door_files) == 0
    text = capsys.readouterr().out
    assert "[geometry] door open, clear" in text and "passable=True" in text
