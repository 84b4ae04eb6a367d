"""systemd's sd_notify protocol (READY, WATCHDOG, STOPPING), no dependency; no-op off systemd."""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
from collections.abc import Callable

log = logging.getLogger(__name__)

# The protocol is defined by these variables, which systemd sets for Type=notify units and
# WatchdogSec=: this module is the only place that reads them.
_SOCKET_VAR = "NOTIFY_SOCKET"
_WATCHDOG_USEC_VAR = "WATCHDOG_USEC"
_WATCHDOG_PID_VAR = "WATCHDOG_PID"

_last_ping = 0.0
_ping_lock = threading.Lock()


def _address() -> str | None:
    addr = os.environ.get(_SOCKET_VAR)
    if not addr:
        return None
    if addr.startswith("@"):  # abstract namespace socket
        return "\0" + addr[1:]
    if addr.startswith("/"):
        return addr
    log.debug("event=sdnotify_unsupported_address address=%s", addr)  # e.g. vsock:…
    return None


def notify(*states: str) -> bool:
    """Send ``KEY=value`` states to systemd in one datagram.

    Args:
        states: e.g. ``"READY=1"``, ``"STATUS=serving"``.

    Returns:
        True when a datagram was sent; False outside systemd or on any error (never raises:
        a notification must not take the service down).
    """
    addr = _address()
    if addr is None or not states:
        return False
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as sock:
            sock.sendto("\n".join(states).encode(), addr)
    except OSError as exc:
        log.warning("event=sdnotify_failed states=%s error=%r", ",".join(states), str(exc))
        return False
    return True


def notify_ready(status: str | None = None) -> bool:
    """``READY=1`` (with an optional ``STATUS=``): the unit is started, dependents may go."""
    states = ["READY=1", f"MAINPID={os.getpid()}"]
    if status:
        states.append(f"STATUS={status}")
    return notify(*states)


def notify_status(status: str) -> bool:
    """``STATUS=…``: one line shown by ``systemctl status``."""
    return notify(f"STATUS={status}")


def notify_stopping() -> bool:
    """``STOPPING=1``: a clean shutdown has begun (the watchdog no longer applies)."""
    return notify("STOPPING=1")


def watchdog_interval_s() -> float | None:
    """The unit's ``WatchdogSec`` in seconds, or None when no watchdog applies to this process."""
    usec = os.environ.get(_WATCHDOG_USEC_VAR)
    if not usec or _address() is None:
        return None
    pid = os.environ.get(_WATCHDOG_PID_VAR)
    if pid and pid.strip() != str(os.getpid()):
        return None  # meant for another process (e.g. our parent)
    try:
        interval = int(usec) / 1e6
    except ValueError:
        return None
    return interval if interval > 0 else None


def watchdog_ping() -> bool:
    """``WATCHDOG=1``, at most every quarter of the interval: cheap to call in a hot loop.

    Call it from the loop whose progress proves the process healthy (the event loop, the
    publishing loop), so that a hung loop is what systemd detects and restarts.

    Returns:
        True when a ping was sent now.
    """
    global _last_ping
    interval = watchdog_interval_s()
    if interval is None:
        return False
    now = time.monotonic()
    with _ping_lock:
        if now - _last_ping < interval / 4:
            return False
        _last_ping = now
    return notify("WATCHDOG=1")


def start_watchdog(
    stop_event: threading.Event,
    healthy: Callable[[], bool] | None = None,
    period_s: float | None = None,
) -> threading.Thread | None:
    """Ping the watchdog from a daemon thread until ``stop_event`` is set.

    Args:
        stop_event: set it to stop the thread.
        healthy: called before each ping; a False (or an exception) skips the ping, so a
            process whose main loop is stuck is restarted by systemd after ``WatchdogSec``.
            Without it the thread only proves that the interpreter runs.
        period_s: ping period (default: half of ``WatchdogSec``).

    Returns:
        The started thread, or None when no watchdog is configured (nothing to do).
    """
    interval = watchdog_interval_s()
    if interval is None:
        return None
    period = period_s if period_s is not None else interval / 2

    def _run() -> None:
        while not stop_event.is_set():
            try:
                ok = healthy() if healthy is not None else True
            except Exception:
                log.exception("event=watchdog_health_check_failed")
                ok = False
            if ok:
                notify("WATCHDOG=1")
            else:
                log.warning("event=watchdog_skipped reason=unhealthy")
            stop_event.wait(period)

    thread = threading.Thread(target=_run, name="sd-watchdog", daemon=True)
    thread.start()
    log.info("event=watchdog_start interval_s=%.1f period_s=%.1f", interval, period)
    return thread
