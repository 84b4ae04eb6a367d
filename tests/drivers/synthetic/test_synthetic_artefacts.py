"""The Kinect artefacts beyond the original model: dark and specular holes, patches, flying
pixels, the registered shadow; rates on fixed seeds in bounded ranges."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from wheelchair_perception.bench.kinect_stats import measure
from wheelchair_perception.drivers.synthetic.clutter import clutter_scene
from wheelchair_perception.drivers.synthetic.noise import KinectNoise
from wheelchair_perception.drivers.synthetic.render import Renderer

OFF = KinectNoise(random_dropout_prob=0.0, edge_dropout_prob=0.0, lateral_sigma_px=0.0)


def _plane(z: float = 1.5, h: int = 120, w: int = 160) -> np.ndarray:
    return np.full((h, w), z, np.float32)


def test_dark_surfaces_lose_readings_with_the_set_probability() -> None:
    noise = dataclasses.replace(OFF, dark_albedo=0.2, dark_dropout_prob=0.7, dropout_blob_px=4.0)
    albedo = np.full((120, 160), 0.6, np.float32)
    albedo[:, :80] = 0.05
    d = noise.apply(_plane(), np.random.default_rng(1), albedo=albedo)
    dark_lost = float(np.mean(d[:, :80] == 0))
    assert 0.6 <= dark_lost <= 0.8
    assert np.all(d[:, 80:] > 0)
    # Holes come in patches: far fewer isolated holes than per-pixel dropout would give.
    holes = d[:, :80] == 0
    lone = (
        holes[1:-1, 1:-1]
        & ~holes[:-2, 1:-1]
        & ~holes[2:, 1:-1]
        & ~holes[1:-1, :-2]
        & ~holes[1:-1, 2:]
    )
    assert lone.mean() < 0.02


def test_specular_materials_lose_readings() -> None:
    noise = dataclasses.replace(OFF, specular_dropout_prob=0.5)
    spec = np.zeros((120, 160), bool)
    spec[60:] = True
    d = noise.apply(_plane(), np.random.default_rng(2), specular=spec)
    assert 0.45 <= float(np.mean(d[60:] == 0)) <= 0.55
    assert np.all(d[:60] > 0)


def test_flying_pixels_read_between_the_surfaces() -> None:
    z = _plane(2.0)
    z[:, :80] = 1.0
    noise = dataclasses.replace(OFF, flying_pixel_prob=1.0, projector_shadow=False)
    d = noise.apply(z, np.random.default_rng(3)).astype(np.float64) / 1000.0
    mid = (d > 1.05) & (d < 1.95)
    # The discontinuity band (3 px window) is columns 79-80: every pixel there flies.
    assert mid[:, 79:81].all() and not mid[:, :79].any() and not mid[:, 81:].any()


def test_registration_offset_splits_the_shadow() -> None:
    z = _plane(2.3)
    z[:, 60:100] = 1.1
    full = OFF.apply(z, np.random.default_rng(4))
    reg = dataclasses.replace(OFF, registration_offset_m=0.025).apply(z, np.random.default_rng(4))
    row_full, row_reg = full[60] == 0, reg[60] == 0
    # f b (1/1.1 - 1/2.3) = 580 * 0.075 * 0.474 = 20.6 px left of the near block in the IR
    # view; registered: 2/3 of it (13.8 px) on the left, 1/3 (6.9 px) on the right.
    assert 20 <= row_full[:60].sum() <= 22 and row_full[100:].sum() == 0
    assert 13 <= row_reg[:60].sum() <= 15 and 6 <= row_reg[100:].sum() <= 8
    assert row_reg[60:100].sum() == 0


def test_fitted_artefact_rates_on_a_clutter_frame() -> None:
    sc = clutter_scene("cabinet", 1.8, -15.0, seed=21)
    res = Renderer(sc, noise=KinectNoise.fitted_to_real(), seed=21).render((0.0, 0.0, 0.0))
    s = measure(res.depth, res.intrinsics.fx)
    assert 0.02 <= s["hole_fraction"] <= 0.25
    assert 0.1 <= s["edge_hole_fraction"] <= 0.6
    assert s["isolated_valid_fraction"] < 0.01 and s["isolated_hole_fraction"] < 0.01
    plain = Renderer(sc, noise=KinectNoise(), seed=21).render((0.0, 0.0, 0.0))
    p = measure(plain.depth, plain.intrinsics.fx)
    assert s["hole_fraction"] > 1.5 * p["hole_fraction"]  # dark and specular surfaces
    # Registered depth: holes on both sides of near surfaces about as often (as on the real
    # frames), each narrower than the IR camera's own shadow.
    fit, orig = s["shadow"], p["shadow"]
    hf = {k: v["holed_fraction"] for k, v in fit["sides"].items()}
    ho = {k: v["holed_fraction"] for k, v in orig["sides"].items()}
    assert abs(hf["left_of_near"] - hf["right_of_near"]) < 0.15
    assert orig["shadow_side"] == "left_of_near"
    assert ho["left_of_near"] > ho["right_of_near"]  # the projector shadow, one side
    assert 0.3 <= fit["ratio_median"] <= 0.85 * orig["ratio_median"]


@pytest.mark.parametrize("field", ["dark_albedo", "specular_dropout_prob", "flying_pixel_prob"])
def test_new_fields_default_off(field: str) -> None:
    assert getattr(KinectNoise(), field) == 0.0


def test_despeckle_removes_lone_pixels_and_keeps_thin_shadows() -> None:
    from wheelchair_perception.drivers.synthetic.noise import _despeckle

    drop = np.zeros((9, 12), bool)
    drop[4, 2] = True  # a lone hole
    drop[:, 8] = True  # a one-pixel-wide shadow line
    drop[0:3, 0:3] = True
    drop[1, 1] = False  # a lone reading inside a hole
    miss = np.zeros_like(drop)
    miss[4, 2] = True  # ... but nothing was hit there: it stays a hole
    out = _despeckle(drop, miss)
    assert out[4, 2] and out[:, 8].all() and out[0:3, 0:3].all()
    drop2 = drop.copy()
    out2 = _despeckle(drop2, np.zeros_like(drop))
    assert not out2[4, 2] and out2[1, 1] and out2[:, 8].all()
    assert out2.sum() == 9 + 9
