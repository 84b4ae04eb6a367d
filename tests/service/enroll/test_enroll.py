"""Enrolment end to end on a synthetic pass: target, viewpoints, views, the model it makes."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from wheelchair_perception.bench.enroll_pass import (
    OBJECT_XY,
    PassRenderer,
    Pose,
    object_scene,
    orbit,
)
from wheelchair_perception.drivers.synthetic.furniture import make_object
from wheelchair_perception.service.enroll import EnrollError, enroll
from wheelchair_perception.service.enroll.follow import (
    FollowConfig,
    KeptView,
    follow,
    search_region,
)
from wheelchair_perception.service.enroll.target import find_target, mask_box
from wheelchair_perception.service.enroll.viewpoint import reference_of, viewpoint_deg
from wheelchair_perception.service.vision2d.quadtrack import QuadTracker, QuadTrackerConfig
from wheelchair_perception.service.vision2d.store import load_model, save_model
from wheelchair_perception.service.vision3d.geometry import GeometryConfig
from wheelchair_perception.service.vision3d.locate import LocateConfig, locate_object, prepare_frame

from .conftest import Pass


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    ax0, ay0 = a.min(axis=0)
    ax1, ay1 = a.max(axis=0)
    bx0, by0 = b.min(axis=0)
    bx1, by1 = b.max(axis=0)
    iw = max(0.0, min(ax1, bx1) - max(ax0, bx0))
    ih = max(0.0, min(ay1, by1) - max(ay0, by0))
    union = (ax1 - ax0) * (ay1 - ay0) + (bx1 - bx0) * (by1 - by0) - iw * ih
    return float(iw * ih / union)


def test_target_without_box_is_the_object_at_the_centre(cabinet_pass: Pass) -> None:
    f0 = cabinet_pass.frames[0]
    _, truth = cabinet_pass.renderer.render(cabinet_pass.poses[0], 0)
    gt = truth.object("cabinet")
    assert gt is not None
    target = find_target(f0.depth_m(), f0.intrinsics, f0.mount, None)
    assert target.how == "centre"
    assert _iou(target.corners_px, gt.corners_px) > 0.8
    # The mask is the object: almost every masked pixel is the cabinet's (not floor or wall).
    on_object = truth.instance_ids[target.mask] == gt.instance_id
    assert on_object.mean() > 0.95


def test_viewpoint_follows_the_true_yaw(cabinet_pass: Pass) -> None:
    """Estimated yaw has the true sign and stays within 20° (measured worst: ~10° after a
    re-anchor at the far end of the swing; the estimate is about the visible surface's centre,
    which lies in front of the box centre the camera orbits, so it reads a little wide)."""
    f0 = cabinet_pass.frames[0]
    target = find_target(f0.depth_m(), f0.intrinsics, f0.mount, None)
    ref = reference_of(target.extracted.points_cam, prepare_frame(f0).level.rotation)
    assert ref is not None
    tracker = QuadTracker(QuadTrackerConfig(max_points=200, min_points=12, max_tracks=1))
    tracker.step(0, f0.color_array())
    tracker.recognized(0, [{"label": "t", "score": 1.0, "corners_px": target.corners_px}])
    errors = []
    for i, frame in enumerate(cabinet_pass.frames[1:], start=1):
        tracks = tracker.step(i, frame.color_array())
        assert tracks, f"lost at frame {i}"
        vp = viewpoint_deg(target.corners_px, tracks[0].corners_px, f0.intrinsics.matrix(), ref)
        assert vp is not None
        true_yaw = cabinet_pass.poses[i].yaw_deg
        if abs(true_yaw) > 10:
            assert np.sign(vp[0]) == np.sign(true_yaw)
        errors.append(abs(vp[0] - true_yaw))
        assert abs(vp[1]) < 8.0  # constant pitch
    assert max(errors) < 20.0
    assert float(np.median(errors)) < 6.0


def test_enroll_from_scratch_recognizes_a_held_out_view(cabinet_pass: Pass) -> None:
    stages: list[str] = []
    model, summary = enroll(
        cabinet_pass.frames, "cabinet", progress=lambda stage, _d: stages.append(stage)
    )
    assert stages == ["find", "follow", "train"]
    assert model.classes == ["cabinet"]
    assert summary.found_by == "centre"
    assert summary.frames == summary.tracked_frames == len(cabinet_pass.frames)
    assert summary.views >= 5
    assert summary.yaw_spread_deg > 60
    assert summary.warnings == []
    assert model.metadata["enrolled"]["cabinet"]["views"] == summary.views
    # A viewpoint between those seen, at another distance and pitch, with new noise.
    frame, truth = cabinet_pass.renderer.render(Pose(22.0, 10.0, 2.8), 999)
    gt = truth.object("cabinet")
    assert gt is not None
    dets = model.detect(frame.color_array())
    assert dets and dets[0].label == "cabinet"
    assert _iou(np.asarray(dets[0].corners_px), gt.corners_px) > 0.5


def test_the_enrolled_size_completes_a_box_seen_from_its_front(
    cabinet_pass: Pass, tmp_path: Path
) -> None:
    """Enrolment measures the object's size from its views (the 0.8 × 0.4 × 1.2 m cabinet);
    the model keeps it, its detections carry it, and the 3D stage completes with it the depth
    that a view from the front cannot show."""
    model, summary = enroll(cabinet_pass.frames, "cabinet")
    assert summary.size_lwh_m is not None
    np.testing.assert_allclose(summary.size_lwh_m, (0.8, 0.4, 1.2), atol=0.02)
    model = load_model(save_model(model, tmp_path / "model"))
    assert model.known_sizes["cabinet"] == pytest.approx(summary.size_lwh_m, abs=1e-4)
    frame, truth = cabinet_pass.renderer.render(Pose(0.0, 8.0, 2.4), 998)
    gt = truth.object("cabinet")
    assert gt is not None
    [det] = [d for d in model.detect(frame.color_array()) if d.label == "cabinet"]
    assert det.known_size_m == model.known_sizes["cabinet"]
    no_prior = LocateConfig(geometry=GeometryConfig(class_priors={}))
    prepared = prepare_frame(frame)
    seen = locate_object(prepared, replace(det, known_size_m=None), config=no_prior)
    done = locate_object(prepared, det, config=no_prior)
    assert seen.size_m is not None and done.size_m is not None
    assert seen.size_m[1] < 0.06  # one face: no depth seen
    np.testing.assert_allclose(done.size_m, gt.size_lwh, atol=0.02)


def test_a_narrow_pass_warns(cabinet_pass: Pass) -> None:
    _, summary = enroll(cabinet_pass.frames[:2], "cabinet")
    assert summary.views >= 1
    assert any("span" in w for w in summary.warnings)
    assert any("recognized by appearance only" in w for w in summary.warnings)


def test_box_outside_the_image_is_refused(cabinet_pass: Pass) -> None:
    with pytest.raises(EnrollError, match="outside the 640x480 image"):
        enroll(cabinet_pass.frames[:3], "cabinet", box=(600, 10, 700, 200))


def test_no_frames_and_no_depth_are_refused(cabinet_pass: Pass) -> None:
    with pytest.raises(EnrollError, match="no frames"):
        enroll([], "cabinet")
    f0 = cabinet_pass.frames[0]
    blind = f0.model_copy(update={"depth": bytes(len(f0.depth))})
    with pytest.raises(EnrollError, match="needs a depth camera"):
        enroll([blind], "cabinet")


def test_a_textureless_object_is_not_trackable(cabinet_pass: Pass) -> None:
    f0 = cabinet_pass.frames[0]
    grey = f0.model_copy(update={"color": bytes([128]) * len(f0.color)})
    with pytest.raises(EnrollError, match="nothing trackable"):
        enroll([grey, grey], "cabinet")


def test_geometry_notes() -> None:
    from wheelchair_perception.service.enroll.build import _geometry_note

    assert "also found by the geometric detectors" in _geometry_note("desk", False)[0]
    assert 'structure_kinds ({"my_desk": "desk"})' in _geometry_note("my_desk", False)[0]
    assert _geometry_note("cabinet", False) == []
    assert "appearance only" in _geometry_note("cabinet", True)[0]


def test_search_region_grows_the_quad_within_the_image() -> None:
    quad = np.array([[100.0, 50.0], [200.0, 60.0], [190.0, 150.0], [110.0, 140.0]])
    region = search_region(quad, 640, 480, 0.5)
    np.testing.assert_allclose(region, [[50, 0], [250, 0], [250, 200], [50, 200]])
    # Clipped to the image on every side.
    big = search_region(quad, 640, 480, 5.0)
    assert big.min() == 0.0 and big[:, 0].max() == 639.0 and big[:, 1].max() == 479.0


def _frame_mask(view: KeptView, shape: tuple[int, int]) -> np.ndarray:
    """A kept view's mask in its frame's pixels."""
    mask = np.zeros(shape, bool)
    u0, v0 = view.offset_px
    h, w = view.mask.shape
    mask[v0 : v0 + h, u0 : u0 + w] = view.mask
    return mask


def test_kept_views_mask_the_whole_object_sides_included(cabinet_pass: Pass) -> None:
    """Every kept view's depth mask is the cabinet as seen from there, its side included at an
    oblique view (the tracked quad is the front's: searched in it alone, a 40° view's mask
    covered 82 % of the cabinet's pixels; measured with the default: 90-96 %, all its pixels
    the cabinet's)."""
    f0 = cabinet_pass.frames[0]
    target = find_target(f0.depth_m(), f0.intrinsics, f0.mount, None)
    level = prepare_frame(f0).level
    res = follow(f0, target, iter(cabinet_pass.frames[1:]), level=level, config=FollowConfig())
    assert len(res.views) >= 5
    yaws = []
    for view in res.views:
        _, truth = cabinet_pass.renderer.render(cabinet_pass.poses[view.frame], view.frame)
        gt = truth.object("cabinet")
        assert gt is not None
        on_object = truth.instance_ids == gt.instance_id
        mask = _frame_mask(view, on_object.shape)
        both = float(np.count_nonzero(mask & on_object))
        assert both / np.count_nonzero(on_object) > 0.88, view.frame  # covers the object
        assert both / np.count_nonzero(mask) > 0.97, view.frame  # and nothing else
        # The view's corners are its mask's box (in the crop).
        np.testing.assert_allclose(view.corners_px, mask_box(view.mask), atol=1e-6)
        yaws.append(cabinet_pass.poses[view.frame].yaw_deg)
    assert max(np.abs(yaws)) > 30  # an oblique view was among them


def test_a_neighbour_beside_the_object_stays_out_of_the_masks() -> None:
    """The wider search region takes in what stands beside the object; the tracked points
    choose the cluster, so a box 20 cm beside the cabinet's side is in no kept view's mask.
    (5 cm beside it, the first frame's cluster already joins it: a limit of the 3D module's
    footprint rules, not of the search.)"""
    scene = object_scene("cabinet")
    cabinet = scene.objects[0]
    # The cabinet's 0.8 m length runs along world y; the 0.4 m box 0.2 m beyond its end.
    box = make_object(
        scene.materials, "box", 2, OBJECT_XY[0], OBJECT_XY[1] + 0.4 + 0.2 + 0.2, -math.pi / 2
    )
    scene.objects.append(box)
    renderer = PassRenderer(scene, seed=3)
    poses = orbit(6.0, 4.0, 40.0, 15.0, 2.5)
    frames = [renderer.render(p, i)[0] for i, p in enumerate(poses)]
    f0 = frames[0]
    target = find_target(f0.depth_m(), f0.intrinsics, f0.mount, None)
    level = prepare_frame(f0).level
    res = follow(f0, target, iter(frames[1:]), level=level)
    assert len(res.views) >= 4
    for view in res.views:
        _, truth = renderer.render(poses[view.frame], view.frame)
        mask = _frame_mask(view, truth.instance_ids.shape)
        on_cabinet = truth.instance_ids == cabinet.instance_id
        assert np.count_nonzero(mask & (truth.instance_ids == box.instance_id)) <= 5, view.frame
        assert np.count_nonzero(mask & on_cabinet) / np.count_nonzero(on_cabinet) > 0.88
