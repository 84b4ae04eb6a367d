"""bench.tracked_seeds: the tracker's seeds in clutter, generic corners against carried inliers."""

from __future__ import annotations

import json
from pathlib import Path

from wheelchair_perception.bench.tracked_seeds import main


def test_tracked_seeds_quick(tmp_path: Path, capsys) -> None:
    assert main(["--cases", "quick", "--frames", "4", "--lag", "2", "--out", str(tmp_path)]) == 0
    assert "inliers|all" in capsys.readouterr().out
    data = json.loads((tmp_path / "tracked_seeds.json").read_text())
    s = data["summary"]
    # Two cases, frames 2-3 of each, three inputs.
    assert len(data["rows"]) == 2 * 2 * 3 and s["inliers|all"]["tracked"] == 4
    # The carried inliers stay on the object; the generic corners take the quad's margin.
    assert s["inliers|all"]["off_object"]["max"] < 0.02
    assert s["generic|all"]["off_object"]["median"] > 0.2
    assert s["inliers|all"]["seeds"]["min"] >= 50
    assert s["inliers|all"]["boxes"] == 4
