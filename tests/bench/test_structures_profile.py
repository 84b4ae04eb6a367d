"""perception bench structures: the per-stage CPU breakdown of the detectors (issue 15)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip(
    "wheelchair_perception.drivers.synthetic.render", reason="drivers.synthetic is not importable"
)

from wheelchair_perception.bench import structures as sb
from wheelchair_perception.bench import structures_profile as sp
from wheelchair_perception.service.structures import detect_structures
from wheelchair_perception.service.structures.stages import STAGES


def test_stage_summary_and_table() -> None:
    rows: list[dict[str, Any]] = [
        {"kind": None, "stage_cpu_ms": {k: float(i + 1) for k in sp.ROWS}} for i in range(20)
    ]
    rows.append({"kind": "real", "stage_cpu_ms": {k: 1000.0 for k in sp.ROWS}})  # left out
    rows.append({"kind": None})  # a frame without a breakdown (another detector)
    s = sp.stage_summary(rows)
    assert list(s) == list(sp.ROWS)
    assert s["walls"]["n"] == 20 and s["walls"]["median"] == pytest.approx(10.5)
    assert s["walls"]["p95"] == pytest.approx(19.05) and s["walls"]["mean"] == pytest.approx(10.5)
    assert s["total"]["share"] == pytest.approx(1.0)
    table = sp.stage_table(s)
    assert table.splitlines()[0].startswith("| stage (thread CPU, one core) | median ms")
    assert "| doorframes | 10.50 | 19.05 | 10.50 | 100% |" in table
    assert sp.stage_summary([{"kind": None}]) == {} and sp.stage_table({}) == ""


def test_the_real_detector_reports_its_stages(tmp_path: Path) -> None:
    frames = list(sb.bench_frames(sb.structure_sets(True, ["door"]), real=None))[:2]
    det = sb.real_detector()
    assert isinstance(det, sp.ProfiledDetector)
    # The same detections as detect_structures itself.
    fr = frames[0]
    got = det(fr.prepared, fr.truth)
    want = detect_structures(fr.prepared, chair=sb.CHAIR)
    assert [d.model_dump() for d in got] == [d.model_dump() for d in want]
    ms = det.last_stages_ms
    assert ms is not None and list(ms) == list(sp.ROWS)
    assert all(v >= 0 for v in ms.values())
    assert sum(ms[k] for k in (*STAGES, "fusion", "other")) == pytest.approx(ms["total"])

    md = tmp_path / "RESULTS.md"
    md.write_text("# R\n\n<!-- BEGIN 3D CLUTTER -->\nc\n<!-- END 3D CLUTTER -->\n")
    sb.run_bench(tmp_path / "out", quick=True, detector=det, frames=frames, results_md=md)
    data = json.loads((tmp_path / "out" / "bench_structures.json").read_text())
    assert all(list(r["stage_cpu_ms"]) == list(sp.ROWS) for r in data["rows"])
    stages = data["summary"]["time"]["stages_cpu_ms"]
    assert stages["total"]["n"] == len(frames)
    text = md.read_text()
    assert text.index("| stage (thread CPU, one core)") < text.index("### Camera tilt")
