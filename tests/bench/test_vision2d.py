"""perception bench 2d --quick: runs end to end and writes its JSON (figures are not asserted)."""

from __future__ import annotations

import json
from pathlib import Path

from wheelchair_perception.bench import vision2d as bench


def test_quick_bench_writes_json(tmp_path: Path) -> None:
    docs = tmp_path / "docs"
    docs.mkdir()
    (docs / "RESULTS.md").write_text(
        "# Results\n\nkept\n\n<!-- BEGIN 2D -->\nold\n<!-- END 2D -->\ntail\n"
    )
    assert bench.main(["--out", str(tmp_path / "out"), "--quick", "--docs", str(docs)]) == 0
    res = json.loads((tmp_path / "out" / "results_2d.json").read_text())
    for key in (
        "k_sweep",
        "recognition",
        "curves",
        "corner_error",
        "timing_ms",
        "descriptors",
        "targets",
        "detector_variants",
        "bof_variants",
        "negatives",
    ):
        assert key in res
    assert set(res["curves"]) == {"pitch", "yaw", "beta", "sigma"}
    assert {"features", "quantization", "svm", "matching", "homography"} <= set(
        res["timing_ms"]["gated"]
    )
    assert (tmp_path / "out" / "results_2d_viewpoint.png").stat().st_size > 0
    text = (docs / "RESULTS.md").read_text()
    assert text.startswith("# Results\n\nkept\n") and text.endswith("<!-- END 2D -->\ntail\n")
    assert "old" not in text and "## 2D module" in text
