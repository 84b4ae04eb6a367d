"""check_stamp refuses stamps ahead of the receiver's clock; BadInputLog rate-limits."""

from __future__ import annotations

import logging

import pytest
from wheelchair_perception.plumbing.logs import BadInputLog
from wheelchair_perception.schemas.wire import StampError, WireError, check_stamp

NOW = 1_800_000_000 * 10**9


def test_stamp_within_tolerance_is_accepted() -> None:
    check_stamp(NOW + 100_000_000, now_ns=NOW, future_tolerance_s=0.2)
    check_stamp(NOW - 3600 * 10**9, now_ns=NOW)  # old is not this check's business


@pytest.mark.parametrize("ahead_s", [0.3, 3600.0, 10 * 365 * 86400.0])
def test_stamp_ahead_is_refused(ahead_s: float) -> None:
    with pytest.raises(StampError) as err:
        check_stamp(NOW + int(ahead_s * 1e9), now_ns=NOW, future_tolerance_s=0.2, schema="X")
    assert isinstance(err.value, WireError)
    assert err.value.field == "stamp_ns"
    assert "ahead" in str(err.value) and str(err.value).startswith("X.stamp_ns")


def test_bad_input_log_one_line_per_kind_per_interval(caplog: pytest.LogCaptureFixture) -> None:
    log = logging.getLogger("test.badinput")
    bad = BadInputLog(log, interval_s=3600.0)
    with caplog.at_level(logging.WARNING, logger="test.badinput"):
        written = [bad.report("RgbdFrame", "junk") for _ in range(500)]
        written.append(bad.report("Odometry", "junk"))
    assert written.count(True) == 2
    assert bad.counts == {"RgbdFrame": 500, "Odometry": 1}
    assert len(caplog.records) == 2


def test_bad_input_log_says_what_it_suppressed(caplog: pytest.LogCaptureFixture) -> None:
    log = logging.getLogger("test.badinput2")
    bad = BadInputLog(log, interval_s=0.0)
    bad.interval_s = 3600.0
    with caplog.at_level(logging.WARNING, logger="test.badinput2"):
        bad.report("k", "e1")
        for _ in range(9):
            bad.report("k", "e")
        bad.interval_s = 0.0
        bad.report("k", "e2")
    assert "suppressed=9" in caplog.records[-1].getMessage()
    assert "count=11" in caplog.records[-1].getMessage()
