"""Advanced publishers and subscribers (zenoh-ext) over real loopback sessions.

A late joiner gets the cached samples at once; a gap the publisher's cache cannot fill is
detected by Zenoh's sample-miss listener (the link really cut with `CuttableLink`) and counted.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

import msgpack
import pytest
import zenoh
from wheelchair_perception.plumbing import bus
from wheelchair_perception.schemas import keys
from wheelchair_perception.schemas.control import ControllerStatus
from wheelchair_perception.schemas.detections import DetectionSet, Metrics
from wheelchair_perception.schemas.wire import decode, encode

from tests.helpers import wait_for
from tests.plumbing.linkcut import BOUND_S, cut_while, dets, wait_matched

KEY = keys.detections()
CACHE = 3


def metrics_of(component: str) -> Metrics:
    """A Metrics message of ``component``."""
    return Metrics(
        component=component,
        stamp_ns=time.time_ns(),
        uptime_s=1.0,
        fps_in=0.0,
        fps_out=0.0,
        dropped=0,
        queue_depth=0,
    )


def seqs_into(out: list[int]) -> Callable[[bytes, str], None]:
    """A subscriber callback that appends each DetectionSet's seq to ``out``."""
    return lambda payload, _key: out.append(decode(payload, DetectionSet).seq)


def test_a_late_subscriber_gets_the_last_cached_samples_at_once(linked) -> None:
    a, _b, link = linked
    pub = bus.declare_advanced_publisher(a, KEY, cache_samples=CACHE)
    metrics = [
        bus.declare_advanced_publisher(a, keys.metrics(component=c))
        for c in ("capture", "perception")
    ]
    for i in range(5):
        pub.put(dets(i))
    for m in metrics:
        name = str(m.key_expr).split("/")[-2]
        m.put(encode(metrics_of(name)))
    # A process started after the samples were sent (a session opened now: nothing can reach
    # it but what a cache holds).
    late = zenoh.open(bus.zenoh_config(connect=[f"tcp/127.0.0.1:{link.target_port}"]))
    misses = bus.MissCounter()
    last: list[int] = []
    last3: list[int] = []
    components: list[str] = []
    plain: list[bytes] = []
    subs = [
        bus.subscribe_advanced(late, KEY, seqs_into(last), misses),
        bus.subscribe_advanced(late, KEY, seqs_into(last3), misses, history=3),
        bus.subscribe_advanced(
            late,
            keys.metrics_all(),
            lambda p, _k: components.append(decode(p, Metrics).component),
            misses,
        ),
        late.declare_subscriber(KEY, lambda s: plain.append(bus.payload_bytes(s))),
    ]
    try:
        # Nothing was published since they subscribed: these come from the caches.
        wait_for(lambda: last and len(last3) >= 3, BOUND_S, "the cached sets")
        wait_for(lambda: len(components) >= 2, BOUND_S, "each component's cached metrics")
        assert last == [4] and last3 == [2, 3, 4]
        assert sorted(components) == ["capture", "perception"]
        assert plain == []  # a plain subscriber gets no history
        # Live samples follow, once each, and reach plain subscribers unchanged.
        payload = dets(5)
        pub.put(payload)
        wait_for(lambda: last[-1:] == [5] and plain == [payload], BOUND_S, "the live set")
        assert last == [4, 5] and last3 == [2, 3, 4, 5]
        assert misses.total == 0
    finally:
        for s in subs:
            s.undeclare()
        late.close()
        for p in [pub, *metrics]:
            p.undeclare()


# What a subscriber gets back after the outage: with history, the history query that a
# re-appearing publisher triggers answers with its last ``history`` samples and the rest of the
# gap is missed; without, the heartbeat's recovery query gets the whole cache.
@pytest.mark.parametrize(
    ("history", "recovered"), [(None, [12, 13, 14]), (1, [14]), (CACHE, [12, 13, 14])]
)
def test_a_gap_the_cache_cannot_fill_is_detected_and_counted(
    linked, caplog, history: int | None, recovered: list[int]
) -> None:
    a, b, link = linked
    caplog.set_level(logging.WARNING, logger="wheelchair_perception.plumbing.bus")
    pub = bus.declare_advanced_publisher(a, KEY, cache_samples=CACHE)
    got: list[int] = []
    misses = bus.MissCounter()
    # Through a wildcard, as echo subscribes: the miss is still named by the key it was on.
    sub = bus.subscribe_advanced(
        b, f"{keys.robot_prefix()}/perception/*", seqs_into(got), misses, history=history
    )
    try:
        wait_matched(a, KEY)
        for i in range(5):
            pub.put(dets(i))
        # (A subscriber meeting a publisher may get its first sets late, from the cache.)
        wait_for(lambda: got[-1:] == [4], BOUND_S, "the first sets")
        before = list(got)
        # 10 sets while the link is down:
        cut_while(a, b, link, lambda: [pub.put(dets(i)) for i in range(5, 15)])
        wait_for(lambda: misses.total > 0, BOUND_S, "a sample-miss report")
        pub.put(dets(15))
        wait_for(lambda: got[-1:] == [15], BOUND_S, "the set after the gap")
        missed = 10 - len(recovered)
        assert got == [*before, *recovered, 15]
        assert misses.total == missed
        assert misses.by_key() == {KEY: missed}
        lines = [r.getMessage() for r in caplog.records if "event=samples_missed" in r.getMessage()]
        assert len(lines) == 1, lines
        assert f"key={KEY} " in lines[0] and f" n={missed} " in lines[0]
    finally:
        sub.undeclare()
        pub.undeclare()


def test_miss_counter_sums_sources_and_rate_limits_its_lines(caplog) -> None:
    caplog.set_level(logging.WARNING)
    log = logging.getLogger("test.misses")
    counter = bus.MissCounter(log, interval_s=3600.0)
    counter.add("k/a", "z1/1", 2)
    counter.add("k/a", "z1/1", 3)  # within the interval: counted, not logged
    counter.add("k/a", "z2/4", 1)
    counter.add("k/b", "z1/2", 4)
    assert counter.total == 10
    assert counter.by_key() == {"k/a": 6, "k/b": 4}
    lines = [r.getMessage() for r in caplog.records]
    assert lines == [
        "event=samples_missed key=k/a source=z1/1 n=2 total=2",
        "event=samples_missed key=k/a source=z2/4 n=1 total=1",
        "event=samples_missed key=k/b source=z1/2 n=4 total=4",
    ]
    later = bus.MissCounter(log, interval_s=0.0)  # every report logged, with the sum so far
    later.add("k/a", "z1/1", 2)
    later.add("k/a", "z1/1", 3)
    assert caplog.records[-1].getMessage().endswith("n=3 total=5")


def test_advanced_publisher_refuses_a_bad_cache_size() -> None:
    with pytest.raises(ValueError, match="cache_samples 0"):
        bus.declare_advanced_publisher(None, KEY, cache_samples=0)  # type: ignore[arg-type]


def test_controller_status_leaves_samples_missed_out_while_zero() -> None:
    # A reader older than the field refuses unknown keys: a healthy link sends none.
    old_fields = set(ControllerStatus.model_fields) - {"samples_missed"}
    body = msgpack.unpackb(encode(ControllerStatus(stamp_ns=1)))
    assert set(body) - {"schema", "version"} == old_fields
    assert decode(encode(ControllerStatus(stamp_ns=1)), ControllerStatus).samples_missed == 0
    counted = msgpack.unpackb(encode(ControllerStatus(stamp_ns=1, samples_missed=7)))
    assert counted["samples_missed"] == 7
    back = decode(encode(ControllerStatus(stamp_ns=1, samples_missed=7)), ControllerStatus)
    assert back.samples_missed == 7
