"""Synthetic renderer: determinism, ground-truth geometry, instance ids and occlusion."""

from __future__ import annotations

import math

import numpy as np
import pytest
from wheelchair_perception.drivers.synthetic.furniture import LABELS
from wheelchair_perception.drivers.synthetic.mesh import Mesh, Scene
from wheelchair_perception.drivers.synthetic.noise import ColorEffects
from wheelchair_perception.drivers.synthetic.render import Renderer
from wheelchair_perception.drivers.synthetic.scene import build_scene
from wheelchair_perception.drivers.synthetic.single import single_object_scene
from wheelchair_perception.drivers.synthetic.truth import RenderResult
from wheelchair_perception.schemas.frames import CameraIntrinsics, CameraMount
from wheelchair_perception.service.vision3d.transforms import wrap_yaw_deg

POSE = (2.0, -0.1, 0.0)  # sees door and desk in scene "room"


@pytest.fixture(scope="module")
def room() -> Scene:
    return build_scene("room")


@pytest.fixture(scope="module")
def room_frame(room: Scene) -> RenderResult:
    return Renderer(room, seed=3).render(POSE, frame_index=5)


def test_render_is_deterministic_and_seeded(room: Scene, room_frame: RenderResult) -> None:
    again = Renderer(room, seed=3).render(POSE, frame_index=5)
    assert again.color.tobytes() == room_frame.color.tobytes()
    assert again.depth.tobytes() == room_frame.depth.tobytes()
    assert again.instance_ids.tobytes() == room_frame.instance_ids.tobytes()
    other = Renderer(room, seed=4).render(POSE, frame_index=5)
    assert other.depth.tobytes() != room_frame.depth.tobytes()
    assert other.color.tobytes() == room_frame.color.tobytes()  # no colour effects
    next_frame = Renderer(room, seed=3).render(POSE, frame_index=6)
    assert next_frame.depth.tobytes() != room_frame.depth.tobytes()
    fx = ColorEffects(noise_sigma_dn=3.0)
    a = Renderer(room, color=fx, seed=1).render(POSE)
    b = Renderer(room, color=fx, seed=2).render(POSE)
    assert a.color.tobytes() != b.color.tobytes()


def test_output_types(room_frame: RenderResult) -> None:
    r = room_frame
    assert r.color.shape == (480, 640, 3) and r.color.dtype == np.uint8
    assert r.depth.shape == (480, 640) and r.depth.dtype == np.uint16
    assert r.depth_clean_m.dtype == np.float32 and r.instance_ids.dtype == np.int32
    assert {o.label for o in r.objects} >= {"door", "desk"}
    frame = r.frame(seq=7, stamp_ns=123)
    assert frame.seq == 7 and frame.mount == CameraMount()
    assert np.array_equal(frame.depth_array(), r.depth)
    assert np.array_equal(frame.color_array(), r.color)


def _check_geometry(r: RenderResult) -> None:
    K = r.intrinsics.matrix()
    T_bc = r.mount.camera_to_base()
    for o in r.objects:
        if not o.in_front:
            continue
        p = o.corners_cam @ K.T
        px = p[:, :2] / p[:, 2:3]
        assert np.abs(px - o.projected_corners_px).max() < 0.5, o.label
        lo, hi = px.min(0), px.max(0)
        rect = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])
        assert np.abs(rect - o.corners_px).max() < 0.5, o.label
        base = o.corners_cam @ T_bc[:3, :3].T + T_bc[:3, 3]
        assert np.abs(base[:4, 2]).max() < 1e-6, f"{o.label}: box bottom not on the floor"
        assert np.allclose(base[4:, 2], o.size_lwh[2], atol=1e-6)
        assert np.allclose(base.mean(0), o.center_base, atol=1e-6)
        assert o.size_lwh[0] >= o.size_lwh[1]
        assert math.isclose(o.distance_m, float(np.linalg.norm(o.corners_cam, axis=1).min()))
        assert -90.0 < o.yaw_deg <= 90.0
        assert o.yaw_from_base_right_deg == pytest.approx(o.yaw_deg, abs=1e-6)
        # The wire's base_yaw_deg convention (from base +x, ahead) is 90° from this one: the
        # length edge of the box's bottom, in the base frame, measured from +x.
        e1, e2 = base[1, :2] - base[0, :2], base[2, :2] - base[1, :2]
        edge = e1 if np.linalg.norm(e1) >= np.linalg.norm(e2) else e2
        from_x = wrap_yaw_deg(math.degrees(math.atan2(edge[1], edge[0])))
        if o.size_lwh[0] - o.size_lwh[1] > 1e-3:  # a square footprint has no length axis
            diff = wrap_yaw_deg(o.yaw_from_base_right_deg - 90.0 - from_x)
            assert abs(diff) < 1e-4, (o.label, o.yaw_from_base_right_deg, from_x)
        # Every pixel the object owns lies inside its 2D ground-truth rectangle.
        v, u = np.nonzero(r.instance_ids == o.instance_id)
        if u.size:
            assert u.min() >= lo[0] - 1 and u.max() <= hi[0] + 1, o.label
            assert v.min() >= lo[1] - 1 and v.max() <= hi[1] + 1, o.label


def test_ground_truth_geometry_room(room_frame: RenderResult) -> None:
    _check_geometry(room_frame)


@pytest.mark.parametrize("label", LABELS)
def test_single_object_pose_and_distance(label: str) -> None:
    scene = single_object_scene(label, distance_m=2.5, yaw_deg=20.0)
    r = Renderer(scene, noise=None).render((0.0, 0.0, 0.0))
    gt = r.object(label)
    assert gt is not None
    assert gt.yaw_deg == pytest.approx(20.0, abs=1e-6)
    assert gt.distance_m == pytest.approx(2.5, abs=1e-6)
    assert gt.visible_fraction > 0.9
    _check_geometry(r)


def test_yaw_zero_is_parallel_to_image_rows() -> None:
    scene = single_object_scene("desk", distance_m=2.0, yaw_deg=0.0)
    gt = Renderer(scene, noise=None).render((0.0, 0.0, 0.0)).object("desk")
    assert gt is not None
    # Front-bottom-left and front-bottom-right corners: same depth, same image row.
    assert gt.corners_cam[0, 2] == pytest.approx(gt.corners_cam[1, 2], abs=1e-9)
    assert gt.projected_corners_px[0, 1] == pytest.approx(gt.projected_corners_px[1, 1], abs=1e-6)
    assert gt.projected_corners_px[0, 0] < gt.projected_corners_px[1, 0]  # corner 0 on the left


def test_instance_ids_match_visible_fraction(room: Scene, room_frame: RenderResult) -> None:
    for gt in room_frame.objects:
        assert gt.visible_px == int(np.count_nonzero(room_frame.instance_ids == gt.instance_id))
        obj = next(o for o in room.objects if o.instance_id == gt.instance_id)
        alone = Scene("alone", Mesh.empty(), [obj], room.materials, room.light)
        r = Renderer(alone, noise=None).render(POSE)
        assert gt.alone_px == int(np.count_nonzero(r.instance_ids == gt.instance_id)), gt.label
        assert gt.visible_fraction == pytest.approx(gt.visible_px / gt.alone_px)


@pytest.mark.parametrize("fraction", [0.25, 0.5, 0.75])
def test_occlusion_fraction(fraction: float) -> None:
    scene = single_object_scene(
        "cabinet", distance_m=2.5, yaw_deg=-15.0, occlusion=fraction, seed=1
    )
    r = Renderer(scene, noise=None).render((0.0, 0.0, 0.0))
    gt = r.object("cabinet")
    assert gt is not None
    assert 1.0 - gt.visible_fraction == pytest.approx(fraction, abs=0.1)
    assert scene.metadata["occlusion_achieved"] == pytest.approx(
        1.0 - gt.visible_fraction, abs=0.03
    )
    assert r.object("occluder") is not None


def test_objects_out_of_view_are_omitted(room: Scene) -> None:
    r = Renderer(room, noise=None).render((3.0, 0.0, math.pi))  # facing the near wall
    labels = {o.label for o in r.objects}
    assert "door" not in labels and "desk" not in labels


def test_partly_visible_object_is_kept(room: Scene) -> None:
    r = Renderer(room, noise=None).render((3.0, 0.6, 0.35))  # desk out of view, door at the edge
    door = r.object("door")
    assert door is not None and door.truncated


def test_custom_intrinsics() -> None:
    scene = single_object_scene("box", distance_m=1.5, yaw_deg=30.0)
    intr = CameraIntrinsics.kinect_v1(320, 240)
    r = Renderer(scene, intrinsics=intr, noise=None).render((0.0, 0.0, 0.0))
    assert r.color.shape == (240, 320, 3)
    _check_geometry(r)


def test_adaptive_cast_equals_full_cast(room: Scene) -> None:
    for pose in [POSE, (4.0, -0.7, -0.41), (3.0, 1.2, 0.9)]:
        a = Renderer(room, noise=None).render(pose)
        e = Renderer(room, noise=None, adaptive=False).render(pose)
        assert np.mean(a.instance_ids != e.instance_ids) < 1e-3
        same = (a.instance_ids == e.instance_ids) & np.isfinite(e.depth_clean_m)
        assert np.abs(a.depth_clean_m - e.depth_clean_m)[same].max() < 1e-4
        assert np.mean(np.abs(a.color.astype(int) - e.color.astype(int)).max(2) > 2) < 2e-3
        assert [o.visible_px for o in a.objects] == pytest.approx(
            [o.visible_px for o in e.objects], abs=50
        )
