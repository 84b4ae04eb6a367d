"""The pipeline benchmark's bounded smoke version runs and writes its figures."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from wheelchair_perception.bench.pipeline import main


@pytest.fixture(scope="module")
def truth_recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A short room tour with ground truth (groundtruth.json), as the benchmark's default."""
    from wheelchair_perception.drivers.synthetic import write_recording

    return write_recording(
        tmp_path_factory.mktemp("rec") / "tour", "room", "room_tour", seed=0, frames=24
    )


@pytest.fixture(scope="module")
def look_recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The chair looking around: the bed turns into view from frame 45 on."""
    from wheelchair_perception.drivers.synthetic import write_recording

    return write_recording(
        tmp_path_factory.mktemp("rec") / "look", "room", "look_around", seed=0, frames=90
    )


def test_bench_pipeline_quick(
    room_model: Path, truth_recording: Path, look_recording: Path, tmp_path: Path
) -> None:
    out = tmp_path / "bench"
    argv = ["--out", str(out), "--quick", "--model", str(room_model)]
    argv += ["--recording", str(truth_recording), "--log-level", "WARNING"]
    argv += ["--look-recording", str(look_recording)]
    assert main(argv) == 0
    r = json.loads((out / "pipeline.json").read_text())
    assert r["ours"]["frames"] == 6 and r["thesis_baseline"]["frames"] == 6
    assert r["ours"]["stages"]["total"]["mean_ms"] > 0
    assert r["tracked"]["stages"]["2d.track"]["mean_ms"] > 0
    ((n, run),) = r["e2e_30hz"].items()
    assert run["fps_out"] > 0 and r["e2e_fast"]["fps_out"] > 0
    assert run["out_of_order"] == 0 and run["received_sets"] > 0
    assert r["capacity_ratio_vs_thesis"] > 0
    fd = r["first_detection"]
    assert fd["recording"] == str(look_recording) and fd["run"]["received_sets"] > 0
    assert fd["entries"] >= 1  # 4 s of a 3 s loop: the bed turns into view at least once
    acc = r["accuracy"][n]
    assert 0 < acc["frames"] <= 6
    assert acc["slow"]["frames"] == acc["frames"] and acc["fast"]["frames"] >= acc["frames"]
    assert acc["slow"]["in_view"] > 0  # the tour sees the door and the desk
    for png in ("pipeline_stages.png", "pipeline_latency.png"):
        assert (out / png).stat().st_size > 1000
