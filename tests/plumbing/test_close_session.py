"""plumbing.bus.close_session: what a process declared is undeclared, then its session closed."""

from __future__ import annotations

import pytest
import zenoh
from wheelchair_perception.plumbing.bus import close_session, zenoh_config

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
