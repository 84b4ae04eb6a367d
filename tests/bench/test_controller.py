"""`perception bench controller`, bounded: a few seconds over real Zenoh, structure only."""

from __future__ import annotations

import json
from pathlib import Path

from wheelchair_perception.bench.cli import main as bench_main
from wheelchair_perception.bench.sim_report import RESULTS_BEGIN, RESULTS_END


def test_bench_controller_smoke(tmp_path: Path) -> None:
    docs = tmp_path / "docs"
    docs.mkdir()
    (docs / "RESULTS.md").write_text(f"# R\n\n{RESULTS_BEGIN}\nthe sim tables\n{RESULTS_END}\n")
    rc = bench_main(
        ["controller", "--duration", "3", "--out", str(tmp_path / "out"), "--docs", str(docs)]
    )
    assert rc == 0
    r = json.loads((tmp_path / "out" / "bench_controller.json").read_text())
    assert r["rate_hz_configured"] == 20.0
    assert r["ticks"] > 10  # the loop ran; its rate is reported, not asserted
    for key in ("period_ms", "compute_ms"):
        assert set(r[key]) == {"min", "p50", "p95", "p99", "max", "mean"}
        assert 0.0 < r[key]["p50"] <= r[key]["max"]
    assert r["overruns"] >= 0 and r["periods_over_1p5x"] >= 0
    # Every live input reached the node over Zenoh while it was measured.
    for kind in ("user", "detections", "depth", "odom"):
        assert r["published"][kind] > 0, kind
        assert r["received"].get(kind, 0) > 0, (kind, r["received"])
    assert r["bad_messages"] == {}
    assert len(r["loadavg_before"]) == 3
    text = (docs / "RESULTS.md").read_text()
    assert "the sim tables" in text  # the block goes inside the SIM section, beside the rest
    assert text.index("<!-- BEGIN SIM-CONTROLLER-LOOP -->") < text.index(RESULTS_END)
    assert f"| achieved rate | {r['rate_hz_achieved']:.2f} Hz |" in text


def test_results_blocks_survive_a_sim_rewrite(tmp_path: Path) -> None:
    from wheelchair_perception.bench.sim_report import write_results_block, write_results_section

    path = tmp_path / "RESULTS.md"
    path.write_text(f"# R\n\nbefore\n\n{RESULTS_BEGIN}\nold\n{RESULTS_END}\n\nafter\n")
    write_results_block(path, "SIM-SERVICE", "service v1")
    write_results_block(path, "SIM-CONTROLLER-LOOP", "loop v1")
    write_results_block(path, "SIM-SERVICE", "service v2")
    write_results_section(path, "new tables\n")
    text = path.read_text()
    assert "old" not in text and "service v1" not in text
    for part in ("before", "new tables", "service v2", "loop v1", "after"):
        assert text.count(part) == 1, part
    assert text.index("new tables") < text.index("service v2") < text.index(RESULTS_END)
