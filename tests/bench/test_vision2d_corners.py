"""perception bench 2d --corners --quick: runs end to end, writes its JSON and its own block."""

from __future__ import annotations

import json
from pathlib import Path

from wheelchair_perception.bench import vision2d as bench


def test_quick_corner_bench_writes_json_and_its_block(tmp_path: Path) -> None:
    docs = tmp_path / "docs"
    docs.mkdir()
    (docs / "RESULTS.md").write_text("# Results\n\n<!-- BEGIN 2D -->\n2d\n<!-- END 2D -->\ntail\n")
    out = tmp_path / "out"
    assert bench.main(["--corners", "--out", str(out), "--quick", "--docs", str(docs)]) == 0
    res = json.loads((out / "results_2d_corners.json").read_text())
    assert set(res["sets"]) == {"recognition", "clean", "oblique"}
    for entry in res["sets"].values():
        assert set(entry["variants"]) == {"none", "lm", "lm+direct", "lm+ecc", "direct"}
        for r in entry["variants"].values():
            assert {"precision", "recall", "corner_error", "cpu_ms_per_detection"} <= set(r)
        # Refinement moves corners by at most 2 % of the diagonal: the same objects are found.
        recalls = {r["recall"] for r in entry["variants"].values()}
        assert len(recalls) == 1
    # The detector's own refinement is the one the bench applies.
    assert res["detector_check"]["frames"] > 0 and res["detector_check"]["same"]
    text = (docs / "RESULTS.md").read_text()
    assert text.startswith("# Results\n\n<!-- BEGIN 2D -->\n2d\n<!-- END 2D -->\n")
    assert "<!-- BEGIN 2D CORNERS -->" in text and text.endswith("<!-- END 2D CORNERS -->\ntail\n")
    assert "## 2D corners" in text
