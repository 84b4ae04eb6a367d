"""A warning when ``--connect`` reaches nobody: a typo'd address must not look like silence.

A Zenoh peer whose ``--connect`` endpoints are unreachable opens fine and retries in the
background: the command then runs, publishing to nobody and hearing nothing, with no sign of
why. :func:`watch_reach` checks, a few seconds after the session opened, whether it has any
router or peer, and says so once (a WARNING log line and ``perception <command>: warning: …``
on stderr) when it has none.
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
import time
from collections.abc import Sequence
from typing import Any

log = logging.getLogger(__name__)

#: How long a session may take to reach a connect endpoint before the warning, s. Zenoh links
#: to a reachable loopback or LAN endpoint in well under a second; a few seconds leaves margin
#: for a loaded host and for TLS.
REACH_TIMEOUT_S = 3.0
_POLL_S = 0.1


def has_remote(session: Any) -> bool:
    """Whether ``session`` is linked to at least one router or peer."""
    info = session.info
    return bool(list(info.routers_zid()) or list(info.peers_zid()))


def watch_reach(
    session: Any,
    args: argparse.Namespace | Sequence[str],
    prog: str,
    *,
    timeout_s: float = REACH_TIMEOUT_S,
) -> threading.Thread | None:
    """Warn once, from a daemon thread, when the ``--connect`` endpoints reach nobody in time.

    Args:
        session: the open Zenoh session.
        args: the parsed options (their ``connect`` list) or the endpoints themselves.
        prog: ``perception <command>``, the prefix of the stderr line.
        timeout_s: how long to wait for a first router or peer, s.

    Returns:
        The watching thread (tests join it), or None without ``--connect`` endpoints.
    """
    if isinstance(args, argparse.Namespace):
        endpoints = list(getattr(args, "connect", None) or [])
    else:
        endpoints = list(args)
    if not endpoints:
        return None
    thread = threading.Thread(
        target=_watch,
        args=(session, endpoints, prog, timeout_s),
        name="zenoh-reach",
        daemon=True,
    )
    thread.start()
    return thread


def _watch(session: Any, endpoints: list[str], prog: str, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            if session.is_closed() or has_remote(session):
                return
        except Exception:  # the session went away under us: nothing to say
            return
        if time.monotonic() >= deadline:
            break
        time.sleep(_POLL_S)
    joined = " ".join(endpoints)
    log.warning("event=zenoh_unreached connect=%s after_s=%g", ",".join(endpoints), timeout_s)
    print(
        f"{prog}: warning: --connect {joined}: no router or peer reached within "
        f"{timeout_s:g} s (still retrying; is it running, is the address and port right?)",
        file=sys.stderr,
    )
