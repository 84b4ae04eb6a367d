"""Soak: the service fed at 30 Hz for a minute (normal suite) or 30 minutes (``-m slow``)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from tests.reliability.soak import run_soak

REPO = Path(__file__).resolve().parent.parent


def _report(name: str, summary: dict[str, object], minutes: list[dict[str, float]]) -> None:
    print(f"\n{name}: " + json.dumps(summary))
    for m in minutes:
        print(f"  minute {m['minute']}: " + json.dumps(m))


@pytest.mark.timeout(240)
def test_soak_short_no_leak(room_model: Path, room_recording: Path, tmp_path: Path) -> None:
    """60 s at 30 Hz: no fd or thread leak, RSS growth ≤ 5 % between 30 s and the end."""
    res = run_soak(
        room_model,
        room_recording,
        tmp_path,
        duration_s=60.0,
        sample_s=2.0,
        warmup_s=30.0,
        out_json=tmp_path / "soak.json",
    )
    s = res.summary()
    _report("soak-60s", s, res.minutes)
    assert res.frames_sent > 0.8 * 30 * 60, s
    assert res.frames_out > 0 and res.sets_received > 0, s
    assert s["procs_end"] == s["procs_start"], s
    assert s["fds_end"] <= s["fds_start"] + 2, f"file descriptors leak: {s}"
    assert s["threads_end"] <= s["threads_start"] + 2, f"threads leak: {s}"
    assert s["rss_growth_pct"] <= 5.0, f"RSS grows: {s}"
    assert not {k: v for k, v in res.errors.items() if v}, s


@pytest.mark.slow
@pytest.mark.timeout(3 * 3600)
def test_soak_long(room_model: Path, room_recording: Path, tmp_path: Path) -> None:
    """The benchmark: ``SOAK_MINUTES`` (30) at 30 Hz; figures to ``SOAK_OUT`` (JSON)."""
    minutes = float(os.environ.get("SOAK_MINUTES", "30"))
    out = Path(os.environ.get("SOAK_OUT", str(REPO / "out" / "soak" / f"soak_{minutes:g}min.json")))
    res = run_soak(
        room_model,
        room_recording,
        tmp_path,
        duration_s=60.0 * minutes,
        sample_s=5.0,
        warmup_s=30.0,
        out_json=out,
    )
    _report(f"soak-{minutes:g}min", res.summary(), res.minutes)
    assert res.frames_out > 0
