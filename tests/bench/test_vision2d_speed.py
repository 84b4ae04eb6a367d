"""perception bench speed2d --quick: every variant measured on the same frames, JSON + table."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from wheelchair_perception.bench import cli
from wheelchair_perception.bench import vision2d_speed as speed
from wheelchair_perception.service.vision2d.features import FeatureConfig


def test_quick_speed_bench_writes_every_variant(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert cli.main(["speed2d", "--out", str(tmp_path), "--quick"]) == 0
    res = json.loads((tmp_path / "results_2d_speed.json").read_text())
    s = speed.settings(True)
    variants = speed.default_variants(s.max_features)
    rows = res["variants"]
    assert [r["name"] for r in rows] == [v.name for v in variants]
    frames = res["frames"]["test_renders"] + res["frames"]["negatives"]
    assert frames == len(s.labels) * s.test_per_class + s.negatives
    today = FeatureConfig(max_features=s.max_features).model_dump(mode="json")
    assert rows[0]["name"] == "today" and rows[0]["feature_config"] == today
    assert rows[0]["recall_points_vs_today"] == 0.0
    for v, r in zip(variants, rows, strict=True):
        assert r["frames_measured"] == frames, r["name"]
        # The variant's frame features differ from today's exactly where it says.
        changed = {k for k in today if r["feature_config"][k] != today[k]}
        assert changed == set(v.features), r["name"]
        for k, val in v.detector.items():
            assert r["detector"][k] == val
        ms = r["cpu_ms_mean"]
        assert ms["features"] > 0 and ms["total"] >= ms["features"]
        assert abs(ms["features"] + ms["bof"] + ms["verification"] - ms["total"]) < 1e-6
        assert r["objects"] == res["frames"]["test_renders"]
        assert 0 <= r["correct"] <= r["objects"]
        assert r["meets_target"] == (
            ms["total"] <= speed.TARGET_MS
            and (r["precision"] or 0.0) >= speed.TARGET_PRECISION
            and r["recall_points_vs_today"] >= -speed.TARGET_RECALL_POINTS
        )
    out = capsys.readouterr().out
    lines = [ln for ln in out.splitlines() if ln.startswith("| ")]
    assert len(lines) == len(rows) + 1  # the header, then one line per variant
    assert "results_2d_speed.json" in out


def test_speed_bench_without_out_is_one_line_error(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        cli.main(["speed2d", "--quick"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("perception bench speed2d: error:")
    assert "--out" in err[0]
