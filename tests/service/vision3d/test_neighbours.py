"""A horizontal surface's role: the object's support, its own top, or a neighbour's top."""

from __future__ import annotations

import numpy as np
from wheelchair_perception.service.vision3d.extraction_config import ExtractionConfig
from wheelchair_perception.service.vision3d.neighbours import neighbour_mask, outline_of, top_role

CFG = ExtractionConfig()


def _square(x0: float, z0: float, side: float, n: int = 20) -> np.ndarray:
    a = np.linspace(0.0, side, n)
    xx, zz = np.meshgrid(x0 + a, z0 + a)
    return np.stack([xx.ravel(), zz.ravel()], axis=1)


def test_an_object_over_the_surface_makes_it_its_support() -> None:
    table = _square(0.0, 1.0, 0.8)
    mug = _square(0.35, 1.35, 0.08, 5)  # in the middle of the table, seen from above
    role, outline = top_role(table, 0.75, mug, CFG)
    assert role == "support" and outline is not None


def test_an_object_beside_the_surface_makes_it_a_neighbours_top() -> None:
    box_top = _square(0.30, 1.0, 0.2)
    lid = _square(-0.40, 1.0, 0.3, 10)  # left of the box
    role, outline = top_role(box_top, 0.09, lid, CFG)
    assert role == "neighbour" and outline is not None
    # The neighbour: its top and what stands under its outline up to its height; the lid's
    # points, lower or higher, beside it, stay.
    pts = np.vstack([box_top, [[0.40, 1.21]], lid[:3]])
    up = np.concatenate([np.full(len(box_top), 0.09), [0.04], [0.05, 0.10, 0.20]])
    gone = neighbour_mask(pts, up, outline, 0.09, CFG.distance_threshold)
    assert gone[: len(box_top)].all() and gone[len(box_top)]  # the top and its front face
    assert not gone[len(box_top) + 1 :].any()


def test_seeds_decide_where_they_are_given() -> None:
    box_top = _square(0.30, 1.0, 0.2)
    # Everything above the surface is over it, but the seeds above it stand beside it.
    above = _square(0.32, 1.02, 0.1, 5)
    seeds_g = np.array([[-0.2, 1.1], [-0.15, 1.1], [-0.1, 1.05], [-0.2, 1.0], [0.35, 1.1]])
    seeds_up = np.array([0.20, 0.18, 0.15, 0.14, 0.04])  # min_seeds (4) above it, beside it
    role, _ = top_role(box_top, 0.09, above, CFG, seeds_up, seeds_g)
    assert role == "neighbour"
    # Seeds below the surface with too few above it: the object's own top (a desk's drawers).
    role, _ = top_role(box_top, 0.09, above, CFG, np.full(5, 0.05), seeds_g)
    assert role == "own"
    # Seeds above it and over it: its support.
    role, _ = top_role(box_top, 0.09, above, CFG, np.full(4, 0.2), _square(0.35, 1.05, 0.1, 2))
    assert role == "support"


def test_outline_of_too_few_points_is_none_and_covers_ignores_nan() -> None:
    assert outline_of(np.zeros((2, 2)), 0.02) is None
    outline = outline_of(_square(0.0, 0.0, 0.1), 0.02)
    assert outline is not None
    hit = outline.covers(np.array([[0.05, 0.05], [np.nan, 0.0], [0.5, 0.5], [0.115, 0.05]]))
    assert hit.tolist() == [True, False, False, True]
