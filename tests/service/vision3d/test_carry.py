"""A located box carried into a later frame by the rigid motion of the object's seeds."""

from __future__ import annotations

import math

import numpy as np
import pytest
from wheelchair_perception.schemas.detections import Detection, DoorInfo, Pose2D
from wheelchair_perception.service.vision3d.carry import (
    Carrier,
    CarryConfig,
    PlanarMotion,
    SeedPoints,
    carry_detection,
    planar_motion,
    seed_points,
)
from wheelchair_perception.service.vision3d.locate import FrameArrays, locate
from wheelchair_perception.service.vision3d.transforms import project, wrap_yaw_deg

from tests.service.vision3d.scenes import Box, Scene, wall

SIZE = (0.6, 0.4, 0.5)
MS = 1_000_000


def _scene(theta_deg: float = 0.0, t: tuple[float, float] = (0.0, 0.0)) -> Scene:
    """A box before a wall, everything moved by the planar motion (theta, t): what the camera
    sees after the chair moved by its inverse."""
    c, s = math.cos(math.radians(theta_deg)), math.sin(math.radians(theta_deg))

    def moved(b: Box) -> Box:
        x, z = b.ground_xz
        return Box((c * x - s * z + t[0], s * x + c * z + t[1]), b.size_lwh, b.yaw_deg + theta_deg)

    return Scene([moved(Box((0.2, 2.2), SIZE, 20.0)), moved(wall(3.4))])


def _seeds(render, theta_deg: float, t: tuple[float, float], n: int = 80):
    """Frames before and after the motion, and the seeds (pixels on the box, with identities)
    in each: points of the box's surface seen in the first frame, moved with it, kept where
    the second frame still sees them."""
    a = render(_scene(), noise=True, seed=1)
    b = render(_scene(theta_deg, t), noise=True, seed=2)
    clean = render(_scene()).depth_m
    on_box = render(Scene([_scene().boxes[0]], floor=False)).depth_m
    with np.errstate(invalid="ignore"):
        hit = np.isfinite(on_box) & (np.abs(on_box - clean) < 1e-3)
    vv, uu = np.nonzero(hit)
    pick = np.random.default_rng(0).choice(vv.size, size=n, replace=False)
    px_a = np.stack([uu[pick], vv[pick]], axis=1).astype(np.float64)
    z = clean[vv[pick], uu[pick]].astype(np.float64)
    k = a.intrinsics
    cam = np.stack([(px_a[:, 0] - k.cx) / k.fx * z, (px_a[:, 1] - k.cy) / k.fy * z, z], axis=1)
    p_b = PlanarMotion(math.radians(theta_deg), np.array(t), 0.0, 0).apply(a.level.to_level(cam))
    cam_b = a.level.to_camera(p_b)
    px_b = project(cam_b, k)
    clean_b = render(_scene(theta_deg, t)).depth_m
    u, v = np.rint(px_b[:, 0]).astype(int), np.rint(px_b[:, 1]).astype(int)
    inside = (u >= 0) & (u < k.width) & (v >= 0) & (v < k.height)
    seen = np.zeros(n, bool)
    seen[inside] = np.abs(clean_b[v[inside], u[inside]] - cam_b[inside, 2]) < 0.01
    ids = np.arange(n)
    return a, b, (px_a, ids), (px_b[seen], ids[seen])


def _det(r, seeds_px, ids) -> dict:
    return {
        "label": "box",
        "score": 0.9,
        "corners_px": r.quad,
        "seeds_px": seeds_px.tolist(),
        "seed_ids": ids.tolist(),
        "track_key": 7,
    }


@pytest.mark.parametrize(
    "theta_deg, t", [(0.0, (0.0, 0.0)), (6.0, (0.05, -0.12)), (-4.0, (-0.1, 0.1))]
)
def test_a_carried_box_lands_where_the_object_now_is(render, theta_deg, t) -> None:
    a, b, (px_a, id_a), (px_b, id_b) = _seeds(render, theta_deg, t)
    assert len(id_b) >= 40
    carrier = Carrier(hz=10.0)
    d_a = _det(a, px_a, id_a)
    carried, todo = carrier.plan(0, a.depth_m, a.intrinsics, a.mount, [d_a])
    assert (carried, todo) == ({}, [0]), "the first sight of an object is measured"
    [det_a] = locate(FrameArrays(a.depth_m, a.intrinsics, a.mount), [d_a])
    assert det_a.center_m is not None, det_a.reason
    carrier.located(0, d_a, det_a)
    d_b = _det(b, px_b, id_b)
    carried, todo = carrier.plan(33 * MS, b.depth_m, b.intrinsics, b.mount, [d_b])
    assert todo == [] and list(carried) == [0]
    got = carried[0]
    [measured] = locate(FrameArrays(b.depth_m, b.intrinsics, b.mount), [d_b])
    assert measured.center_m is not None and got.center_m is not None
    # Where the box now is: the truth moved, and what the 3D stage measures on this frame.
    truth = b.level.to_camera(b.scene.boxes[0].corners(b.level.floor_y_m).mean(axis=0)[None])[0]
    moved_a = a.level.to_level(np.array([det_a.center_m]))
    expect = b.level.to_camera(
        PlanarMotion(math.radians(theta_deg), np.array(t), 0, 0).apply(moved_a)
    )[0]
    np.testing.assert_allclose(got.center_m, expect, atol=0.01)
    np.testing.assert_allclose(got.center_m, truth, atol=0.03)
    np.testing.assert_allclose(got.center_m, measured.center_m, atol=0.03)
    assert abs(wrap_yaw_deg(got.yaw_deg - (det_a.yaw_deg + theta_deg))) < 1.0
    assert got.size_m == det_a.size_m, "the size is the keyframe's"
    assert got.distance_m == pytest.approx(measured.distance_m, abs=0.03)
    assert got.base_position_m is not None and got.base_yaw_deg is not None
    assert got.corners_px == [tuple(map(float, c)) for c in b.quad], "the 2D part is this frame's"


def test_points_that_do_not_move_together_are_not_carried(render) -> None:
    a, b, (px_a, id_a), (px_b, id_b) = _seeds(render, 5.0, (0.05, 0.0))
    pa = seed_points(a.depth_m, a.intrinsics, a.level, px_a, id_a)
    pb = seed_points(b.depth_m, b.intrinsics, b.level, px_b, id_b)
    assert planar_motion(pa, pb) is not None
    shuffled = np.random.default_rng(3).permutation(id_b)
    assert planar_motion(pa, seed_points(b.depth_m, b.intrinsics, b.level, px_b, shuffled)) is None
    few = CarryConfig(min_points=len(id_b) + 1)
    assert planar_motion(pa, pb, few) is None, "fewer paired seeds than min_points"


def test_the_3d_stage_runs_at_locate_hz_and_boxes_are_carried_between(render) -> None:
    a, _, (px, ids), _ = _seeds(render, 0.0, (0.0, 0.0))
    d = _det(a, px, ids)
    [det] = locate(FrameArrays(a.depth_m, a.intrinsics, a.mount), [d])
    carrier = Carrier(hz=10.0)
    plan = []
    for k in range(7):  # 30 Hz: the 3D stage on frames 0, 3 and 6, carried on the others
        _carried, todo = carrier.plan(k * 33_333_333, a.depth_m, a.intrinsics, a.mount, [d])
        plan.append("measure" if todo else "carry")
        if todo:
            carrier.located(k * 33_333_333, d, det)
    assert plan == ["measure", "carry", "carry", "measure", "carry", "carry", "measure"]
    assert carrier.stats["carried"] == 4


def test_nothing_is_carried_without_what_it_needs(render) -> None:
    a, _, (px, ids), _ = _seeds(render, 0.0, (0.0, 0.0))
    d = _det(a, px, ids)
    [det] = locate(FrameArrays(a.depth_m, a.intrinsics, a.mount), [d])
    for carrier, frame_mount, entry in [
        (Carrier(hz=0.0), a.mount, d),  # locate_hz 0: every frame measured
        (Carrier(hz=10.0), None, d),  # no mount: no level frame without the floor fit
        (Carrier(hz=10.0), a.mount, {**d, "seed_ids": None}),  # a track without seeds
        (Carrier(hz=10.0), a.mount, {k: v for k, v in d.items() if k != "track_key"}),
    ]:
        for k in range(3):
            carried, todo = carrier.plan(k * 33 * MS, a.depth_m, a.intrinsics, frame_mount, [entry])
            assert carried == {} and todo == [0]
            carrier.located(k * 33 * MS, entry, det)
    # A keyframe without a box is not carried from; neither is one older than max_age_s.
    carrier = Carrier(hz=1.0, config=CarryConfig(max_age_s=0.1))
    carrier.plan(0, a.depth_m, a.intrinsics, a.mount, [d])
    carrier.located(
        0, d, Detection(label="box", score=0.9, corners_px=det.corners_px, reason="too_few: 3")
    )
    assert carrier.plan(33 * MS, a.depth_m, a.intrinsics, a.mount, [d]) == ({}, [0])
    carrier.located(33 * MS, d, det)
    assert carrier.plan(200 * MS, a.depth_m, a.intrinsics, a.mount, [d]) == ({}, [0])


def test_an_approach_pose_moves_with_its_object(render) -> None:
    """The door's approach pose keeps its place and heading relative to the door."""
    a = render(_scene())
    corners = a.level.to_camera(a.scene.boxes[0].corners(a.level.floor_y_m))
    centre = corners.mean(axis=0)
    base = a.level.to_base(a.level.to_level(centre[None]))[0]
    door = DoorInfo(
        opening_width_m=0.9,
        required_width_m=0.8,
        passable=True,
        approach=Pose2D(x_m=float(base[0]) - 1.0, y_m=float(base[1]) + 0.2, yaw_deg=10.0),
    )
    det = Detection(
        label="door",
        score=1.0,
        corners_px=[(0.0, 0.0)] * 4,
        center_m=tuple(centre),
        size_m=SIZE,
        yaw_deg=math.degrees(0.349),
        corners_m=[tuple(c) for c in corners],
        distance_m=2.0,
        base_position_m=tuple(base),
        base_yaw_deg=a.level.base_yaw_deg(np.array([math.cos(0.349), 0.0, math.sin(0.349)])),
        door=door,
    )
    motion = PlanarMotion(math.radians(15.0), np.array([0.3, -0.2]), 0.0, 0)
    got = carry_detection(
        det, motion, a.level, {"label": "door", "score": 0.8, "corners_px": [(1.0, 1.0)] * 4}
    )
    assert got.door is not None and got.door.approach is not None and got.base_position_m
    before = np.array([door.approach.x_m - base[0], door.approach.y_m - base[1]])
    after = np.array(
        [
            got.door.approach.x_m - got.base_position_m[0],
            got.door.approach.y_m - got.base_position_m[1],
        ]
    )
    assert np.linalg.norm(after) == pytest.approx(np.linalg.norm(before), abs=1e-6)
    turn = got.door.approach.yaw_deg - door.approach.yaw_deg
    spin = math.degrees(math.atan2(after[1], after[0]) - math.atan2(before[1], before[0]))
    assert wrap_yaw_deg(turn - spin) == pytest.approx(0.0, abs=1e-6), "heading turns as the pose"
    assert wrap_yaw_deg(got.base_yaw_deg - det.base_yaw_deg - turn) == pytest.approx(0.0, abs=1e-6)
    assert got.door.opening_width_m == 0.9 and got.score == 0.8


def test_malformed_seeds_are_measured_not_carried(render) -> None:
    a, _, (px, ids), _ = _seeds(render, 0.0, (0.0, 0.0))
    d = _det(a, px, ids)
    [det] = locate(FrameArrays(a.depth_m, a.intrinsics, a.mount), [d])
    carrier = Carrier(hz=10.0)
    carrier.plan(0, a.depth_m, a.intrinsics, a.mount, [d])
    carrier.located(0, d, det)
    for bad in ({**d, "seed_ids": ids[:-3].tolist()}, {**d, "seeds_px": "nonsense"}):
        assert carrier.plan(33 * MS, a.depth_m, a.intrinsics, a.mount, [bad]) == ({}, [0])
    assert carrier.stats["refused"] == 2


def test_seeds_that_move_against_the_tracked_quad_are_not_carried(render) -> None:
    """Seeds that agree on a motion the 2D tracker does not see (here: the quadrilateral of the
    keyframe, while the seeds say the object moved 25 cm sideways) are refused: the carried box
    would leave its quadrilateral."""
    a, b, (px_a, id_a), (px_b, id_b) = _seeds(render, 0.0, (0.25, 0.0))
    carrier = Carrier(hz=10.0)
    d_a = _det(a, px_a, id_a)
    carrier.plan(0, a.depth_m, a.intrinsics, a.mount, [d_a])
    [det_a] = locate(FrameArrays(a.depth_m, a.intrinsics, a.mount), [d_a])
    carrier.located(0, d_a, det_a)
    pa = seed_points(a.depth_m, a.intrinsics, a.level, px_a, id_a)
    pb = seed_points(b.depth_m, b.intrinsics, b.level, px_b, id_b)
    assert planar_motion(pa, pb) is not None, "the seeds alone agree on the motion"
    stale_quad = {**_det(b, px_b, id_b), "corners_px": a.quad}
    assert carrier.plan(33 * MS, b.depth_m, b.intrinsics, b.mount, [stale_quad]) == ({}, [0])
    assert carrier.stats["refused"] == 1
    moved_quad = _det(b, px_b, id_b)  # the tracker saw it move: carried
    carried, todo = carrier.plan(34 * MS, b.depth_m, b.intrinsics, b.mount, [moved_quad])
    assert todo == [] and list(carried) == [0]


def _points(n: int, spread_m: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    p = np.zeros((n, 3))
    p[:, 0] = rng.uniform(-spread_m / 2, spread_m / 2, n)
    p[:, 1] = rng.uniform(-0.3, 0.3, n)
    p[:, 2] = 3.0 + rng.uniform(-spread_m / 4, spread_m / 4, n)
    return p


def test_a_rotation_the_seeds_do_not_resolve_is_none() -> None:
    """Seeds that span 6 cm at 3 m (Kinect noise 1.5 cm there) cannot tell a 1° turn from
    noise: the motion is their mean shift and no rotation, so the yaw keeps the keyframe's; a
    metre-wide set resolves a 5° turn."""
    ids = np.arange(40)
    rng = np.random.default_rng(5)
    small = _points(40, 0.06, 1)
    moved = small + np.array([0.03, 0.0, -0.02])
    moved[:, 2] += rng.normal(0, 0.01, 40)
    m = planar_motion(SeedPoints(ids, small), SeedPoints(ids, moved))
    assert m is not None and m.theta_rad == 0.0
    np.testing.assert_allclose(m.t, [0.03, -0.02], atol=0.006)
    wide = _points(40, 1.0, 2)
    turn = PlanarMotion(math.radians(5.0), np.array([0.1, -0.05]), 0.0, 0).apply(wide)
    turn[:, 2] += rng.normal(0, 0.005, 40)
    m = planar_motion(SeedPoints(ids, wide), SeedPoints(ids, turn))
    assert m is not None and math.degrees(m.theta_rad) == pytest.approx(5.0, abs=0.5)
