"""Extraction seeded by 2D evidence: the object its keypoints lie on, not what fills the quad."""

from __future__ import annotations

import numpy as np
import pytest
from wheelchair_perception.schemas.frames import CameraIntrinsics
from wheelchair_perception.service.vision3d.extraction import extract_object
from wheelchair_perception.service.vision3d.extraction_config import ExtractionConfig, Method
from wheelchair_perception.service.vision3d.locate import FrameArrays, LocateConfig, locate
from wheelchair_perception.service.vision3d.seeds import validate_seeds

from tests.service.vision3d.scenes import Box, Scene, desk_scene, quad_of, wall

SMALL = (0.4, 0.3, 0.3)


def _grown(quad: np.ndarray, f: float) -> np.ndarray:
    """The quad grown by `f` of its width (height) on each side: a training photo's margin."""
    (u0, v0), (u1, v1) = quad.min(axis=0), quad.max(axis=0)
    du, dv = f * (u1 - u0), f * (v1 - v0)
    u0, v0, u1, v1 = u0 - du, v0 - dv, u1 + du, v1 + dv
    return np.array([[u0, v0], [u1, v0], [u1, v1], [u0, v1]])


def _seeds_on(r, part: int, n: int = 60, seed: int = 0) -> np.ndarray:
    """Pixels where the ray meets box `part` first: what keypoints on its texture would be."""
    alone = Scene([r.scene.boxes[part]], floor=False)
    from tests.service.vision3d.scenes import render_depth

    z_part = render_depth(alone, r.intrinsics, r.mount)
    with np.errstate(invalid="ignore"):
        hit = np.isfinite(z_part) & (np.abs(z_part - r.depth_m) < 1e-3)
    vv, uu = np.nonzero(hit)
    rng = np.random.default_rng(seed)
    pick = rng.choice(vv.size, size=min(n, vv.size), replace=False)
    return np.stack([uu[pick], vv[pick]], axis=1).astype(np.float64)


def _shelf_scene() -> Scene:
    # A 0.4 m box 0.3 m in front of a 1.4 m wide, 1.8 m tall shelf unit, a wall behind both.
    box = Box((0.0, 2.0), SMALL, 20.0)
    shelf = Box((0.1, 2.6), (1.4, 0.4, 1.8), 0.0)
    return Scene([box, shelf, wall(3.4)])


@pytest.mark.parametrize("method", ["image", "open3d"])
def test_the_seeded_object_not_the_shelf_behind_it(render, method: Method) -> None:
    r = render(_shelf_scene(), noise=True, seed=11)
    quad = _grown(r.quad, 0.3)
    seeds = _seeds_on(r, 0)
    cfg = LocateConfig(extraction=ExtractionConfig(method=method))
    arrays = FrameArrays(r.depth_m, r.intrinsics, r.mount)
    [d] = locate(arrays, [{"label": "box", "corners_px": quad, "seeds_px": seeds}], config=cfg)
    assert d.size_m is not None, d.reason
    np.testing.assert_allclose(d.size_m, SMALL, atol=0.02)


def test_both_paths_take_the_same_object_from_the_same_seeds(render) -> None:
    r = render(_shelf_scene(), noise=True, seed=12)
    det = {"label": "box", "corners_px": _grown(r.quad, 0.3), "seeds_px": _seeds_on(r, 0)}
    arrays = FrameArrays(r.depth_m, r.intrinsics, r.mount)
    sizes = []
    for method in ("image", "open3d"):
        cfg = LocateConfig(extraction=ExtractionConfig(method=method))
        [d] = locate(arrays, [det], config=cfg)
        assert d.size_m is not None, (method, d.reason)
        sizes.append(d.size_m)
    np.testing.assert_allclose(sizes[0], sizes[1], atol=0.03)


def test_seeds_on_the_wall_behind_give_a_reason(render) -> None:
    # The wall is a background plane (it reaches beyond the quad): seeds on it are no object.
    r = render(_shelf_scene(), noise=True, seed=13)
    seeds = _seeds_on(r, 2)
    ex = extract_object(r.depth_m, r.intrinsics, _grown(r.quad, 0.3), mount=r.mount, seeds_px=seeds)
    assert not ex.ok and ex.reason == "too_few_seeds", (ex.reason, ex.detail)
    assert ex.n_points == 0


def test_a_desk_keeps_its_bare_legs(render) -> None:
    # Keypoints lie on the textured top only; the legs have none and stand under it.
    r = render(desk_scene(2.4, 25.0), noise=True, seed=14)
    seeds = _seeds_on(r, 0, n=40)
    arrays = FrameArrays(r.depth_m, r.intrinsics, r.mount)
    det = {"label": "desk", "corners_px": _grown(r.quad, 0.3), "seeds_px": seeds}
    [d] = locate(arrays, [det])
    assert d.size_m is not None, d.reason
    np.testing.assert_allclose(d.size_m, (1.2, 0.6, 0.75), atol=0.03)


def test_malformed_seeds() -> None:
    assert validate_seeds(None, 640, 480) is None
    assert validate_seeds([], 640, 480).shape == (0, 2)
    kept = validate_seeds([[10, 10], [float("nan"), 3], [700, 10], [-1, 5], [639, 479]], 640, 480)
    np.testing.assert_array_equal(kept, [[10, 10], [639, 479]])
    with pytest.raises(Exception, match="expected \\(N, 2\\)"):
        validate_seeds([[1, 2, 3]], 640, 480)
    with pytest.raises(Exception, match="not numbers"):
        validate_seeds([["a", "b"]], 640, 480)


def test_no_seed_on_valid_depth_is_a_reason(render) -> None:
    r = render(_shelf_scene(), noise=False)
    k: CameraIntrinsics = r.intrinsics
    sky = np.array([[k.width / 2, 2.0], [k.width / 2 + 5, 3.0]] * 4)  # above the wall: no hit
    depth = r.depth_m.copy()
    depth[:10] = np.nan
    ex = extract_object(depth, k, _grown(r.quad, 0.3), mount=r.mount, seeds_px=sky)
    assert not ex.ok and ex.reason == "too_few_seeds"
    assert "0 of 8 seeds" in (ex.detail or "")


def test_the_quad_margin_does_not_change_the_object(render) -> None:
    # The fixtures' quad is the object's own: the seeded path must not depend on its margin.
    r = render(_shelf_scene(), noise=True, seed=15)
    tight = quad_of(r.corners_level, r.intrinsics, r.mount)
    seeds = _seeds_on(r, 0)
    sizes = []
    for grow in (0.0, 0.3):
        ex = extract_object(
            r.depth_m, r.intrinsics, _grown(tight, grow), mount=r.mount, seeds_px=seeds
        )
        assert ex.ok, ex.detail
        sizes.append(ex.n_points)
    assert abs(sizes[0] - sizes[1]) <= 0.05 * sizes[0]
