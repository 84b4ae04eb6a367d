"""The structure detectors' cheaper computations give the numbers of the plain ones they replace
(issue 15's 15 ms budget: order statistics, bin indices, band-restricted masks, cached rays)."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from wheelchair_perception.schemas.frames import CameraMount
from wheelchair_perception.service.structures import cloud as cloud_mod
from wheelchair_perception.service.structures.cloud import LevelCloud
from wheelchair_perception.service.structures.desks import overhangs
from wheelchair_perception.service.structures.doorframes import bin_index
from wheelchair_perception.service.structures.doorways import _occupied
from wheelchair_perception.service.structures.order import median, percentile, percentiles
from wheelchair_perception.service.structures.surfaces import _horizontal_in, horizontal_mask
from wheelchair_perception.service.structures.walls import Wall, band_threshold_m, find_walls
from wheelchair_perception.service.vision3d.locate import PreparedFrame
from wheelchair_perception.service.vision3d.transforms import LevelFrame, kinect_sigma_z_m

from .conftest import real, render


def _frames() -> list[PreparedFrame]:
    return [
        render("bed", against="left", mattress_top_m=0.55, distance_m=2.0)[0],
        render("desk", pedestal=False, top_height_m=0.74, distance_m=2.0)[0],
        render("door", opening_width_m=0.9, open_angle_deg=40.0, distance_m=2.5)[0],
        real("objects_on_floor"),
    ]


def _cloud(prepared: PreparedFrame) -> LevelCloud:
    c = LevelCloud.from_depth(prepared.depth_m, prepared.intrinsics, prepared.level)
    assert c is not None
    return c


def test_percentiles_and_median_are_numpys() -> None:
    rng = np.random.default_rng(0)
    for i in range(400):
        v = rng.standard_normal(int(rng.integers(1, 2000))) * rng.choice([1e-3, 1.0, 50.0])
        if i % 5 == 0:
            v = np.round(v, 1)  # ties
        for qs in ((1, 99), (10, 50, 90), (2,), (98,), (5, 95), (0, 100)):
            assert percentiles(v, qs) == [float(x) for x in np.percentile(v, qs)]
        assert median(v) == float(np.median(v))
        assert percentile(v, 90) == float(np.percentile(v, 90))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        assert math.isnan(median(np.array([])))
        assert math.isnan(percentiles(np.array([1.0, np.nan]), (50,))[0])


def test_bin_index_is_digitize_and_occupancy_is_histogram() -> None:
    rng = np.random.default_rng(1)
    for i in range(500):
        t0 = rng.uniform(-3, 3)
        step = float(rng.choice([0.02, 0.0213, 0.05, 0.037]))
        edges = np.arange(t0, t0 + rng.uniform(0.05, 4) + step, step)
        v = rng.uniform(t0 - 1, edges[-1] + 1, int(rng.integers(20, 400)))
        v[:4] = edges[rng.integers(0, edges.size, 4)]  # exactly on edges
        v[4], v[5] = edges[0], edges[-1]
        v[6] = np.nextafter(edges[min(2, edges.size - 1)], -np.inf)
        if i % 4 == 0:
            v[7:10] = (np.nan, np.inf, -np.inf)
            np.testing.assert_array_equal(bin_index(v, edges), np.digitize(v, edges) - 1)
            continue
        np.testing.assert_array_equal(bin_index(v, edges), np.digitize(v, edges) - 1)
        np.testing.assert_array_equal(_occupied(v, edges), np.histogram(v, bins=edges)[0] > 0)


def _overhangs_reference(
    cloud: LevelCloud, heights_m: tuple[float, float], jump: float
) -> np.ndarray:
    """The whole-grid formulation `overhangs` replaced."""
    h, ok, rng = cloud.height, cloud.valid, cloud.range_m
    lo, hi = heights_m
    below_rng = np.full_like(rng, np.nan)
    below_h = np.full_like(rng, np.nan)
    for k in (2, 1):
        below_rng[:-k] = np.where(ok[k:], rng[k:], below_rng[:-k])
        below_h[:-k] = np.where(ok[k:], h[k:], below_h[:-k])
    with np.errstate(invalid="ignore"):
        out: np.ndarray = ok & (h >= lo) & (h <= hi) & (below_rng > rng + jump) & (below_h < h)
    return out


def test_band_restricted_masks_are_the_whole_grid_ones() -> None:
    for prepared in _frames():
        c = _cloud(prepared)
        for lo, hi in ((0.32, 0.78), (0.57, 0.98), (0.0, 2.0)):
            with np.errstate(invalid="ignore"):
                want = horizontal_mask(c) & (c.height >= lo) & (c.height <= hi)
            np.testing.assert_array_equal(_horizontal_in(c, lo, hi), want)
        for heights in ((0.55, 0.95), (0.23, 0.78)):
            got = overhangs(c, heights, 0.25)
            np.testing.assert_array_equal(got, _overhangs_reference(c, heights, 0.25))


def test_the_cloud_reuses_its_rays_per_pose_and_keeps_its_points() -> None:
    prepared = _frames()[0]
    a, b = _cloud(prepared), _cloud(prepared)
    assert a.rays is b.rays and not a.rays.flags.writeable  # one pose: one ray set
    k, lv = prepared.intrinsics, prepared.level
    u, v = np.arange(0, k.width, 4), np.arange(0, k.height, 2)
    ray = np.stack(
        np.broadcast_arrays(
            ((u - k.cx) / k.fx)[None, :], ((v - k.cy) / k.fy)[:, None], np.ones((1, 1))
        ),
        axis=-1,
    )
    np.testing.assert_array_equal(a.rays, ray @ lv.rotation.T)
    pts = a.points
    np.testing.assert_array_equal(pts[..., 0], a.gx)
    np.testing.assert_array_equal(pts[..., 2], a.gz)
    with np.errstate(invalid="ignore"):
        np.testing.assert_allclose(a.range_m, np.hypot(a.gx, a.gz), rtol=1e-15, atol=0)
    np.testing.assert_array_equal(a.valid, np.isfinite(a.depth))
    f = a.flat()
    np.testing.assert_array_equal(f.xz, a.ground[a.valid])
    np.testing.assert_array_equal(f.h, a.height[a.valid])
    # Each floor-fitted frame has its own rotation: the cache stays bounded.
    for tilt in range(cloud_mod._RAYS_MAX + 3):
        level = LevelFrame.from_mount(CameraMount(tilt_deg=float(tilt)))
        c = LevelCloud.from_depth(prepared.depth_m, k, level)
        assert c is not None
        np.testing.assert_array_equal(c.rays, ray @ level.rotation.T)
    assert len(cloud_mod._RAYS) <= cloud_mod._RAYS_MAX


def test_find_walls_takes_rows_or_component_arrays() -> None:
    f = _cloud(_frames()[2]).flat()
    band = (f.h > 0.25) & (f.h < 1.75) & (f.row % 4 == 0)
    by_rows = find_walls(f.xz[band], min_inliers=120)
    by_arrays = find_walls((f.x[band], f.z[band]), min_inliers=120)
    assert len(by_rows) >= 1 and len(by_rows) == len(by_arrays)
    for w, v in zip(by_rows, by_arrays, strict=True):
        np.testing.assert_array_equal(w.origin_xz, v.origin_xz)
        assert w.n_inliers == v.n_inliers and w.t_range == v.t_range


@pytest.mark.parametrize("index", [0, 2])
def test_coords_of_rows_and_of_arrays_agree(index: int) -> None:
    f = _cloud(_frames()[index]).flat()
    wall = find_walls((f.x, f.z), min_inliers=60)[0]
    t, d = wall.coords(f.xz)
    t2, d2 = wall.coords_xz(f.x, f.z)
    np.testing.assert_array_equal(t, t2)
    np.testing.assert_array_equal(d, d2)
    np.testing.assert_array_equal(wall.behind_xz(f.x, f.z), d)
    rel = f.xz - wall.origin_xz  # the (N, 2) formulation
    np.testing.assert_allclose(t, rel @ wall.along, rtol=0, atol=1e-12)
    np.testing.assert_allclose(d, -(rel @ wall.normal), rtol=0, atol=1e-12)
    np.testing.assert_allclose(
        wall.crossing_t_xz(f.x[:500], f.z[:500]),
        _crossing_reference(wall, f.xz[:500]),
        rtol=0,
        atol=1e-9,
    )


def _crossing_reference(wall: Wall, xz: np.ndarray) -> np.ndarray:
    denom = xz @ wall.normal
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (wall.origin_xz @ wall.normal) / denom
    t = (s[:, None] * xz - wall.origin_xz) @ wall.along
    out: np.ndarray = np.where(np.abs(denom) > 1e-9, t, np.nan)
    return out


def test_band_threshold_is_the_kinect_noise_formula() -> None:
    r = np.random.default_rng(2).uniform(0.0, 7.0, 5000)
    want = np.maximum(0.03, 2.5 * np.asarray(kinect_sigma_z_m(r)))
    np.testing.assert_array_equal(band_threshold_m(r), want)
    assert float(band_threshold_m(5.0)) == float(np.maximum(0.03, 2.5 * kinect_sigma_z_m(5.0)))
