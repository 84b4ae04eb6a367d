"""Soak run: a looped recording at 30 Hz into ``perception serve``; RSS, fds, threads, latency."""

from __future__ import annotations

import json
import logging
import re
import signal
import subprocess
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from wheelchair_perception.schemas.detections import DetectionSet

from tests.helpers import free_port, perception, stop, wait_for
from tests.reliability.common import Hub, LoopPublisher, sample_tree

log = logging.getLogger(__name__)


@dataclass
class SoakResult:
    """What a soak run measured (all of it goes to the JSON)."""

    duration_s: float
    rate_hz: float
    workers: int
    samples: list[dict[str, float]] = field(default_factory=list)
    minutes: list[dict[str, float]] = field(default_factory=list)
    frames_sent: int = 0
    frames_in: int = 0
    frames_out: int = 0
    dropped: int = 0
    stale: int = 0
    errors: dict[str, int] = field(default_factory=dict)
    sets_received: int = 0
    late: int = 0
    warmup_s: float = 30.0
    warmup_end_s: float = 0.0  # when the warm-up ended (its conditions met), s after the start
    window_s: float = 15.0  # the RSS floors' windows, s

    def at(self, t_s: float) -> dict[str, float]:
        """The first sample taken at or after ``t_s`` seconds (the last one if none)."""
        for s in self.samples:
            if s["t_s"] >= t_s:
                return s
        return self.samples[-1]

    def floor(self, t0_s: float, t1_s: float) -> dict[str, float]:
        """The sample of least RSS taken from ``t0_s`` to ``t1_s`` seconds (the nearest if none).

        RSS is compared floor to floor: the recognizer's RSS swings by about 65 MB (5 % of the
        tree) with the recognition in progress when the sample is taken, so two single samples
        differ by that much with no leak (5.8 % measured under load); a leak raises the floor.
        """
        inside = [s for s in self.samples if t0_s <= s["t_s"] <= t1_s]
        return min(inside or [self.at(t0_s)], key=lambda s: s["rss_mb"])

    def summary(self) -> dict[str, Any]:
        """Start (after warm-up) and end figures, growth, leaks."""
        t_end = self.samples[-1]["t_s"]
        start = self.floor(self.warmup_end_s, self.warmup_end_s + self.window_s)
        end = self.floor(t_end - self.window_s, t_end)
        growth = (end["rss_mb"] - start["rss_mb"]) / start["rss_mb"] * 100.0
        return {
            "duration_s": round(self.duration_s, 1),
            "capture_s": self.samples[-1]["t_s"],
            "rate_hz": self.rate_hz,
            "workers": self.workers,
            "frames_sent": self.frames_sent,
            "publisher_late": self.late,
            "frames_in": self.frames_in,
            "frames_out": self.frames_out,
            "dropped": self.dropped,
            "stale": self.stale,
            "errors": self.errors,
            "sets_received": self.sets_received,
            "warmup_s": self.warmup_s,
            "warmup_end_s": self.warmup_end_s,
            "window_s": self.window_s,
            "rss_start_mb": round(start["rss_mb"], 1),
            "rss_start_t_s": start["t_s"],
            "rss_end_mb": round(end["rss_mb"], 1),
            "rss_end_t_s": end["t_s"],
            "rss_max_mb": round(max(s["rss_mb"] for s in self.samples), 1),
            "rss_growth_pct": round(growth, 2),
            "fds_start": start["fds"],
            "fds_end": end["fds"],
            "fds_max": max(s["fds"] for s in self.samples),
            "threads_start": start["threads"],
            "threads_end": end["threads"],
            "threads_max": max(s["threads"] for s in self.samples),
            "procs_start": start["procs"],
            "procs_end": end["procs"],
        }

    def to_json(self) -> dict[str, Any]:
        """Summary, per-minute latency and every sample."""
        return {"summary": self.summary(), "minutes": self.minutes, "samples": self.samples}


class _Latency:
    """Per-minute end-to-end latency (capture stamp → received by the subscriber), ms."""

    def __init__(self, t0_ns: int) -> None:
        self.t0_ns = t0_ns
        self.lock = threading.Lock()
        self.by_minute: dict[int, list[float]] = {}
        self.service: dict[int, list[float]] = {}

    def add(self, now_ns: int, ds: DetectionSet) -> None:
        minute = max(0, (now_ns - self.t0_ns) // 60_000_000_000)
        with self.lock:
            self.by_minute.setdefault(int(minute), []).append((now_ns - ds.stamp_ns) / 1e6)
            if ds.published_ns:
                self.service.setdefault(int(minute), []).append(
                    (ds.published_ns - ds.stamp_ns) / 1e6
                )

    def table(self, duration_s: float) -> list[dict[str, float]]:
        out = []
        with self.lock:
            for m in sorted(self.by_minute):
                e2e = np.asarray(self.by_minute[m])
                svc = np.asarray(self.service.get(m, [np.nan]))
                span = min(60.0, duration_s - 60.0 * m)
                if span < 1.0:  # a few sets of the last frames in flight after the end
                    continue
                out.append(
                    {
                        "minute": m,
                        "span_s": round(span, 1),
                        "sets": int(e2e.size),
                        "fps_out": round(e2e.size / span, 2) if span > 0 else 0.0,
                        "p50_ms": round(float(np.percentile(e2e, 50)), 1),
                        "p95_ms": round(float(np.percentile(e2e, 95)), 1),
                        "max_ms": round(float(e2e.max()), 1),
                        "service_p95_ms": round(float(np.nanpercentile(svc, 95)), 1),
                    }
                )
        return out


def frames_published(capture_log: Path) -> int:
    """Frames a capture process published, from its ``event=capture_done frames=N`` line."""
    found = re.findall(r"event=capture_done frames=(\d+)", capture_log.read_text())
    return int(found[-1]) if found else -1


@dataclass
class WarmUp:
    """When a soak's warm-up ends: every condition met (on a loaded machine that is later).

    The first frames through each stage allocate what the service then reuses (the tree grew
    by 190 MB in the first 20-40 s of a loaded run, then stayed within its swing for 5 min).
    Ended at a fixed time, the warm-up of a machine slower than expected counts as growth.

    Attributes:
        min_s: seconds after the capture's start, at least.
        sets: DetectionSets published (``Metrics.frames_out``), at least.
        recognitions: recognitions done (the niced recognizer's, ``Metrics.stages``), at least.
        max_s: the conditions not met by then: the service is not working (the soak fails).
    """

    min_s: float = 30.0
    sets: int = 300
    recognitions: int = 3
    max_s: float = 120.0

    def done(self, sample: dict[str, float]) -> bool:
        """Whether the warm-up is over at this sample."""
        return (
            sample["t_s"] >= self.min_s
            and sample["frames_out"] >= self.sets
            and sample["recognitions"] >= self.recognitions
        )


def _sample(pid: int, t_s: float, hub: Hub) -> dict[str, float]:
    """RSS, fds, threads of the service's tree, and what it has done so far."""
    s = sample_tree(pid)
    s["t_s"] = round(t_s, 2)
    m = hub.metric()
    s["frames_out"] = m.frames_out if m else 0
    s["frames_in"] = m.frames_in if m else 0
    rec = m.stages.get("recognize.total") if m else None
    s["recognitions"] = rec.count if rec else 0  # (the stage keeps the last 600)
    return s


def _rss_by_minute(result: SoakResult) -> None:
    """Each minute's least and largest RSS of the tree into its row of ``result.minutes``."""
    for row in result.minutes:
        m = row["minute"]
        rss = [s["rss_mb"] for s in result.samples if 60 * m <= s["t_s"] < 60 * (m + 1)]
        if rss:
            row["rss_min_mb"], row["rss_max_mb"] = round(min(rss), 1), round(max(rss), 1)


#: The service and its workers are ready within this (tests.helpers.WORKER_START_S's 90 s,
#: with margin), s.
SERVE_READY_S = 120.0


def _serve(model: Path, workers: int, hub: Hub, workdir: Path) -> subprocess.Popen[bytes]:
    """``perception serve`` on the hub, once it and its workers are alive."""
    serve = perception(
        "serve",
        "--model",
        str(model),
        "--workers",
        str(workers),
        "--connect",
        hub.endpoint,
        log=workdir / "serve.log",
    )
    names = {"serve", *(f"serve-worker-{i}" for i in range(workers))}
    wait_for(
        lambda: serve.poll() is None and names <= hub.alive,
        SERVE_READY_S,
        "the service and its workers",
    )
    return serve


def run_soak(
    model: Path,
    recording: Path,
    workdir: Path,
    *,
    duration_s: float,
    rate_hz: float = 30.0,
    sample_s: float = 5.0,
    workers: int = 2,
    warmup: WarmUp | None = None,
    window_s: float = 60.0,
    out_json: Path | None = None,
    use_capture_process: bool = False,
) -> SoakResult:
    """Run ``perception serve`` fed by a looped replay and sample it, warm-up then soak.

    Args:
        model: 2D model directory.
        recording: TUM-layout recording (replayed with ``--loop``).
        workdir: where the logs go.
        duration_s: how long the capture runs after the warm-up ended, seconds.
        rate_hz: capture rate, Hz.
        sample_s: period of the RSS / fd / thread samples, seconds.
        workers: worker processes of the service.
        warmup: when the warm-up ends (default :class:`WarmUp`).
        window_s: RSS growth compares the least RSS of the first ``window_s`` after the
            warm-up with that of the last ``window_s`` (at most half of ``duration_s``), s.
        out_json: write the figures here when given.
        use_capture_process: feed with ``perception capture replay --loop`` (PNG decoding in
            the loop) instead of the in-memory loop publisher.

    Returns:
        The measurements.
    """
    warmup = warmup or WarmUp()
    hub = Hub(free_port())
    serve: subprocess.Popen[bytes] | None = None
    capture: subprocess.Popen[bytes] | None = None
    loop_pub: LoopPublisher | None = None
    result = SoakResult(
        duration_s=duration_s,
        rate_hz=rate_hz,
        workers=workers,
        warmup_s=warmup.min_s,
        window_s=min(window_s, duration_s / 2),
    )
    try:
        serve = _serve(model, workers, hub, workdir)
        hub.keep_sets = False
        latency = _Latency(time.time_ns())
        hub.on_set = latency.add
        if use_capture_process:
            capture = perception(
                "capture",
                "replay",
                str(recording),
                "--rate",
                str(rate_hz),
                "--loop",
                "--connect",
                hub.endpoint,
                log=workdir / "capture.log",
            )
        else:
            loop_pub = LoopPublisher(hub.session, recording, rate_hz).start()
        _run(serve, capture, hub, result, warmup, sample_s, workdir)
        if capture is not None:
            stop(capture, signal.SIGINT)
            result.frames_sent = frames_published(workdir / "capture.log")
        if loop_pub is not None:
            result.frames_sent = loop_pub.stop()
            result.late = loop_pub.late
            loop_pub = None
        time.sleep(1.5)  # the last metrics period
        m = hub.metric()
        assert m is not None
        result.frames_in, result.frames_out = m.frames_in, m.frames_out
        result.dropped, result.stale, result.errors = m.dropped, m.stale, dict(m.errors)
        result.sets_received = hub.n_sets
        result.minutes = latency.table(result.samples[-1]["t_s"])
        _rss_by_minute(result)
    finally:
        if loop_pub is not None:
            loop_pub.stop()
        if capture is not None and capture.poll() is None:
            stop(capture, signal.SIGKILL)
        if serve is not None:
            stop(serve, signal.SIGTERM, timeout_s=20)
        hub.close()
    if out_json is not None:
        out_json.parent.mkdir(parents=True, exist_ok=True)
        out_json.write_text(json.dumps(result.to_json(), indent=1))
    return result


def _run(
    serve: subprocess.Popen[bytes],
    capture: subprocess.Popen[bytes] | None,
    hub: Hub,
    result: SoakResult,
    warmup: WarmUp,
    sample_s: float,
    workdir: Path,
) -> None:
    """Sample the service every ``sample_s`` until the warm-up and then the soak are over."""
    t0 = time.monotonic()
    next_sample = t0
    end: float | None = None  # when the soak ends (known once the warm-up has)
    while end is None or time.monotonic() < end:
        now = time.monotonic()
        assert serve.poll() is None, (workdir / "serve.log").read_text()[-3000:]
        if capture is not None:
            assert capture.poll() is None, (workdir / "capture.log").read_text()[-3000:]
        if now >= next_sample:
            s = _sample(serve.pid, now - t0, hub)
            result.samples.append(s)
            log.info("event=soak_sample %s", " ".join(f"{k}={v}" for k, v in s.items()))
            next_sample += sample_s
            if end is None and warmup.done(s):
                result.warmup_end_s = s["t_s"]
                end = t0 + s["t_s"] + result.duration_s
            assert end is not None or now - t0 < warmup.max_s, (
                f"warm-up not over after {warmup.max_s:.0f} s ({warmup}): last sample {s}"
            )
        time.sleep(min(0.2, max(0.0, next_sample - time.monotonic())))
    result.samples.append(_sample(serve.pid, time.monotonic() - t0, hub))
