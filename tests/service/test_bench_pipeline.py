"""The pipeline benchmark's bounded smoke version runs and writes its figures."""

from __future__ import annotations

import json
from pathlib import Path

from service.bench_pipeline import main


def test_bench_pipeline_quick(room_model: Path, room_recording: Path, tmp_path: Path) -> None:
    out = tmp_path / "bench"
    assert (
        main(
            [
                "--out",
                str(out),
                "--quick",
                "--model",
                str(room_model),
                "--recording",
                str(room_recording),
                "--log-level",
                "WARNING",
            ]
        )
        == 0
    )
    r = json.loads((out / "pipeline.json").read_text())
    assert r["ours"]["frames"] == 6 and r["thesis_baseline"]["frames"] == 6
    assert r["ours"]["stages"]["total"]["mean_ms"] > 0
    assert r["e2e_30hz"]["fps_out"] > 0 and r["e2e_fast"]["fps_out"] > 0
    assert r["capacity_ratio_vs_thesis"] > 0
    assert (out / "pipeline_stages.png").stat().st_size > 1000
