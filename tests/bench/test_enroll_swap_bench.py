"""``perception bench enroll --swap --quick``: the swap's figures are measured, written and
consistent (real serve, real control key, 30 Hz replay; the figures themselves depend on the
machine's load and are not asserted against the targets here)."""

from __future__ import annotations

import json
from pathlib import Path

from wheelchair_perception.bench.cli import main as bench_main


def test_quick_swap_bench_writes_consistent_figures(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    assert bench_main(["enroll", "--swap", "--quick", "--out", str(tmp_path)]) == 0
    doc = json.loads((tmp_path / "enroll_swap.json").read_text())
    swap = doc["swap"]
    assert swap["reply"]["ok"] and swap["reply"]["error"] is None
    assert swap["reply"]["model_id"].startswith("enrolled@")
    # Published in order through the swap: ordering is guaranteed, whatever the load.
    assert swap["out_of_order"] == 0
    # The base model cannot name a class it does not know; the enrolled one found it after.
    assert swap["new_class_before_switch"] == 0
    assert swap["first_detection_s"] is not None and swap["first_detection_s"] >= 0
    assert sum(swap["missing_by_phase"].values()) == swap["seq_missing"]
    for run in ("swap", "baseline", "baseline_enrolled"):
        r = doc[run]
        assert r["published"] > 0 and r["frames_in"] > 0, run
    assert doc["baseline"]["window_s"] >= swap["window_s"] - 1.0
    assert set(doc["targets"]) == {"no_extra_loss", "first_detection_within_1s"}
    out = capsys.readouterr().out
    assert "first 'cabinet' detection after the switch" in out and "wrote" in out
