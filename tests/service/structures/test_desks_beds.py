"""Desks by their overhanging front edge, beds by their top: heights and clearances."""

from __future__ import annotations

import numpy as np
import pytest
from wheelchair_perception.service.structures import detect_structures

from .conftest import base_xy_of, render


@pytest.mark.parametrize("pedestal", [True, False])
@pytest.mark.parametrize("distance", [1.0, 2.0, 3.0])
def test_a_desk_is_found_with_its_knee_space(pedestal: bool, distance: float) -> None:
    prepared, res = render("desk", distance_m=distance, pedestal=pedestal)
    truth = res.object("desk")
    assert truth is not None
    desks = [d for d in detect_structures(prepared) if d.label == "desk"]
    assert len(desks) == 1, desks
    d = desks[0]
    assert d.desk is not None and d.source == "geometry"
    aff = truth.affordance
    assert d.desk.top_height_m == pytest.approx(aff["top_height_m"], abs=0.02)
    assert d.desk.knee_height_m == pytest.approx(aff["knee_height_m"], abs=0.02)
    assert d.desk.knee_width_m == pytest.approx(aff["knee_width_m"], abs=0.05)
    assert d.desk.knee_depth_m is not None
    assert d.desk.knee_depth_m == pytest.approx(aff["knee_depth_m"], abs=0.05)
    # 0.75 m between leg and pedestal is too narrow for a 0.9 m chair; 1.1 m is not.
    assert d.desk.dockable == (not pedestal)
    assert d.base_position_m is not None
    assert np.linalg.norm(np.asarray(d.base_position_m[:2]) - base_xy_of(res, "desk")) < 0.15
    assert d.size_m is not None and d.size_m[0] == pytest.approx(1.2, abs=0.05)
    # Its depth: from the top where seen, else a little past the back of the knee space (a
    # wall right behind it has samples at the top's height too: they are not the top).
    assert d.size_m[1] == pytest.approx(0.6, abs=0.04)


@pytest.mark.parametrize("cover", ["plain", "printed"])
@pytest.mark.parametrize("distance", [1.5, 3.0])
def test_a_bed_is_found_by_its_top_even_where_grazing_incidence_hides_it(
    cover: str, distance: float
) -> None:
    prepared, res = render("bed", distance_m=distance, against="none", cover=cover)
    truth = res.object("bed")
    assert truth is not None
    beds = [d for d in detect_structures(prepared) if d.label == "bed"]
    assert len(beds) == 1, beds
    b = beds[0]
    assert b.bed is not None and b.bed.top_height_m is not None
    assert b.bed.top_height_m == pytest.approx(truth.affordance["mattress_top_m"], abs=0.02)
    assert b.size_m is not None and 1.8 <= b.size_m[0] <= 2.2
    assert b.base_position_m is not None
    assert np.linalg.norm(np.asarray(b.base_position_m[:2]) - base_xy_of(res, "bed")) < 0.2
    # Seen from its foot, the floor along its sides is hidden by the bed itself: the free
    # side is not known (floor not seen is not free), never guessed.
    assert b.bed.free_side == "unknown" and not b.bed.accostable


@pytest.mark.parametrize("distance", [2.5, 3.0])
def test_a_high_bed_seen_only_by_its_foot_edge_is_completed_to_its_headboard(
    distance: float,
) -> None:
    """A 0.7 m mattress top is met at grazing incidence beyond ~2 m from a 1 m mount: no
    reading on it at all. Its foot's top edge is seen, and the missing readings behind it cut
    the top's plane up to the headboard."""
    prepared, res = render("bed", distance_m=distance, against="none", mattress_top_m=0.7)
    beds = [d for d in detect_structures(prepared) if d.label == "bed"]
    assert len(beds) == 1, beds
    b = beds[0]
    assert b.bed is not None and b.bed.top_height_m == pytest.approx(0.7, abs=0.02)
    assert b.size_m is not None and 1.85 <= b.size_m[0] <= 2.2
    assert b.base_position_m is not None
    assert np.linalg.norm(np.asarray(b.base_position_m[:2]) - base_xy_of(res, "bed")) < 0.2


def test_a_desk_running_out_of_the_image_says_its_knee_width_is_a_lower_bound() -> None:
    # A desk without a pedestal (1.10 m of knee room) 1.5 m ahead, the chair 0.6 m to the
    # left of its centre line: the desk's far end lies outside the 57° view.
    whole, _ = render("desk", distance_m=1.5, pedestal=False)
    cut, res = render("desk", distance_m=1.5, pose=(1.0, 0.6, 0.0), pedestal=False)
    (w,) = [d for d in detect_structures(whole) if d.label == "desk"]
    assert w.desk is not None and w.desk.knee_width_complete
    desks = [d for d in detect_structures(cut) if d.label == "desk"]
    assert len(desks) == 1, desks
    d = desks[0].desk
    assert d is not None and not d.knee_width_complete
    truth = res.object("desk")
    assert truth is not None and d.knee_width_m < truth.affordance["knee_width_m"] - 0.1
