"""``perception bench enroll --quick``: the figures are computed, written and consistent."""

from __future__ import annotations

import json
from pathlib import Path

from wheelchair_perception.bench.cli import main as bench_main
from wheelchair_perception.bench.enroll import BEGIN, END


def test_quick_bench_writes_json_and_results_block(tmp_path: Path) -> None:
    md = tmp_path / "RESULTS.md"
    md.write_text("# Results\n\nkept text\n")
    out = tmp_path / "o"
    assert bench_main(["enroll", "--quick", "--out", str(out), "--results-md", str(md)]) == 0
    doc = json.loads((out / "enroll.json").read_text())
    new = doc["new_class"]
    # Every test view is either recognized or missed, and the counts add up.
    assert new["tp"] + new["fn"] == new["test_views"] > 0
    assert 0.0 <= new["recall"] <= 1.0
    assert doc["enroll"]["views"] >= 2
    assert doc["enroll"]["classes"] == sorted([*doc["base_classes"], "cabinet"])
    assert doc["enroll"]["seconds_one_core"] > 0
    # The other classes were scored before and after, on the same images.
    assert set(doc["base_before"]) == set(doc["base_classes"])
    for c, t in doc["base_before"].items():
        a = doc["base_after"][c]
        assert t["tp"] + t["fn"] == a["tp"] + a["fn"]
    # The variants: masks searched in the quad only, every SVM refitted; the reference's misses.
    for key in ("new_class_quad_corners", "new_class_mask_in_quad"):
        assert doc[key]["tp"] + doc[key]["fn"] == new["test_views"]
    refit = doc["refit_all"]
    assert refit["new_class"]["tp"] + refit["new_class"]["fn"] == new["test_views"]
    assert set(refit["base_after"]) == set(doc["base_classes"])
    misses = doc["truth_box_misses"]
    assert 0 <= misses["views"] <= new["test_views"] and len(misses["by_side"]) == 3
    assert len(doc["per_view"]) == new["test_views"]
    assert 0 <= new["prior_within_2cm"] <= new["prior_used"] <= new["tp"]
    # The enrolled size is recorded, and the boxes are scored with it and without it.
    size = doc["enroll"]["size_lwh_m"]
    assert size is not None and len(size) == 3 and size[0] >= size[1] > 0
    assert 0.0 <= new["measured_size_within_2cm"] <= 1.0
    text = md.read_text()
    assert "kept text" in text and BEGIN in text and END in text
    assert "Enrolment from a synthetic pass" in text
