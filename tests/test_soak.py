"""Soak: the service fed at 30 Hz for a minute (normal suite) or 30 minutes (``-m slow``)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from tests.reliability.soak import SERVE_READY_S, WarmUp, run_soak

REPO = Path(__file__).resolve().parent.parent

#: The short soak: 30 s after a warm-up of at least 30 s (as the fixed 30 s it replaces).
SHORT_S = 30.0
SHORT_WARMUP = WarmUp(min_s=30.0, sets=300, recognitions=3, max_s=120.0)
#: Its pytest bound: the service's start, the longest warm-up, the soak, the service's stop
#: (20 s) and a minute for the fixtures and teardown.
SHORT_TIMEOUT_S = SERVE_READY_S + SHORT_WARMUP.max_s + SHORT_S + 20 + 60


def _report(name: str, summary: dict[str, object], minutes: list[dict[str, float]]) -> None:
    print(f"\n{name}: " + json.dumps(summary))
    for m in minutes:
        print(f"  minute {m['minute']}: " + json.dumps(m))


@pytest.mark.timeout(SHORT_TIMEOUT_S)
def test_soak_short_no_leak(room_model: Path, room_recording: Path, tmp_path: Path) -> None:
    """30 s at 30 Hz after the warm-up: no fd or thread leak, RSS floor growth ≤ 5 %."""
    res = run_soak(
        room_model,
        room_recording,
        tmp_path,
        duration_s=SHORT_S,
        sample_s=2.0,
        warmup=SHORT_WARMUP,
        window_s=SHORT_S / 2,
        out_json=tmp_path / "soak.json",
    )
    s = res.summary()
    _report("soak-short", s, res.minutes)
    assert res.frames_sent > 0.8 * 30 * s["capture_s"], s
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
        out_json=out,
    )
    _report(f"soak-{minutes:g}min", res.summary(), res.minutes)
    assert res.frames_out > 0
