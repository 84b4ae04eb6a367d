"""The bed free-width ground truth (floor seen free beside the bed, issue 15's convention)."""

from __future__ import annotations

import math

import pytest

pytest.importorskip(
    "wheelchair_perception.drivers.synthetic.render", reason="drivers.synthetic is not importable"
)

from wheelchair_perception.drivers.synthetic.render import Renderer
from wheelchair_perception.drivers.synthetic.scene import build_scene
from wheelchair_perception.drivers.synthetic.truth import bed_free_width
from wheelchair_perception.schemas.frames import CameraMount

#: A camera 2.4 m high, 60° down, on a chair 2 m to the bed's right facing it: it sees the
#: floor beside the bed's right side from the bottom image row's line on.
HIGH = CameraMount(height_m=2.4, tilt_deg=60.0)
CHAIR_Y = -2.0


def _render(against: str, mount: CameraMount, pose: tuple[float, float, float], **bed: object):
    scene = build_scene("bed", against=against, distance_m=3.5, **bed)
    res = Renderer(scene, mount=mount, noise=None).render(pose)
    gt = res.object("bed")
    assert gt is not None
    return scene, res, gt


def _seen_line_y(res, v_px: float) -> float:
    """World y of the floor line image row v sees (no roll: a row is a line along x)."""
    k = res.intrinsics
    below = math.radians(HIGH.tilt_deg) + math.atan((v_px - k.cy) / k.fy)
    return CHAIR_Y + HIGH.height_m / math.tan(below)


def test_free_width_ends_where_the_image_stops_seeing_floor() -> None:
    scene, res, gt = _render("none", HIGH, (5.5, CHAIR_Y, math.pi / 2))
    half_w = scene.objects[0].box.size_lwh[1] / 2
    t = bed_free_width(res, gt, max_m=3.0)
    cell = t.cell_m
    # Right side (toward the chair): free from the bed out to the bottom row's floor line.
    near = _seen_line_y(res, res.intrinsics.height - 1)
    assert t.right_stop == "unseen"
    assert abs(t.right_m - ((-half_w) - near)) <= cell + 1e-9
    # Left side: the floor right beside it is behind the bed's own left edge, seen from there
    # only beyond the line where a ray over that edge (at the mattress top) meets the floor.
    assert (t.left_m, t.left_stop) == (0.0, "unseen")
    top = scene.objects[0].affordance["mattress_top_m"]
    over = (half_w - CHAIR_Y) * top / (HIGH.height_m - top)  # hidden strip, m
    assert over > 2 * cell  # so the hidden strip is wider than the grid's error
    assert t.free_side == "right" and t.free_space_m == t.right_m > 0.5


def test_a_wall_beside_the_bed_is_an_obstacle_and_the_other_side_is_free() -> None:
    _, res, gt = _render("left", HIGH, (5.5, 2.03 + CHAIR_Y, math.pi / 2), cover="plain")
    t = bed_free_width(res, gt)
    assert (t.left_m, t.left_stop) == (0.0, "obstacle")  # the wall 2 cm beside the bed
    assert t.free_side == "right" and t.right_m > 0.5 and t.right_stop == "unseen"
    assert gt.affordance["cover"] == "plain"


def test_floor_hidden_beside_the_bed_is_unknown_not_free() -> None:
    # From straight behind the foot, 1 m high: the bed hides the floor along its sides.
    _, res, gt = _render("none", CameraMount(), (1.0, 0.0, 0.0))
    t = bed_free_width(res, gt)
    assert (t.free_side, t.free_space_m) == ("unknown", 0.0)
    assert "unseen" in (t.left_stop, t.right_stop)
    # The scene's own (geometric) free side ignores visibility: both sides are 2.05 m free.
    assert gt.affordance["free_left_m"] == pytest.approx(2.05, abs=0.01)


def test_bad_parameters_are_refused() -> None:
    _, res, gt = _render("none", CameraMount(), (1.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="cell_m"):
        bed_free_width(res, gt, cell_m=0.0)
    with pytest.raises(ValueError, match="span"):
        bed_free_width(res, gt, span=1.5)
    with pytest.raises(ValueError, match="seen_share"):
        bed_free_width(res, gt, seen_share=0.0)


def test_bed_cover_option() -> None:
    with pytest.raises(ValueError, match="cover"):
        build_scene("bed", cover="striped")
    with pytest.raises(ValueError, match="mattress_top_m"):
        build_scene("bed", mattress_top_m=0.2)
    bed = build_scene("bed", cover="plain", mattress_top_m=0.7).objects[0]
    assert bed.affordance["cover"] == "plain" and bed.affordance["mattress_top_m"] == 0.7
    assert build_scene("bed").objects[0].affordance["cover"] == "printed"  # default unchanged


def test_free_side_decision_matches_the_estimators() -> None:
    from wheelchair_perception.drivers.synthetic.truth import _free_side

    def walk(left: tuple[float, str], right: tuple[float, str]) -> dict[str, tuple[float, str]]:
        return {"left": left, "right": right}

    # The wider side wins when it fits the chair, whatever the other side is.
    assert _free_side(walk((1.2, "unseen"), (0.0, "unseen")), 1.0, 0.1) == ("left", 1.2)
    # Too narrow for the chair, and the floor right beside the other side is not seen.
    assert _free_side(walk((0.0, "unseen"), (0.6, "obstacle")), 1.0, 0.1) == ("unknown", 0.0)
    # Too narrow, but the other side is known (a wall): that side's width stands.
    assert _free_side(walk((0.0, "obstacle"), (0.6, "unseen")), 1.0, 0.1) == ("right", 0.6)
    # Neither has 10 cm: 'none' when both are known, 'unknown' when one is not seen.
    assert _free_side(walk((0.05, "obstacle"), (0.0, "obstacle")), 1.0, 0.1) == ("none", 0.0)
    assert _free_side(walk((0.05, "obstacle"), (0.0, "unseen")), 1.0, 0.1) == ("unknown", 0.0)
