"""plumbing.bus helpers: close_session (undeclare, then close) and decode_sample."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import zenoh
from wheelchair_perception.plumbing.bus import close_session, decode_sample, zenoh_config
from wheelchair_perception.schemas.detections import DetectionSet, Metrics
from wheelchair_perception.schemas.wire import encode

from tests.helpers import free_port


def test_close_session_undeclares_each_entity_then_closes() -> None:
    zenoh.init_log_from_env_or("error")
    session = zenoh.open(zenoh_config(listen=[f"tcp/127.0.0.1:{free_port()}"]))
    pub = session.declare_publisher("test/close/a")
    sub = session.declare_subscriber("test/close/a", lambda _sample: None)
    token = session.liveliness().declare_token("test/close/alive")
    close_session(session, [pub, sub, token])
    assert session.is_closed()
    with pytest.raises(zenoh.ZError, match="ndeclared"):
        pub.put(b"x")


def _sample(payload: bytes) -> SimpleNamespace:
    """What a subscriber callback reads of a sample: ``payload.to_bytes()``."""
    return SimpleNamespace(payload=SimpleNamespace(to_bytes=lambda: payload))


def test_decode_sample_gives_the_message_or_none_for_bad_input() -> None:
    ds = DetectionSet(robot="r1", seq=7, stamp_ns=1, published_ns=2, detections=[])
    assert decode_sample(_sample(encode(ds)), DetectionSet) == ds
    assert decode_sample(_sample(b"\x00garbage"), DetectionSet) is None
    assert decode_sample(_sample(encode(ds)), Metrics) is None  # the wrong schema
