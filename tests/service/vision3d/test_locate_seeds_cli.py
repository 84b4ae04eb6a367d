"""`perception locate --seeds FILE|auto` on the real frames (tests/data/real, BSD-3, PCL)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from wheelchair_perception.service.cli3d import auto_seeds, locate_main
from wheelchair_perception.service.vision2d.features import extract_features

from .test_real_frames import BLEACH, CARTON, REAL, _frame, _grown, _seeds

#: One quadrilateral over the carton and the bleach bottle (test_real_frames).
BOTH = "x:220,50,515,50,515,270,220,270"


def _args(name: str, *extra: str) -> list[str]:
    folder = REAL / name
    return ["--color", str(folder / "color.png"), "--depth", str(folder / "depth.png"),
            "--intrinsics", str(folder / "intrinsics.json"), "--no-structures", "--json",
            *extra]  # fmt: skip


def _corners(label: str, box: tuple[float, float, float, float], grow: float) -> str:
    return f"{label}:" + ",".join(f"{v:.1f}" for p in _grown(box, grow) for v in p)


def _locate(capsys: pytest.CaptureFixture[str], *argv: str) -> list[dict]:
    assert locate_main(_args(CARTON[0], *argv)) == 0
    return json.loads(capsys.readouterr().out)["detections"]


def test_seeds_from_a_file_choose_the_object_in_the_quad(tmp_path: Path, capsys) -> None:
    # One quad over two objects: the seeds say which one is meant, a list or by label.
    color, _, _ = _frame(CARTON[0])
    carton, bleach = _seeds(color, CARTON[1]).tolist(), _seeds(color, BLEACH[1]).tolist()
    as_list, by_label = tmp_path / "l.json", tmp_path / "d.json"
    as_list.write_text(json.dumps([bleach, carton]))
    by_label.write_text(json.dumps({"b": bleach, "c": carton}))
    for f in (as_list, by_label):
        b, c = _locate(capsys, "--corners", "b" + BOTH[1:], "--corners", "c" + BOTH[1:],
                       "--seeds", str(f))  # fmt: skip
        assert b["reason"] is None and c["reason"] is None
        # The carton is 25 cm to its gable top, the bottle about 26 cm and 17 cm to its right.
        assert abs(c["size_m"][2] - 0.25) <= 0.02 and max(c["size_m"][:2]) <= 0.12, c["size_m"]
        assert b["center_m"][0] - c["center_m"][0] > 0.12, (b["center_m"], c["center_m"])


def test_seeds_by_label_leave_an_absent_label_to_its_quad(tmp_path: Path, capsys) -> None:
    f = tmp_path / "s.json"
    f.write_text(json.dumps({"floor": [[250 + i, 300 + j] for i in (0, 8, 16) for j in (0, 10)]}))
    quad = _corners("carton", CARTON[1], 0.3)
    carton, floor = _locate(
        capsys, "--corners", quad, "--corners", "floor" + quad[6:], "--seeds", str(f)
    )
    # No seeds: the quad decides alone, and measures the carton; seeds on the carpet: a reason.
    assert carton["reason"] is None and abs(carton["size_m"][2] - 0.25) <= 0.02
    assert floor["size_m"] is None and floor["reason"].startswith("too_few_seeds")


def test_auto_seeds_are_the_feature_keypoints_inside_the_quad() -> None:
    color, _, _ = _frame(CARTON[0])
    quad = np.asarray(_grown(CARTON[1], 0.0))
    dets = [{"label": "carton", "corners_px": quad}]
    auto_seeds(color, dets)
    xy = extract_features(color).xy
    (u0, v0), (u1, v1) = quad.min(axis=0), quad.max(axis=0)
    inside = (xy[:, 0] >= u0) & (xy[:, 0] <= u1) & (xy[:, 1] >= v0) & (xy[:, 1] <= v1)
    np.testing.assert_allclose(dets[0]["seeds_px"], xy[inside], atol=1e-4)
    assert len(dets[0]["seeds_px"]) >= 10


@pytest.mark.parametrize(("obj", "height"), [(CARTON, 0.25), (BLEACH, 0.26)])
def test_auto_seeds_on_a_tight_quad_measure_the_object(obj, height: float, capsys) -> None:
    [d] = _locate(capsys, "--corners", _corners("o", obj[1], 0.0), "--seeds", "auto")
    assert d["reason"] is None and abs(d["size_m"][2] - height) <= 0.02, d["size_m"]
    assert max(d["size_m"][:2]) <= 0.13, d["size_m"]


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (None, "no such file"),
        ("{not json", "not readable JSON"),
        ("[[[1, 2]], [[3, 4]]]", "2 seed lists for 1 --corners entries"),
        ("[[[1, 2, 3]]]", "entry 0: expected a list of [u, v] pixel pairs"),
        ('[[["a", 2]]]', "entry 0: expected a list of [u, v] pixel pairs"),
        ('{"other": [[1, 2]]}', "labels ['other'] name no --corners entry"),
        ('"auto"', "expected a JSON list or object"),
    ],
)
def test_a_bad_seeds_file_is_one_line_and_exit_2(
    tmp_path: Path, capsys, content: str | None, message: str
) -> None:
    f = tmp_path / "s.json"
    if content is not None:
        f.write_text(content)
    rc = locate_main(
        _args(CARTON[0], "--corners", _corners("c", CARTON[1], 0.3), "--seeds", str(f))
    )
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err, err
    assert err.startswith(f"perception locate: error: --seeds {f}: ") and message in err, err


def test_seeds_without_corners_is_an_error(capsys) -> None:
    assert locate_main(_args(CARTON[0], "--seeds", "auto")) == 2
    err = capsys.readouterr().err.strip()
    assert err == "perception locate: error: --seeds: give the quadrilaterals with --corners"


def test_auto_seeds_on_a_blank_image_are_none() -> None:
    dets = [{"label": "x", "corners_px": np.array([[0, 0], [50, 0], [50, 50], [0, 50]])}]
    auto_seeds(np.zeros((120, 160, 3), np.uint8), dets)
    assert dets[0]["seeds_px"] == []
