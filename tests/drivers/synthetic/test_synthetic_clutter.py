"""Clutter scenes: they build, keep the object's ground truth, never overlap or hide it."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from wheelchair_perception.drivers.synthetic.clutter import (
    MARGIN_M,
    clutter_scene,
    people_scene,
)
from wheelchair_perception.drivers.synthetic.render import Renderer
from wheelchair_perception.drivers.synthetic.scene import build_scene
from wheelchair_perception.drivers.synthetic.single import single_object_scene

CASES = [("cabinet", 2.0, -20.0, 2), ("desk", 2.5, 10.0, 3), ("box", 1.5, 30.0, 7)]


def _inside_box(points: np.ndarray, box: object, grow_m: float) -> np.ndarray:
    """Which world points lie inside the oriented box grown by grow_m."""
    c = np.asarray(box.center_m)  # type: ignore[attr-defined]
    yaw = box.yaw_rad  # type: ignore[attr-defined]
    half = np.asarray(box.size_lwh) / 2 + grow_m  # type: ignore[attr-defined]
    d = points - c
    ca, sa = np.cos(yaw), np.sin(yaw)
    local = np.stack([ca * d[:, 0] + sa * d[:, 1], -sa * d[:, 0] + ca * d[:, 1], d[:, 2]], 1)
    return np.all(np.abs(local) <= half, axis=1)


@pytest.mark.parametrize(("label", "dist", "yaw", "seed"), CASES)
def test_clutter_keeps_the_object_and_its_truth(
    label: str, dist: float, yaw: float, seed: int
) -> None:
    sc = clutter_scene(label, dist, yaw, seed=seed)
    gap = sc.metadata["wall_gap_m"]
    assert 0.3 <= gap <= 1.0
    kinds = {c["kind"] for c in sc.metadata["clutter"]}
    assert len(sc.metadata["clutter"]) >= 2 and kinds <= {
        "shelf", "sideboard", "bench", "plant", "person"
    }  # fmt: skip
    plain = single_object_scene(label, dist, yaw, seed=seed, back_wall_gap_m=gap)
    assert [o.label for o in sc.objects] == [label]
    assert sc.objects[0].box == plain.objects[0].box
    # The clutter's geometry (appended after the plain room) never enters the object's box
    # grown by the margin.
    n_room = plain.room.vertices.shape[0]
    assert np.array_equal(sc.room.vertices[:n_room], plain.room.vertices)
    extra = sc.room.vertices[n_room:]
    assert extra.shape[0] > 0
    assert not _inside_box(extra, sc.objects[0].box, MARGIN_M - 0.01).any()
    # Same ground truth, and nothing hides the object.
    gt_c = Renderer(sc, noise=None).render((0.0, 0.0, 0.0)).object(label)
    gt_p = Renderer(plain, noise=None).render((0.0, 0.0, 0.0)).object(label)
    assert gt_c is not None and gt_p is not None
    for k in ("center_cam", "corners_cam", "corners_px"):
        np.testing.assert_array_equal(getattr(gt_c, k), getattr(gt_p, k))
    assert gt_c.size_lwh == gt_p.size_lwh and gt_c.yaw_deg == gt_p.yaw_deg
    assert gt_c.visible_px == gt_p.visible_px and gt_c.visible_fraction == gt_p.visible_fraction


@pytest.mark.parametrize("seed", range(6))
def test_clutter_footprints_never_overlap_the_object(seed: int) -> None:
    sc = clutter_scene("bed" if seed % 2 else "cabinet", 1.5 + 0.3 * seed, 15.0 * seed - 40.0,
                       seed=seed)  # fmt: skip
    t = sc.objects[0].box
    far_x = float(t.corners()[:, 0].max())
    tfp = t.corners()[:4, :2].astype(np.float32)
    for c in sc.metadata["clutter"]:
        ln, wd, _ = c["size_lwh"]
        ca, sa = np.cos(c["yaw_rad"]), np.sin(c["yaw_rad"])
        loc = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * [ln / 2, wd / 2]
        fp = (loc @ np.array([[ca, -sa], [sa, ca]]).T + c["center_m"][:2]).astype(np.float32)
        area, _ = cv2.intersectConvexConvex(fp.reshape(-1, 1, 2), tfp.reshape(-1, 1, 2))
        assert area == 0.0, c
        assert fp[:, 0].max() < far_x + sc.metadata["wall_gap_m"]  # in front of the wall


def test_frame_filling_object_and_build_scene() -> None:
    sc = build_scene("clutter", seed=4, label="cabinet", distance_m=0.9, yaw_deg=0.0)
    assert sc.metadata["name"] == "clutter" and sc.objects[0].label == "cabinet"
    res = Renderer(sc, noise=None).render((0.0, 0.0, 0.0))
    gt = res.object("cabinet")
    assert gt is not None and gt.visible_fraction == 1.0
    assert gt.visible_px > 0.4 * 640 * 480  # the object fills most of the frame


def test_people_scene_has_people_in_range() -> None:
    sc = people_scene(seed=1, n_people=4)
    assert sc.metadata["n_people"] >= 3
    res = Renderer(sc, noise=None).render((0.0, 0.0, 0.0))
    z = res.depth_clean_m[np.isfinite(res.depth_clean_m)]
    assert np.percentile(z, 5) < 3.0 and np.percentile(z, 95) > 4.0


def test_bad_wall_gap_is_refused() -> None:
    with pytest.raises(ValueError, match="wall_gap_m"):
        clutter_scene("box", 2.0, 0.0, wall_gap_m=0.0)
