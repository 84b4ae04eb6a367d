"""The 3D stage on real Kinect frames (tests/data/real, BSD-3 data from the Point Cloud Library).

There is no ground truth in these frames: the objects' sizes are those of the products (a
half-gallon milk carton is 9.5 × 9.5 cm and about 25 cm to its gable top), and the
quadrilaterals are drawn by hand around them, then grown 30 % on every side as a real training
photo's margin grows a detection's quadrilateral. The seeds are what a homography's inliers are
in production: keypoints of the 2D module's feature extractor on the object's textured face
(taken in the central part of the object's outline, where every keypoint is on it).
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from wheelchair_perception.schemas.frames import CameraIntrinsics
from wheelchair_perception.service.vision2d.features import extract_features
from wheelchair_perception.service.vision3d.extraction_config import ExtractionConfig
from wheelchair_perception.service.vision3d.locate import (
    FrameArrays,
    LocateConfig,
    locate_object_full,
    prepare_frame,
)

REAL = Path(__file__).resolve().parents[2] / "data" / "real"

#: Objects' outlines by hand: (frame, (u0, v0, u1, v1) pixels).
CARTON = ("objects_on_floor", (233, 60, 327, 232))
DETERGENT = ("objects_on_floor", (88, 135, 197, 300))
BLEACH = ("objects_on_floor", (400, 68, 500, 258))
LAPTOP = ("laptop_and_box", (130, 140, 378, 322))


def _frame(name: str) -> tuple[np.ndarray, np.ndarray, CameraIntrinsics]:
    folder = REAL / name
    color = cv2.imread(str(folder / "color.png"), cv2.IMREAD_COLOR)
    depth = cv2.imread(str(folder / "depth.png"), cv2.IMREAD_UNCHANGED)
    k = CameraIntrinsics(**json.loads((folder / "intrinsics.json").read_text()))
    return color, depth, k


def _grown(box: tuple[float, float, float, float], f: float) -> list[list[float]]:
    u0, v0, u1, v1 = box
    w, h = u1 - u0, v1 - v0
    u0, v0, u1, v1 = u0 - f * w, v0 - f * h, u1 + f * w, v1 + f * h
    return [[u0, v0], [u1, v0], [u1, v1], [u0, v1]]


def _seeds(color: np.ndarray, box: tuple[float, float, float, float]) -> np.ndarray:
    xy = extract_features(color).xy
    (u0, v0), _, (u1, v1), _ = _grown(box, -0.15)  # the central 70 %
    inside = (xy[:, 0] >= u0) & (xy[:, 0] <= u1) & (xy[:, 1] >= v0) & (xy[:, 1] <= v1)
    return xy[inside]


def _locate(
    obj: tuple[str, tuple[float, float, float, float]],
    label: str,
    method: str = "image",
    **det: object,
):
    color, depth, k = _frame(obj[0])
    cfg = LocateConfig(extraction=ExtractionConfig(method=method))
    prepared = prepare_frame(FrameArrays(depth, k), config=cfg)
    d2 = {"label": label, "score": 1.0, "corners_px": _grown(obj[1], 0.3)}
    d2["seeds_px"] = _seeds(color, obj[1]).tolist()
    d2.update(det)
    return locate_object_full(prepared, d2, config=cfg), prepared


def _height_above_floor(res, prepared) -> np.ndarray:
    ex = res.extracted
    return ex.floor_y_m - ex.points_level[:, 1]


@pytest.mark.parametrize("method", ["image", "open3d"])
def test_milk_carton_measures_within_2_cm_from_a_grown_quad(method: str) -> None:
    res, _ = _locate(CARTON, "carton", method)
    d = res.detection
    assert d.reason is None, d.reason
    length, width, height = d.size_m
    assert abs(length - 0.095) <= 0.02 and abs(width - 0.095) <= 0.02, d.size_m
    assert abs(height - 0.25) <= 0.02, d.size_m


@pytest.mark.parametrize("bottle", [DETERGENT, BLEACH], ids=["detergent", "bleach"])
def test_each_bottle_is_one_object_without_floor_or_carpet(bottle) -> None:
    res, prepared = _locate(bottle, "bottle")
    d = res.detection
    assert d.reason is None, d.reason
    h = _height_above_floor(res, prepared)
    # No carpet: every point stands above the floor (the floor band is 2 cm).
    assert np.percentile(h, 1) > 0.015, np.percentile(h, [0, 1, 5])
    # One object: bottles 20-30 cm tall, at most 15 cm across, one cluster of pixels.
    assert 0.18 <= d.size_m[2] <= 0.32 and max(d.size_m[:2]) <= 0.15, d.size_m
    u = res.extracted.pixels_uv
    (u0, v0), _, (u1, v1), _ = _grown(bottle[1], 0.05)
    inside = (u[:, 0] >= u0) & (u[:, 0] <= u1) & (u[:, 1] >= v0) & (u[:, 1] <= v1)
    assert inside.mean() > 0.98, "points outside the bottle's outline: a neighbour or carpet"


@pytest.mark.parametrize("method", ["image", "open3d"])
def test_laptop_beside_a_box_measures_the_laptop_alone_from_a_grown_quad(method: str) -> None:
    """The box touching the laptop's side has its top 9 cm up, beside the lid (23 cm): it is
    a neighbour's top, not a support, and neither it nor its sides join the laptop.

    The lid's width, edge to edge in the colour image (u 137-374 at v 200-230, 0.77-0.85 m
    deep), is 0.364 m: a 15-inch laptop (the issue guessed 13 inches, 0.32 m, and asked for
    0.28-0.37 m). The depth edge on the lid's left runs 4-5 px past the colour edge (the
    Kinect's foreground fattening), about 7 mm at this depth. The test asks for the width
    within 2 cm, as for the carton, and the issue's 0.18-0.27 m height.
    """
    res, _ = _locate(LAPTOP, "laptop", method)
    d = res.detection
    assert d.reason is None, d.reason
    assert d.size_m is not None
    length, _, height = d.size_m
    assert abs(length - 0.364) <= 0.02, d.size_m
    assert 0.18 <= height <= 0.27, d.size_m
    # Without the box: its left face starts at u 378, its top at v 180-300.
    u = res.extracted.pixels_uv[:, 0]
    assert u.max() <= 382, u.max()


def test_seeds_on_no_depth_give_a_reason_not_a_box() -> None:
    _, depth, k = _frame(CARTON[0])
    prepared = prepare_frame(FrameArrays(depth, k))
    holes = np.argwhere(depth == 0)[:: max(1, int((depth == 0).sum()) // 40)][:, ::-1]
    d2 = {"label": "carton", "score": 1.0, "corners_px": _grown(CARTON[1], 0.3)}
    d2["seeds_px"] = holes.astype(float).tolist()
    d = locate_object_full(prepared, d2).detection
    assert d.size_m is None and d.reason is not None
    assert d.reason.startswith(("too_few_seeds", "no_depth")), d.reason


def test_seeds_on_the_floor_give_a_reason_not_a_box() -> None:
    # Seeds on the carpet beside the carton: the floor is removed, no seed is left on an object.
    d = _locate(
        CARTON, "carton", seeds_px=[[250 + i, 300 + j] for i in range(0, 40, 8) for j in (0, 10)]
    )[0].detection
    assert d.size_m is None and d.reason is not None and d.reason.startswith("too_few_seeds")


def test_seeds_spread_over_unrelated_objects_disagree() -> None:
    color, depth, k = _frame(CARTON[0])
    both = np.vstack([_seeds(color, CARTON[1])[:20], _seeds(color, BLEACH[1])[:20]])
    quad = [[200, 40], [530, 40], [530, 280], [200, 280]]
    prepared = prepare_frame(FrameArrays(depth, k))
    d2 = {"label": "carton", "score": 1.0, "corners_px": quad, "seeds_px": both.tolist()}
    d = locate_object_full(prepared, d2).detection
    assert d.size_m is None and d.reason is not None and d.reason.startswith("seeds_disagree")


@pytest.mark.parametrize("method", ["image", "open3d"])
def test_the_seeds_choose_between_two_objects_in_one_quad(method: str) -> None:
    # One quadrilateral over the carton and the bleach bottle: the quad-based choice takes the
    # carton; seeds on the bottle make it the bottle, as located alone.
    color, depth, k = _frame(CARTON[0])
    cfg = LocateConfig(extraction=ExtractionConfig(method=method))
    prepared = prepare_frame(FrameArrays(depth, k), config=cfg)
    quad = [[220, 50], [515, 50], [515, 270], [220, 270]]
    alone = _locate(BLEACH, "bottle", method)[0].detection
    for obj, want in ((BLEACH, alone), (CARTON, _locate(CARTON, "carton", method)[0].detection)):
        d2 = {"label": "x", "score": 1.0, "corners_px": quad}
        d2["seeds_px"] = _seeds(color, obj[1]).tolist()
        d = locate_object_full(prepared, d2, config=cfg).detection
        assert d.center_m is not None and want.center_m is not None, d.reason
        np.testing.assert_allclose(d.center_m, want.center_m, atol=0.02)
        assert d.size_m is not None and want.size_m is not None
        assert abs(d.size_m[2] - want.size_m[2]) < 0.02


def test_malformed_seeds_are_a_reason() -> None:
    d = _locate(CARTON, "carton", seeds_px=[[1.0, 2.0, 3.0]])[0].detection
    assert d.size_m is None and d.reason is not None and d.reason.startswith("bad_seeds")


def test_an_object_closer_than_the_sensor_range_is_a_reason() -> None:
    # The detergent cap in the bottom-left corner is closer than the Kinect's range: no depth.
    color, depth, k = _frame(CARTON[0])
    prepared = prepare_frame(FrameArrays(depth, k))
    box = (40, 400, 190, 479)
    d2 = {"label": "bottle", "score": 1.0, "corners_px": _grown(box, 0.0)}
    d2["seeds_px"] = _seeds(color, box).tolist()
    d = locate_object_full(prepared, d2).detection
    assert d.size_m is None and d.reason is not None, d


@pytest.mark.parametrize("name", sorted(p.name for p in REAL.iterdir() if p.is_dir()))
def test_every_real_frame_locates_without_an_exception(name: str) -> None:
    """Any object reported stays above the floor and within the quadrilateral's frustum."""
    color, depth, k = _frame(name)
    prepared = prepare_frame(FrameArrays(depth, k))
    w, h = k.width, k.height
    quads = {
        "centre": [[w * 0.3, h * 0.3], [w * 0.7, h * 0.3], [w * 0.7, h * 0.7], [w * 0.3, h * 0.7]],
        "whole": [[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]],
    }
    xy = extract_features(color).xy
    for quad in quads.values():
        for seeds in (None, xy.tolist()):
            d2 = {"label": "object", "score": 1.0, "corners_px": quad, "seeds_px": seeds}
            res = locate_object_full(prepared, d2)
            d = res.detection
            assert d.reason is None or not d.reason.startswith("internal_error"), d.reason
            if d.size_m is None:
                continue
            ex = res.extracted
            if ex.floor_y_m is not None:
                above = ex.floor_y_m - ex.points_level[:, 1]
                assert np.percentile(above, 1) > 0.0
            q = np.asarray(quad)
            u = ex.pixels_uv[:, 0]
            grow = 0.1 * (q[:, 0].max() - q[:, 0].min()) + 5
            assert u.min() >= q[:, 0].min() - grow and u.max() <= q[:, 0].max() + grow


@pytest.mark.parametrize("obj", [CARTON, DETERGENT, BLEACH, LAPTOP], ids=lambda o: str(o[1]))
def test_a_box_is_carried_by_real_seeds_only_when_they_agree(obj) -> None:
    """Tracked mode carries a box by its seeds' motion (service/vision3d/carry.py). On a real
    still the true motion is none: seeds that drifted by up to 2 px, as Lucas–Kanade points
    do, read on the real depth give no motion (the motion moves the object's points by less
    than 1 cm); seeds of which a share slid off the object onto what stands beside it never
    give a wrong one (refused, so the 3D stage runs, or still under 1 cm)."""
    from wheelchair_perception.service.vision3d.carry import planar_motion, seed_points

    color, depth, k = _frame(obj[0])
    level = prepare_frame(FrameArrays(depth, k)).level
    seeds = _seeds(color, obj[1])
    ids = np.arange(len(seeds))
    before = seed_points(depth, k, level, seeds, ids)
    assert len(before.ids) >= 10
    rng = np.random.default_rng(1)
    for drift in (0.5, 1.0, 2.0):
        after = seed_points(depth, k, level, seeds + rng.uniform(-drift, drift, seeds.shape), ids)
        m = planar_motion(before, after)
        assert m is not None, f"drift {drift} px refused"
        assert _moved_by(m, before.level) < 0.01, (drift, m)
    width = obj[1][2] - obj[1][0]
    for share in (0.3, 0.7):
        slid = seeds.copy()
        slid[: int(share * len(seeds)), 0] += width
        m = planar_motion(before, seed_points(depth, k, level, slid, ids))
        assert m is None or _moved_by(m, before.level) < 0.01, (share, m)


def _moved_by(motion, points: np.ndarray) -> float:
    """How far the motion moves the farthest of the points, metres."""
    return float(np.linalg.norm(motion.apply(points) - points, axis=1).max())
