"""A 2D detection and a geometric one of the same structure are published as one."""

from __future__ import annotations

from wheelchair_perception.schemas.detections import Detection, DoorInfo
from wheelchair_perception.service.structures.fusion import fuse

QUAD = [(100.0, 100.0), (200.0, 100.0), (200.0, 300.0), (100.0, 300.0)]


def _geo(label: str, x: float, z: float) -> Detection:
    return Detection(
        label=label,
        score=0.7,
        source="geometry",
        corners_px=QUAD,
        center_m=(x, 0.0, z),
        size_m=(1.0, 0.14, 2.05),
        distance_m=z,
        door=DoorInfo(opening_width_m=0.86, required_width_m=1.0, passable=False, state="open")
        if label == "door"
        else None,
    )


def _app(label: str, x: float | None, z: float | None, **kw) -> Detection:  # type: ignore[no-untyped-def]
    center = None if x is None or z is None else (x, 0.3, z)
    size = None if center is None else (0.95, 0.1, 2.0)
    return Detection(
        id=7, label=label, score=0.95, corners_px=QUAD, center_m=center, size_m=size, **kw
    )


def test_the_same_door_becomes_one_detection_named_by_2d_and_measured_by_geometry() -> None:
    out = fuse([_app("door", 0.1, 3.1, inliers=40)], [_geo("door", 0.0, 3.0)])
    assert len(out) == 1
    d = out[0]
    assert d.source == "both" and d.label == "door" and d.id == 7 and d.score == 0.95
    assert d.inliers == 40
    assert d.center_m == (0.1, 0.3, 3.1)  # its own box kept (a class's box convention)
    assert d.door is not None and d.door.state == "open"  # the geometry's affordance


def test_an_instance_label_maps_to_its_kind() -> None:
    out = fuse([_app("my_desk", 0.0, 2.0)], [_geo("desk", 0.05, 2.1)], kinds={"my_desk": "desk"})
    assert [(d.label, d.source) for d in out] == [("my_desk", "both")]


def test_a_2d_detection_without_a_box_is_matched_by_its_image_rectangle() -> None:
    out = fuse([_app("door", None, None, reason="too_few_seeds")], [_geo("door", 0.0, 3.0)])
    assert [(d.source, d.reason) for d in out] == [("both", None)]
    assert out[0].center_m == (0.0, 0.0, 3.0)  # no box of its own: the geometry's


def test_different_places_or_kinds_stay_apart() -> None:
    out = fuse(
        [_app("door", 2.0, 3.0), _app("cabinet", 0.0, 3.0)],
        [_geo("door", -1.0, 3.0), _geo("desk", 0.0, 3.0)],
    )
    assert [(d.label, d.source) for d in out] == [
        ("door", "appearance"),
        ("cabinet", "appearance"),
        ("door", "geometry"),
        ("desk", "geometry"),
    ]
