"""bench.kinect_stats on hand-made depth images with known holes, shadows and speckle."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from wheelchair_perception.bench.kinect_report import (
    compare,
    markdown,
    shadow_plot,
    write_results_md,
)
from wheelchair_perception.bench.kinect_stats import StatsConfig, edge_map, field_of_view, measure


def _block_with_shadow() -> np.ndarray:
    """A 0.5 m block in front of a 1 m wall, a 5 px shadow right of it, two stray holes."""
    z = np.full((20, 40), 1000, np.uint16)
    z[5:15, 10:20] = 500
    z[5:15, 20:25] = 0  # the shadow: right of the near block
    z[2, 35] = 0  # an isolated hole far from any edge
    z[9, 12] = 0  # an isolated hole inside the block, within 3 px of its left edge
    return z


def _expected_edges() -> np.ndarray:
    e = np.zeros((20, 40), bool)
    e[5:15, 9:11] = True  # left side of the block: 1 m -> 0.5 m, no hole between
    e[5:15, 19:26] = True  # right side: block, 5 shadow holes, wall
    e[4:6, 10:20] = True  # top: wall above -> block
    e[14:16, 10:20] = True  # bottom
    return e


def test_edge_map_marks_jumps_and_the_holes_between() -> None:
    z = _block_with_shadow().astype(np.float64) / 1000.0
    assert np.array_equal(edge_map(z), _expected_edges())


def test_block_with_shadow_exact_values() -> None:
    s = measure(_block_with_shadow(), fx_px=100.0)
    band = _expected_edges().copy()
    band = np.array(
        [[band[max(0, r - 3) : r + 4, max(0, c - 3) : c + 4].any() for c in range(40)]
         for r in range(20)]
    )  # fmt: skip
    n_band = int(band.sum())
    assert s["fov_fraction"] == 1.0
    assert s["hole_fraction"] == pytest.approx(52 / 800)
    assert s["edge_band_fraction"] == pytest.approx(n_band / 800)
    assert s["edge_hole_fraction"] == pytest.approx(51 / n_band)
    assert s["hole_fraction_off_edges"] == pytest.approx(1 / (800 - n_band))
    assert s["isolated_hole_fraction"] == pytest.approx(1 / n_band)
    assert s["isolated_valid_fraction"] == 0.0
    assert s["flying_pixel_fraction"] == 0.0
    sh = s["shadow"]
    assert sh["shadow_side"] == "right_of_near"
    assert sh["sides"]["right_of_near"] == {"n_jumps": 10, "n_with_holes": 10,
                                            "holed_fraction": 1.0}  # fmt: skip
    assert sh["sides"]["left_of_near"]["n_jumps"] == 10
    assert sh["sides"]["left_of_near"]["holed_fraction"] == 0.0
    # Theory: f b (1/z_near - 1/z_far) = 100 * 0.075 * (2 - 1) = 7.5 px; measured 5 px.
    assert sh["n_runs"] == 10 and sh["width_px_median"] == 5.0
    assert sh["ratio_median"] == pytest.approx(5 / 7.5)
    band_04 = sh["by_z_near"][0]
    assert band_04["n"] == 10 and band_04["theory_px_median"] == pytest.approx(7.5)
    jump_6_12 = sh["by_jump"][2]  # theory 7.5 px: the 6-12 px band
    assert jump_6_12["n"] == 10 and jump_6_12["width_px_median"] == 5.0
    assert sh["runs"]["width_px"] == [5] * 10 and sh["runs"]["theory_px"] == [7.5] * 10


def test_shadow_on_the_left_side_is_found() -> None:
    z = _block_with_shadow()[:, ::-1].copy()
    sh = measure(z, fx_px=100.0)["shadow"]
    assert sh["shadow_side"] == "left_of_near"
    assert sh["sides"]["left_of_near"]["holed_fraction"] == 1.0


def test_flying_pixels_and_isolated_readings() -> None:
    z = np.full((9, 11), 1000, np.uint16)
    z[:, 5] = 750  # a reading half way across the jump: a flying pixel in every row
    z[:, 6:] = 500
    s = measure(z, fx_px=525.0)
    # Edges: columns 4-6 (both jumps); the band spans columns 1-9: 81 pixels.
    assert s["edge_band_fraction"] == pytest.approx(81 / 99)
    assert s["flying_pixel_fraction"] == pytest.approx(9 / 81)
    assert s["shadow"]["sides"]["left_of_near"]["n_jumps"] == 18
    assert s["shadow"]["n_runs"] == 0 and s["shadow"]["ratio_median"] is None
    y = np.zeros((9, 11), np.uint16)
    y[:, :5] = 1000
    y[:, 9:] = 500
    y[4, 6] = 600  # a lone reading in the hole run between the two surfaces
    # Edges span columns 4-9, the band columns 1-10 (90 pixels): one isolated reading.
    assert measure(y, fx_px=525.0)["isolated_valid_fraction"] == pytest.approx(1 / 90)


def test_field_of_view_drops_empty_margins() -> None:
    z = np.full((20, 30), 1000, np.uint16)
    z[:, :4] = 0  # registration margin
    z[18:, :] = 0
    fov = field_of_view(z > 0)
    assert fov.sum() == 18 * 26 and not fov[:, :4].any() and not fov[18:].any()
    assert measure(z, fx_px=525.0)["hole_fraction"] == 0.0


@pytest.mark.parametrize(
    "bad", [np.zeros((4, 4), np.uint16), np.ones((4, 4), np.float32), np.ones(5, np.uint16)]
)
def test_bad_input_is_a_clear_error(bad: np.ndarray) -> None:
    with pytest.raises(ValueError, match="depth"):
        measure(bad, fx_px=525.0)


def test_jump_threshold_scales_with_depth_squared() -> None:
    # 10 cm at 1 m is an edge (threshold 5 cm); 10 cm at 2 m is not (threshold 20 cm).
    z = np.full((5, 10), 1.0)
    z[:, 5:] = 1.1
    assert edge_map(z).any()
    assert not edge_map(z + 1.0).any()
    assert edge_map(z + 1.0, StatsConfig(jump_m_per_m2=0.02)).any()


def test_markdown_section_replaces_only_its_markers(tmp_path: Path) -> None:
    frames = {
        "real_a": {"source": "real", "sensor": "kinect", "kind": "real kinect",
                   **measure(_block_with_shadow(), 100.0)},
        "syn_a": {"source": "synthetic_fitted", "sensor": "kinect", "kind": "syn floor",
                  **measure(_block_with_shadow(), 100.0)},
    }  # fmt: skip
    data = {"command": "x", "frames": frames, "comparison": compare(frames)}
    json.dumps(data)  # JSON-ready
    assert data["comparison"]["hole_fraction"]["synthetic_fitted_ratio"] == pytest.approx(1.0)
    md = tmp_path / "RESULTS.md"
    md.write_text("# R\n\nkeep\n")
    write_results_md(markdown(data), md)
    write_results_md(markdown(data), md)
    text = md.read_text()
    assert text.count("## Kinect artefacts: real and synthetic") == 1 and "keep" in text
    row = next(r for r in text.splitlines() if r.startswith("| real_a (real kinect) |"))
    assert "| right | 100 | 0 | 0.67 |" in row
    assert "| syn_a | 5 / 7.5 (10) | – | – | – |" in text
    assert "| syn_a | – | – | 5 / 7.5 (10) | – |" in text  # by jump size
    assert shadow_plot(frames, tmp_path).exists()


def test_cli_bad_real_frame_is_one_line_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import cv2
    from wheelchair_perception.bench.kinect_stats import main

    frame = tmp_path / "real" / "x"
    frame.mkdir(parents=True)
    cv2.imwrite(str(frame / "depth.png"), np.zeros((4, 4), np.uint8))
    (frame / "intrinsics.json").write_text('{"fx": 525}')
    assert main(["--real", str(tmp_path / "real"), "--out", str(tmp_path / "o"), "--quick"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("perception bench kinect: error:"), err
    assert "depth.png" in err[0] and "16-bit" in err[0]
