"""A 2D detection and a geometric one of the same structure are published as one."""

from __future__ import annotations

from wheelchair_perception.schemas.detections import Detection, DoorInfo
from wheelchair_perception.service.structures.fusion import fuse, one_per_object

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


def _boxed(
    label: str, x0: float, x1: float, z0: float, z1: float, y0: float = 0.0, y1: float = 0.9, **kw
) -> Detection:  # type: ignore[no-untyped-def]
    """A detection with an axis-aligned box: x and z (camera right, forward) ranges, y (down)
    from y0 (top) to y1 (bottom)."""
    bottom = [(x0, y1, z0), (x1, y1, z0), (x1, y1, z1), (x0, y1, z1)]
    top = [(x, y0, z) for x, _, z in bottom]
    c = ((x0 + x1) / 2, (y0 + y1) / 2, (z0 + z1) / 2)
    return Detection(
        label=label, score=kw.pop("score", 0.9), corners_px=QUAD, center_m=c,
        size_m=(x1 - x0, z1 - z0, y1 - y0), corners_m=bottom + top, **kw,
    )  # fmt: skip


def test_a_texture_matched_twice_on_one_object_is_published_once() -> None:
    # A tiled bed cover: the whole bed (fused with the geometry) and a second match whose box
    # is a part of the same bed.
    whole = _boxed("bed", -1.0, 1.0, 2.0, 2.9, source="both", inliers=30)
    part = _boxed("bed", -1.0, -0.2, 2.0, 2.8, inliers=45, score=0.98)
    assert one_per_object([part, whole]) == [whole]  # the fused one kept, order kept
    # Without geometry, the one with more inliers.
    a, b = _boxed("bed", -1.0, 1.0, 2.0, 2.9, inliers=30), part
    assert one_per_object([a, b]) == [b]


def test_two_objects_of_one_class_stay_two() -> None:
    left = _boxed("box", -0.6, -0.2, 2.0, 2.4)
    right = _boxed("box", 0.1, 0.5, 2.0, 2.4)  # side by side
    above = _boxed("box", -0.6, -0.2, 2.0, 2.4, y0=-0.5, y1=-0.1)  # stacked on `left`
    assert one_per_object([left, right, above]) == [left, right, above]


def test_other_labels_and_boxless_detections_are_kept() -> None:
    desk = _boxed("desk", -0.6, 0.6, 2.0, 2.6, y0=0.2, y1=0.9)
    box_on_desk = _boxed("box", -0.2, 0.2, 2.1, 2.4, y0=0.0, y1=0.3)
    no_box = Detection(label="desk", score=0.5, corners_px=QUAD)
    assert one_per_object([desk, box_on_desk, no_box]) == [desk, box_on_desk, no_box]


def test_two_partial_boxes_of_one_bed_are_one_object() -> None:
    # Measured on the look-around recording: each of two tiles of the bed's cover gave a box
    # of a part of the bed; their footprints share 49 % of the smaller one.
    def det(foot, top, bottom, **kw):  # type: ignore[no-untyped-def]
        corners = [(x, bottom, z) for x, z in foot] + [(x, top, z) for x, z in foot]
        return Detection(label="bed", score=0.98, corners_px=QUAD, corners_m=corners, **kw)

    a = det([(-0.55, 1.65), (0.7, 1.87), (0.55, 2.72), (-0.71, 2.5)], -0.35, 0.72, source="both")
    b = det([(-1.16, 1.54), (0.06, 1.75), (-0.1, 2.62), (-1.32, 2.41)], 0.06, 0.74)
    assert one_per_object([a, b]) == [a]
