"""Doorways found in the depth alone: open, ajar, blocked, at the distances the chair meets."""

from __future__ import annotations

import math

import numpy as np
import pytest
from wheelchair_perception.service.structures import detect_structures

from .conftest import base_xy_of, render

WIDE = 1.1  # a door the default chair (0.9 m + 2 x 5 cm) can pass when it is open


def _doors(prepared):  # type: ignore[no-untyped-def]
    return [d for d in detect_structures(prepared) if d.label == "door"]


@pytest.mark.parametrize("distance", [1.5, 2.5, 3.5])
def test_an_open_textureless_doorway_is_found_and_passable(distance: float) -> None:
    prepared, res = render("door", opening_width_m=WIDE, open_angle_deg=90.0, distance_m=distance)
    truth = res.object("door")
    assert truth is not None
    doors = _doors(prepared)
    assert len(doors) == 1, doors
    d = doors[0]
    assert d.source == "geometry" and d.door is not None
    assert d.door.state == "open"
    assert d.door.opening_width_m == pytest.approx(truth.affordance["passage_width_m"], abs=0.04)
    assert d.door.passable and d.door.reason is None
    assert d.base_position_m is not None
    assert np.linalg.norm(np.asarray(d.base_position_m[:2]) - base_xy_of(res, "door")) < 0.15
    assert d.door.approach is not None and abs(d.door.approach.y_m) < 0.1


def _ajar_measured(prepared, res):  # type: ignore[no-untyped-def]
    """The one door found, ajar, its passage within 4 cm of the truth; its DoorInfo."""
    truth = res.object("door")
    assert truth is not None
    doors = _doors(prepared)
    assert len(doors) == 1, doors
    info = doors[0].door
    assert info is not None and info.state == "ajar"
    assert info.opening_width_m == pytest.approx(truth.affordance["passage_width_m"], abs=0.04)
    return info


@pytest.mark.parametrize("distance", [1.5, 2.5, 3.5])
def test_an_ajar_door_is_measured_by_what_its_leaf_leaves(distance: float) -> None:
    info = _ajar_measured(
        *render("door", opening_width_m=0.9, open_angle_deg=40.0, distance_m=distance)
    )
    assert not info.passable and info.reason == "too_narrow"


@pytest.mark.parametrize("distance", [1.5, 2.0])
def test_an_ajar_leaf_whose_free_end_is_unseen_is_measured_by_its_angle(distance: float) -> None:
    """A 1 m leaf ajar 25° seen from 0.3 m aside, turned 15°: its free end, swung toward the
    camera, gives no depth, so the gap between the samples read 0.21-0.29 m for a passage of
    0.08 m. The leaf fills its frame: what it takes follows from its angle."""
    pose = (1.0 + 3.5 - distance, 0.3, math.radians(-15.0))
    info = _ajar_measured(
        *render("door", opening_width_m=1.0, open_angle_deg=25.0, distance_m=3.5, pose=pose)
    )
    assert not info.passable


@pytest.mark.parametrize("distance", [1.5, 2.5, 3.5])
def test_a_closed_door_is_found_by_its_frame_and_refused(distance: float) -> None:
    prepared, res = render("door", opening_width_m=0.9, open_angle_deg=0.0, distance_m=distance)
    truth = res.object("door")
    assert truth is not None
    doors = _doors(prepared)
    assert len(doors) == 1, doors
    info = doors[0].door
    assert info is not None and info.state == "closed" and info.closed
    assert not info.passable and info.reason == "closed"
    # A closed door's clear width is its frame's inner width.
    assert info.opening_width_m == pytest.approx(truth.affordance["opening_width_m"], abs=0.04)


def test_a_wide_closed_door_is_found_too() -> None:
    prepared, _ = render("door", opening_width_m=1.36, open_angle_deg=0.0, distance_m=2.5)
    doors = _doors(prepared)
    assert len(doors) == 1 and doors[0].door is not None
    assert doors[0].door.state == "closed"
    assert doors[0].door.opening_width_m == pytest.approx(1.36, abs=0.04)


@pytest.mark.parametrize("x", [3.0, 3.4, 3.6])
def test_a_person_standing_in_the_opening_makes_it_not_passable(x: float) -> None:
    # The door wall's front face is 3.5 m ahead of the camera (the chair starts at x = 1).
    prepared, _ = render(
        "door", opening_width_m=WIDE, open_angle_deg=90.0, distance_m=2.5, person_at=(x, 0.1)
    )
    found = detect_structures(prepared)
    # Nothing but the doorway (the person's arm over the view behind is no desk's edge), at
    # most once; right behind the opening the person hides what is behind: then none.
    assert [d.label for d in found] in (["door"], [])
    for d in found:
        assert d.door is not None and not d.door.passable and d.door.reason == "blocked"
        assert d.door.opening_width_m < 0.6
        assert d.base_position_m is not None and abs(d.base_position_m[1]) < 0.15
    if x < 3.5:  # in front of the wall: the doorway is seen around the person
        assert found


@pytest.mark.parametrize(
    ("scene", "params"),
    [
        ("flat_wall", {"distance_m": 1.0, "pose": (0.0, 0.0, 0.0)}),
        ("flat_wall", {"distance_m": 3.0, "pose": (0.0, 0.0, 0.0)}),
        ("desk", {"distance_m": 2.0}),
        ("bed", {"distance_m": 2.0, "against": "none"}),
    ],
)
def test_no_doorway_is_invented_where_there_is_none(scene: str, params: dict) -> None:
    prepared, _ = render(scene, **params)
    assert _doors(prepared) == []


#: The bench's door approaches (`bench.structures_sets`) start 5.5 m from the wall's front and
#: step through DISTANCES; an approach's seed builds its scene and seeds its noise, and its
#: frame k is the k-th distance.
DISTANCES = (5.5, 5.0, 4.5, 4.0, 3.5, 3.0, 2.5, 2.0, 1.5, 1.0, 0.8)


def _bench_frame(  # type: ignore[no-untyped-def]
    seed: int, width: float, angle: float, lateral: float, heading: float, distance: float
):
    """A `bench structures` door frame (prepared) and its truth."""
    pose = (1.0 + 5.5 - distance, lateral, math.radians(heading))
    return render(
        "door",
        opening_width_m=width,
        open_angle_deg=angle,
        distance_m=5.5,
        pose=pose,
        seeds=(seed, seed, DISTANCES.index(distance)),
    )


def _bench_door(  # type: ignore[no-untyped-def]
    seed: int, width: float, angle: float, lateral: float, heading: float, distance: float
):
    """A `bench structures` door frame's one door found within 0.3 m of the truth (its
    DoorInfo), and the truth."""
    prepared, res = _bench_frame(seed, width, angle, lateral, heading, distance)
    doors = _doors(prepared)
    near = [
        d
        for d in doors
        if d.base_position_m is not None
        and np.linalg.norm(np.asarray(d.base_position_m[:2]) - base_xy_of(res, "door")) < 0.3
    ]
    assert len(near) == 1, doors
    assert near[0].door is not None
    return near[0].door, res


@pytest.mark.parametrize(("seed", "width", "angle"), [(118, 0.9, 40.0), (122, 1.0, 25.0)])
def test_an_ajar_door_at_3_m_whose_hinge_jamb_scatters_is_found(
    seed: int, width: float, angle: float
) -> None:
    """At 3 m the leaf stays within the wall line's noise band for 4-8 cm beyond its hinge,
    so the hinge jamb's edge scatters over 6.6-6.7 cm of rows (the limit for a jamb is 6 cm:
    people's sides wander as much); its medians over four bands of heights agree within
    1 mm: it is straight, and the door is found."""
    info, _ = _bench_door(seed, width, angle, 0.4, 0.0, 3.0)
    assert info.state == "ajar" and not info.passable


def test_an_open_door_whose_leaf_hides_its_hinge_side_is_found() -> None:
    """Seen from 0.3 m aside, turned 15°, a leaf open 90° toward the camera hides the wall
    beside its hinge; the few rays past its edge reach the room behind, which read as a
    recess beside the jamb (no solid wall): the strip hidden by the leaf is not judged."""
    info, res = _bench_door(111, 1.0, 90.0, -0.3, 15.0, 2.0)
    truth = res.object("door")
    assert truth is not None
    assert info.state == "open"
    assert info.opening_width_m == pytest.approx(truth.affordance["passage_width_m"], abs=0.05)
    assert info.passable == (truth.affordance["passage_width_m"] >= info.required_width_m)


def test_a_closed_door_at_3_5_m_seen_turned_is_found() -> None:
    """At 3.5 m, turned 15°, the jamb's protrusion is noisy bin by bin (one half of a bin
    3 mm, the other 11 mm, for a need of 6.5 mm): each half is judged over the jamb's strip."""
    info, _ = _bench_door(136, 1.0, 0.0, 0.3, -15.0, 3.5)
    assert info.state == "closed" and not info.passable


def test_the_gap_between_people_before_a_wall_is_no_doorway() -> None:
    """Two people standing before a wall 1.5 m apart hide the wall beside the gap between
    them: a strip hidden by a person is judged all the same (only a leaf at right angles to
    the wall at the jamb is let off), and the view between them past the person's edge goes
    into the room: no doorway there (the bench's people negative 1)."""
    prepared, _ = render("people", pose=(0.0, 0.0, 0.0), seeds=(1, 881, 0))
    lateral = [d.base_position_m[1] for d in _doors(prepared) if d.base_position_m is not None]
    assert not any(-1.2 < y < -0.4 for y in lateral), lateral


@pytest.mark.parametrize(
    ("seed", "width", "angle", "distance"),
    [(114, 0.8, 60.0, 1.0), (118, 0.9, 40.0, 1.5), (122, 1.0, 25.0, 1.5)],
)
def test_an_ajar_door_whose_far_jamb_is_out_of_the_image_is_found_by_its_leaf(
    seed: int, width: float, angle: float, distance: float
) -> None:
    """Seen from 0.4 m aside near the door, the far jamb is out of the image, and the leaf,
    swung toward the camera from the hinge jamb, hides the opening: there is no gap between
    two jambs. The wall ends in view at a straight jamb with the leaf hinged there; a leaf
    fills its frame, so the door is at least as wide as the leaf is seen, and the passage
    beside it is a lower bound (never more than the truth)."""
    info, res = _bench_door(seed, width, angle, 0.4, 0.0, distance)
    truth = res.object("door")
    assert truth is not None
    assert info.state == "ajar" and not info.passable and info.reason == "too_narrow"
    assert info.opening_width_m <= truth.affordance["passage_width_m"] + 0.02


def test_a_leaf_and_its_wall_meeting_at_the_hinge_give_one_door() -> None:
    """Where a leaf meets its wall at the hinge, either line can be taken for the wall: the
    leaf's line, ending at the hinge, with the wall for its 'leaf', makes a second doorway
    there. The doorway seen between two jambs has the right wall, and no second one shares
    its jamb (the bench's 0.9 m door ajar 40°, from 0.3 m aside turned 15°, at 3 m)."""
    prepared, res = _bench_frame(120, 0.9, 40.0, 0.3, -15.0, 3.0)
    doors = _doors(prepared)
    assert len(doors) == 1, doors
    assert doors[0].door is not None and doors[0].door.state == "ajar"
    assert doors[0].base_position_m is not None
    assert np.linalg.norm(np.asarray(doors[0].base_position_m[:2]) - base_xy_of(res, "door")) < 0.1
