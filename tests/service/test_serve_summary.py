"""serve's periodic one-line summary: rates and drops over the window, at INFO."""

from __future__ import annotations

import logging

import pytest
from wheelchair_perception.schemas.detections import Metrics, StageStats
from wheelchair_perception.service.daemon.summary import RateSummary


def _m(frames_in: int, frames_out: int, dropped: int, errors: int = 0) -> Metrics:
    return Metrics(
        component="serve",
        stamp_ns=1,
        uptime_s=1.0,
        fps_in=0.0,
        fps_out=0.0,
        frames_in=frames_in,
        frames_out=frames_out,
        dropped=dropped,
        queue_depth=1,
        latency_ms=StageStats(p50_ms=41.0, p95_ms=80.5, count=30),
        errors={"bad_frame": errors} if errors else {},
        rss_mb=512.0,
        cpu_percent=150.0,
    )


def test_one_line_per_interval_with_the_window_rates(caplog: pytest.LogCaptureFixture) -> None:
    s = RateSummary(interval_s=10.0)
    with caplog.at_level(logging.INFO, logger="wheelchair_perception.service.daemon.summary"):
        first = _m(100, 90, 2)
        assert s.observe(first, now=0.0) is first  # published as it came
        s.observe(_m(250, 240, 3), now=5.0)
        assert s.lines == 0  # within the interval: nothing
        s.observe(_m(400, 380, 7, errors=2), now=10.0)
        s.observe(_m(410, 390, 7, errors=2), now=11.0)
    assert s.lines == 1
    [record] = caplog.records
    assert record.levelno == logging.INFO
    line = record.getMessage()
    assert line == s.last_line and "\n" not in line
    assert line.startswith("event=serve_summary window_s=10.0 fps_in=30.0 fps_out=29.0 ")
    assert "frames_in=400 frames_out=380 dropped=5 stale=0 errors=2 queue=1 " in line
    assert "latency_p50_ms=41.0 latency_p95_ms=80.5 cpu_percent=150 rss_mb=512" in line


def test_the_next_window_starts_where_the_last_ended() -> None:
    s = RateSummary(interval_s=2.0)
    for t, n in ((0.0, 0), (2.0, 60), (4.0, 100)):
        s.observe(_m(n, n, 0), now=t)
    assert s.lines == 2
    assert s.last_line is not None and " fps_in=20.0 " in s.last_line
