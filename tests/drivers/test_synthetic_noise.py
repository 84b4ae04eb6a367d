"""Kinect v1 noise model: axial std against the Nguyen model, range limits, dropout, colour."""

from __future__ import annotations

import numpy as np
import pytest
from wheelchair_perception.drivers.synthetic.noise import ColorEffects, KinectNoise
from wheelchair_perception.drivers.synthetic.render import Renderer
from wheelchair_perception.drivers.synthetic.scene import build_scene
from wheelchair_perception.drivers.synthetic.single import single_object_scene
from wheelchair_perception.schemas.frames import CameraMount

LEVEL = CameraMount(tilt_deg=0.0)  # optical axis perpendicular to the flat wall


def _wall_error(distance_m: float, frames: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Noisy minus clean depth over the central 200 x 200 pixels of a flat wall, metres."""
    r = Renderer(build_scene("flat_wall", distance_m=distance_m), mount=LEVEL, seed=11)
    errs, clean = [], []
    for k in range(frames):
        res = r.render((0.0, 0.0, 0.0), frame_index=k)
        d = res.depth[140:340, 220:420].astype(np.float64) / 1000.0
        c = res.depth_clean_m[140:340, 220:420].astype(np.float64)
        ok = d > 0
        errs.append((d - c)[ok])
        clean.append(c[ok])
    return np.concatenate(errs), np.concatenate(clean)


def test_axial_noise_matches_model(capsys: pytest.CaptureFixture[str]) -> None:
    model = KinectNoise()
    rows = []
    for z in (1.0, 2.0, 3.0, 4.0):
        err, _ = _wall_error(z)
        assert err.size > 50_000
        sigma_model = float(model.sigma_z(z))
        sigma = float(err.std())
        rows.append((z, sigma_model, sigma, sigma / sigma_model, float(err.mean())))
    with capsys.disabled():
        print("\n  z [m]  model sigma [mm]  measured sigma [mm]  ratio  mean error [mm]")
        for z, sm, s, ratio, mean in rows:
            line = f"  {z:4.1f}   {sm * 1e3:14.2f}   {s * 1e3:17.2f}   {ratio:5.3f}"
            print(f"{line}   {mean * 1e3:+13.2f}")
    for z, _sm, _s, ratio, mean in rows:
        assert 0.8 <= ratio <= 1.2, f"z={z}: measured/model = {ratio:.3f}"
        assert abs(mean) < 0.5 * model.sigma_z(z)


def test_depth_is_quantized_in_disparity() -> None:
    err, clean = _wall_error(3.0, frames=1)
    depth_mm = np.unique(np.round((err + clean) * 1000).astype(int))
    # 1/8-pixel disparity steps are ~2.6 cm apart at 3 m: only a few dozen distinct readings.
    assert len(depth_mm) < 40
    assert np.median(np.diff(depth_mm)) > 15


@pytest.mark.parametrize(
    ("distance_m", "expect"), [(0.45, False), (0.7, True), (4.3, True), (4.7, False)]
)
def test_range_limits(distance_m: float, expect: bool) -> None:
    r = Renderer(build_scene("flat_wall", distance_m=distance_m), mount=LEVEL)
    depth = r.render((0.0, 0.0, 0.0)).depth[200:280, 280:360]
    valid = np.count_nonzero(depth) / depth.size
    assert (valid > 0.9) if expect else (valid == 0.0)
    if expect:
        d = depth[depth > 0] / 1000.0
        assert d.min() >= 0.5 and d.max() <= 4.5


def test_dropout_at_discontinuities_and_projector_shadow() -> None:
    scene = single_object_scene("box", distance_m=1.2, yaw_deg=0.0)
    res = Renderer(scene, seed=2).render((0.0, 0.0, 0.0))
    ids, depth = res.instance_ids, res.depth
    obj = ids == 1
    # Pixels inside the object and at least 4 px from its outline.
    interior = obj.copy()
    for axis in (0, 1):
        for s in (-4, 4):
            interior &= np.roll(obj, s, axis=axis)
    edge = obj & ~interior
    interior_drop = np.mean(depth[interior] == 0)
    assert interior_drop < 0.02
    # The outline (silhouette against the far background) loses many readings.
    outline = obj & ~(
        np.roll(obj, 1, 0) & np.roll(obj, -1, 0) & np.roll(obj, 1, 1) & np.roll(obj, -1, 1)
    )
    assert np.mean(depth[outline] == 0) > 0.2
    assert np.mean(depth[edge] == 0) > interior_drop
    # Projector shadow: background just left of the object has no reading, right of it does.
    rows = np.nonzero(obj.any(axis=1))[0]
    mid = rows[len(rows) // 2]
    cols = np.nonzero(obj[mid])[0]
    left = depth[mid - 5 : mid + 5, cols.min() - 8 : cols.min() - 3]
    right = depth[mid - 5 : mid + 5, cols.max() + 3 : cols.max() + 8]
    assert np.mean(left == 0) > 0.8
    assert np.mean(right == 0) < 0.2


def test_noise_off_gives_exact_millimetres() -> None:
    r = Renderer(build_scene("flat_wall", distance_m=2.0), mount=LEVEL, noise=None)
    res = r.render((0.0, 0.0, 0.0))
    assert np.array_equal(res.depth, np.rint(res.depth_clean_m * 1000).astype(np.uint16))


def test_color_effects() -> None:
    rng = np.random.default_rng(0)
    img = (np.indices((120, 160)).sum(0) % 2 * 150 + 50).astype(np.uint8)[:, :, None].repeat(3, 2)
    bright = ColorEffects(illumination_beta=0.8, noise_sigma_dn=0).apply(img, rng)
    dark = ColorEffects(illumination_beta=-0.8, noise_sigma_dn=0).apply(img, rng)
    assert bright.mean() > img.mean() + 20 and dark.mean() < img.mean() - 20
    blur = ColorEffects(blur_sigma_px=2.0, noise_sigma_dn=0).apply(img, rng)
    assert blur.std() < 0.3 * img.std()
    noisy = ColorEffects(noise_sigma_dn=4.0).apply(np.full_like(img, 128), rng)
    assert noisy.std() == pytest.approx(4.0, rel=0.1)
    with pytest.raises(ValueError):
        ColorEffects(illumination_beta=2.0)
