"""What ``perception serve`` refuses on arrival, and how it logs it: real serve, loopback Zenoh.

Frames are published by the test's own session (``CongestionControl.BLOCK``: none is lost on
the way), so that every count can be checked exactly.
"""

from __future__ import annotations

import json
import re
import signal
import subprocess
import time
from pathlib import Path

import msgpack
import zenoh
from wheelchair_perception.schemas import keys
from wheelchair_perception.schemas.detections import Metrics
from wheelchair_perception.schemas.frames import RgbdFrame
from wheelchair_perception.schemas.wire import encode
from wheelchair_perception.service.daemon.config import ServeConfig

from tests.helpers import Listener, good_frames, start_serve, stop, wait_for, wait_ready

HOUR_NS = 3600 * 10**9
TEN_YEARS_NS = 10 * 365 * 86_400 * 10**9
#: Generous on purpose: a result older than this is not published (stale), and the waits for
#: a published frame below follow from it, so a loaded machine cannot lose one.
MAX_AGE_MS = 20_000.0
PUBLISHED_WITHIN_S = MAX_AGE_MS / 1e3 + 10.0


def _serve(
    model: Path, hub: Listener, tmp: Path, **config: object
) -> tuple[subprocess.Popen[bytes], Path]:
    path = tmp / "serve.json"
    path.write_text(json.dumps({"workers": 1, "max_age_ms": MAX_AGE_MS, **config}))
    proc = start_serve(model, hub, tmp, "--config", str(path))
    wait_ready(hub, 1, proc, tmp / "serve.log")
    return proc, tmp / "serve.log"


def _fresh(frame: RgbdFrame, seq: int, ahead_ns: int = 0) -> bytes:
    return encode(frame.model_copy(update={"seq": seq, "stamp_ns": time.time_ns() + ahead_ns}))


def _published(hub: Listener, stamp_ns: int) -> bool:
    with hub.lock:
        return any(s.stamp_ns == stamp_ns for s in hub.sets)


def _metrics_after(hub: Listener, t_ns: int, what: str) -> Metrics:
    # Metrics come every metrics_period_s (1 s): the wait follows from the service's timeouts.
    wait_for(lambda: bool(hub.metrics) and hub.metrics[-1].stamp_ns > t_ns, 15, what)
    return hub.metrics[-1]


def test_frames_stamped_in_the_future_are_refused_and_later_frames_go_through(
    room_model: Path, room_recording: Path, hub: Listener, tmp_path: Path
) -> None:
    frames = good_frames(room_recording, 6)
    serve, log = _serve(room_model, hub, tmp_path)
    pub = hub.session.declare_publisher(
        keys.camera_rgbd(), congestion_control=zenoh.CongestionControl.BLOCK
    )
    try:
        # A first frame through, so the worker is warm and the stream is known to work.
        first = _fresh(frames[0], 1)
        pub.put(first)
        stamp0 = msgpack.unpackb(first)["stamp_ns"]
        wait_for(lambda: _published(hub, stamp0), PUBLISHED_WITHIN_S, "the first frame")

        # A good frame, then +1 h and +10 years back to back: the two never enter the
        # latest-frame slot (capacity 1 with one worker), so the good one is not replaced.
        sent_at = time.time_ns()
        good = [_fresh(frames[1], 2)]
        pub.put(good[0])
        pub.put(_fresh(frames[2], 3, HOUR_NS))
        pub.put(_fresh(frames[3], 4, TEN_YEARS_NS))
        stamps = [msgpack.unpackb(good[0])["stamp_ns"]]
        wait_for(lambda: _published(hub, stamps[0]), PUBLISHED_WITHIN_S, "the good frame")
        # The frames after the outliers: each processed and published with its own stamp.
        for i, f in enumerate(frames[4:6] + frames[0:2]):
            payload = _fresh(f, 5 + i)
            stamps.append(msgpack.unpackb(payload)["stamp_ns"])
            pub.put(payload)
            wait_for(lambda s=stamps[-1]: _published(hub, s), PUBLISHED_WITHIN_S, f"frame {5 + i}")

        m = _metrics_after(hub, time.time_ns(), "Metrics after the frames")
        assert m.errors.get("future_stamp") == 2, m.errors
        assert m.frames_in == 8, m  # refused frames were received, and counted
        assert m.dropped == 0, "a refused frame took a good frame's place in the slot"
        with hub.lock:
            sets = list(hub.sets)
        ahead = [s.stamp_ns for s in sets if s.stamp_ns > time.time_ns()]
        assert not ahead, f"published with a stamp in the future: {ahead}"
        later = [s.stamp_ns for s in sets if s.stamp_ns >= sent_at]
        assert later == stamps, "every good frame after the outliers, in order, own stamps"
        assert [s.seq for s in sets][-len(stamps) :] == [2, 5, 6, 7, 8]
        span_s = (time.time_ns() - sent_at) / 1e9
        text = log.read_text()
        lines = [ln for ln in text.splitlines() if "event=bad_input kind=future_stamp" in ln]
        # Rate-limited: one line per interval at most (the two came back to back).
        assert 1 <= len(lines) <= 1 + int(span_s / ServeConfig().bad_input_log_s), lines
        assert "ahead of this host's clock" in lines[0] and "count=1" in lines[0], lines
        assert serve.poll() is None
    finally:
        pub.undeclare()
        rc = stop(serve, signal.SIGTERM)
    assert rc == 0, log.read_text()[-3000:]


def _malformed(frame: RgbdFrame, i: int) -> bytes:
    """A payload whose head (seq, stamp_ns) cannot be read: refused on arrival, as ``wire``."""
    kind = i % 5
    if kind == 0:
        return b"\xc1" + bytes(16)  # 0xc1 is never used by msgpack
    if kind == 1:
        return _fresh(frame, i)[:12]  # cut before seq
    if kind == 2:
        return msgpack.packb([1, 2, 3])  # not a map
    if kind == 3:
        return msgpack.packb({"schema": "RgbdFrame", "version": 1})  # no seq, no stamp_ns
    return msgpack.packb({"seq": -1, "stamp_ns": time.time_ns()})


def _broken_body(i: int) -> bytes:
    """A readable head on a frame the full decode refuses (``wire`` at dispatch, or dropped)."""
    return msgpack.packb(
        {"seq": 10_000 + i, "stamp_ns": time.time_ns(), "schema": "RgbdFrame", "version": 1}
    )


def test_a_flood_of_bad_frames_is_counted_exactly_and_logged_a_few_times(
    room_model: Path, room_recording: Path, hub: Listener, tmp_path: Path
) -> None:
    interval_s = ServeConfig().bad_input_log_s  # the default the daemon runs with
    n_bad, n_body, n_future = 500, 50, 100
    frames = good_frames(room_recording, 3)
    serve, log = _serve(room_model, hub, tmp_path)
    pub = hub.session.declare_publisher(
        keys.camera_rgbd(), congestion_control=zenoh.CongestionControl.BLOCK
    )
    try:
        t0 = time.monotonic()
        for i in range(n_bad):
            pub.put(_malformed(frames[0], i))
            if i < n_future:
                pub.put(_fresh(frames[1], 20_000 + i, HOUR_NS))
            if i < n_body:
                pub.put(_broken_body(i))
        sent = n_bad + n_body + n_future

        def counted() -> bool:
            assert serve.poll() is None, log.read_text()[-3000:]
            return bool(hub.metrics) and hub.metrics[-1].frames_in >= sent

        wait_for(counted, 60, f"the service to receive the {sent} bad payloads")
        m = _metrics_after(hub, time.time_ns(), "Metrics after the flood")
        span_s = time.monotonic() - t0
        assert m.frames_in == sent, m
        assert m.errors.get("future_stamp") == n_future, m.errors
        # Head unreadable: refused on arrival, every one counted. A readable head on a broken
        # body goes to the slot: refused by the full decode, or dropped unread (latest wins).
        assert m.errors.get("wire", 0) + m.dropped == n_bad + n_body, m
        assert m.errors.get("wire", 0) >= n_bad, m.errors
        assert m.frames_out == 0 and "worker_died" not in m.errors, m

        # The daemon goes on: good frames are processed and published.
        n = len(hub.sets)
        for i, f in enumerate(frames):
            payload = _fresh(f, 30_000 + i)
            pub.put(payload)
            stamp = msgpack.unpackb(payload)["stamp_ns"]
            wait_for(lambda s=stamp: _published(hub, s), PUBLISHED_WITHIN_S, f"good frame {i}")
        assert len(hub.sets) == n + len(frames)

        # At most one line per kind per interval (the flood's two kinds); never one a message.
        text = log.read_text()
        bad = [ln for ln in text.splitlines() if "event=bad_input" in ln]
        kinds = {re.search(r"kind=(\S+)", ln).group(1) for ln in bad}  # type: ignore[union-attr]
        assert kinds == {"wire", "future_stamp"}, bad
        bound = len(kinds) * (1 + int(span_s / interval_s))
        assert len(bad) <= bound, f"{len(bad)} bad-input lines (bound {bound}): {bad[:10]}"
        assert "event=bad_frame" not in text  # the old line, one per message
        assert all("count=" in ln and "suppressed=" in ln for ln in bad), bad
        assert serve.poll() is None
    finally:
        pub.undeclare()
        rc = stop(serve, signal.SIGTERM)
    assert rc == 0, log.read_text()[-3000:]
    # The stop line carries every count (the suppressed lines are not lost).
    stop_line = next(ln for ln in log.read_text().splitlines() if "event=serve_stop" in ln)
    errors = json.loads(stop_line.split("errors=", 1)[1])
    assert errors["future_stamp"] == n_future and errors["wire"] >= n_bad, stop_line
