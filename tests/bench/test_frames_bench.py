"""``perception bench frames --quick``: every codec measured, lossless where it must be, the
JSON and the RESULTS.md block written."""

from __future__ import annotations

import json
from pathlib import Path

from wheelchair_perception.bench.frames import DEPTH_CODECS, JPEG_QUALITIES, main


def test_bench_frames_quick(room_recording: Path, tmp_path: Path) -> None:
    md = tmp_path / "RESULTS.md"
    md.write_text("# Results\n\nkept text\n")
    args = ["--quick", "--no-recognition", "--recording", str(room_recording)]
    assert main([*args, "--out", str(tmp_path), "--results-md", str(md)]) == 0
    r = json.loads((tmp_path / "frames.json").read_text())
    sets = r["sets"]
    assert set(sets) == {"synthetic room tour", "real Kinect (tests/data/real)"}
    for s in sets.values():
        assert set(s["depth"]) == set(DEPTH_CODECS)
        assert all(row["lossless"] for row in s["depth"].values())
        assert set(s["color"]) == {"bgr8", *(f"jpeg{q}" for q in JPEG_QUALITIES)}
        jpeg = s["color"]["jpeg80"]
        assert jpeg["bytes"]["mean"] < s["color"]["bgr8"]["bytes"]["mean"] / 5
        assert jpeg["psnr_db"]["median"] > 30
        assert s["wire"]["raw"]["mb_s_at_30hz"] > 40  # 640×480 raw: about 46 MB/s
        assert s["wire"]["png1+jpeg80"]["mb_s_at_30hz"] < s["wire"]["raw"]["mb_s_at_30hz"] / 4
        for codec in ("16z", "16zT"):
            assert s["oni"][codec]["bit_exact"] and s["oni"][codec]["frames"] > 0
    text = md.read_text()
    assert "kept text" in text and "<!-- BEGIN FRAMES -->" in text
    assert "| png1 |" in text and "| .oni depth |" in text
