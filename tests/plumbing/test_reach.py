"""plumbing.reach: a warning when ``--connect`` reaches nobody, silence when it reaches someone.

Real Zenoh sessions on loopback. The watch's own timeout is short here (0.5 s); a session
that does reach its peer is given the module's default (3 s) and must stay silent, the join
bounded by that timeout plus margin.
"""

from __future__ import annotations

import argparse
import logging

import pytest
import zenoh
from wheelchair_perception.plumbing.bus import zenoh_config
from wheelchair_perception.plumbing.reach import REACH_TIMEOUT_S, has_remote, watch_reach

from tests.helpers import free_port, wait_for

SHORT_S = 0.5


def _open(**kw: list[str]) -> zenoh.Session:
    return zenoh.open(zenoh_config(**kw))


def test_nobody_at_the_endpoint_warns_once(
    capsys: pytest.CaptureFixture[str], caplog: pytest.LogCaptureFixture
) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"  # nobody listens there
    session = _open(connect=[endpoint])
    try:
        with caplog.at_level(logging.WARNING, logger="wheelchair_perception.plumbing.reach"):
            args = argparse.Namespace(connect=[endpoint])
            thread = watch_reach(session, args, "perception echo", timeout_s=SHORT_S)
            assert thread is not None
            thread.join(timeout=SHORT_S + 10.0)
            assert not thread.is_alive()
    finally:
        session.close()
    [line] = capsys.readouterr().err.strip().splitlines()
    assert line.startswith(f"perception echo: warning: --connect {endpoint}: no router or peer")
    assert [r.getMessage() for r in caplog.records] == [
        f"event=zenoh_unreached connect={endpoint} after_s={SHORT_S:g}"
    ]


def test_a_reached_peer_is_silent(capsys: pytest.CaptureFixture[str]) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    hub = _open(listen=[endpoint])
    session = _open(connect=[endpoint])
    try:
        wait_for(lambda: has_remote(session), REACH_TIMEOUT_S + 10.0, "the peer link")
        thread = watch_reach(session, [endpoint], "perception echo")
        assert thread is not None
        thread.join(timeout=REACH_TIMEOUT_S + 10.0)
        assert not thread.is_alive()
    finally:
        session.close()
        hub.close()
    assert capsys.readouterr().err == ""


def test_no_connect_no_watch() -> None:
    assert watch_reach(object(), argparse.Namespace(connect=[]), "perception echo") is None
    assert watch_reach(object(), [], "perception echo") is None


def test_a_closed_session_ends_the_watch_quietly(capsys: pytest.CaptureFixture[str]) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = _open(connect=[endpoint])
    session.close()  # the command ended before the timeout
    thread = watch_reach(session, [endpoint], "perception query", timeout_s=SHORT_S)
    assert thread is not None
    thread.join(timeout=SHORT_S + 10.0)
    assert capsys.readouterr().err == ""
