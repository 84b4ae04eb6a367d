"""The periodic one-line summary of ``perception serve`` at INFO: rate, drops, latency.

Metrics go on the bus every second; a journal read after the fact (``journalctl -u
wheelchair-perception``) shows only log lines. One ``event=serve_summary`` line every
:data:`SUMMARY_INTERVAL_S` says what the service did over that window, so that a drop in rate
or a burst of dropped frames is seen without a subscriber. Rates, drops, stale frames and
errors are over the summary's window; latency, queue, CPU and memory are the last Metrics'
(its one-period window).
"""

from __future__ import annotations

import logging
import time

from wheelchair_perception.schemas.detections import Metrics

log = logging.getLogger(__name__)

#: Seconds between two summary lines (at most 360 lines an hour in the journal).
SUMMARY_INTERVAL_S = 10.0


class RateSummary:
    """Turns the service's Metrics, taken every period, into one INFO line per interval.

    Args:
        interval_s: seconds between two lines.
        logger: where the lines go.
    """

    def __init__(self, interval_s: float = SUMMARY_INTERVAL_S, logger: logging.Logger = log):
        self.interval_s = interval_s
        self._log = logger
        self._start: tuple[float, Metrics] | None = None
        self.lines = 0
        self.last_line: str | None = None

    def observe(self, m: Metrics, now: float | None = None) -> Metrics:
        """Take one Metrics message; log the summary line when an interval is over.

        Args:
            m: the Metrics about to be published.
            now: monotonic time, s (default: now).

        Returns:
            ``m`` (so that the caller publishes what was summarised).
        """
        now = time.monotonic() if now is None else now
        if self._start is None:
            self._start = (now, m)
            return m
        t0, m0 = self._start
        dt = now - t0
        if dt < self.interval_s:
            return m
        self._start = (now, m)
        errors = sum(m.errors.values()) - sum(m0.errors.values())
        lat = m.latency_ms
        text = (
            f"event=serve_summary window_s={dt:.1f} "
            f"fps_in={(m.frames_in - m0.frames_in) / dt:.1f} "
            f"fps_out={(m.frames_out - m0.frames_out) / dt:.1f} "
            f"frames_in={m.frames_in} frames_out={m.frames_out} "
            f"dropped={m.dropped - m0.dropped} stale={m.stale - m0.stale} errors={errors} "
            f"queue={m.queue_depth} "
            f"latency_p50_ms={lat.p50_ms if lat else float('nan'):.1f} "
            f"latency_p95_ms={lat.p95_ms if lat else float('nan'):.1f} "
            f"cpu_percent={m.cpu_percent:.0f} rss_mb={m.rss_mb:.0f}"
        )
        self._log.info("%s", text)
        self.lines += 1
        self.last_line = text
        return m
