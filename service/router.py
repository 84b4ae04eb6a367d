"""``perception router``: the Zenoh router of the wheelchair, where TLS and ACL are enforced."""

from __future__ import annotations

import argparse
import logging
import sys
import threading
from typing import Any

from wheelchair_perception.plumbing import sdnotify
from wheelchair_perception.plumbing.children import install_stop_handlers
from wheelchair_perception.schemas import keys

log = logging.getLogger(__name__)


def build_parser() -> argparse.ArgumentParser:
    """Options of ``perception router``."""
    from wheelchair_perception.plumbing.cliopts import command_parser

    ap = command_parser("perception router", __doc__, daemon=True, zenoh=True)
    ap.add_argument("--robot", default=keys.DEFAULT_ROBOT, help="robot id (liveliness token)")
    ap.add_argument(
        "--status-period",
        type=float,
        default=30.0,
        help="seconds between status log lines (0: never)",
    )
    return ap


def run(session: Any, stop: threading.Event, *, robot: str, status_period_s: float) -> None:
    """Hold the router session open until ``stop``: liveliness, systemd readiness, watchdog.

    Args:
        session: an open Zenoh session in router mode.
        stop: set to return.
        robot: robot id of the liveliness token ``wheelchair/<robot>/alive/router``.
        status_period_s: period of the status log line, seconds (0: never).
    """
    token = session.liveliness().declare_token(keys.alive(robot, "router"))
    sdnotify.notify_ready(status=f"routing zid={session.info.zid()}")
    sdnotify.start_watchdog(stop, healthy=lambda: not session.is_closed())
    log.info("event=router_ready zid=%s", session.info.zid())
    try:
        while not stop.wait(status_period_s or None):
            routers = list(session.info.routers_zid())
            peers = list(session.info.peers_zid())
            log.info("event=router_status routers=%d peers=%d", len(routers), len(peers))
    finally:
        sdnotify.notify_stopping()
        token.undeclare()


def main(argv: list[str] | None = None) -> int:
    """``perception router --zenoh-config CERTS/zenoh-router.json5``."""
    from wheelchair_perception.plumbing.bus import open_session
    from wheelchair_perception.plumbing.logs import setup_logging
    from wheelchair_perception.plumbing.reach import watch_reach

    parser = build_parser()
    args = parser.parse_args(argv)
    setup_logging(args.log_level)
    if args.mode is None:
        args.mode = "router"
    elif args.mode != "router":
        parser.error(f"argument --mode: must be router (got {args.mode})")
    stop = threading.Event()
    install_stop_handlers(stop)  # SIGINT and SIGTERM: a clean shutdown
    # A missing or invalid config (ZenohConfigError, exit 2) and a session Zenoh refuses to
    # open (SessionError: a busy port, a bad certificate; exit 1) reach the dispatcher, which
    # prints them as one line.
    session = open_session(args)
    watch_reach(session, args, "perception router")
    try:
        run(session, stop, robot=args.robot, status_period_s=args.status_period)
    finally:
        session.close()
    log.info("event=router_stop")
    return 0


if __name__ == "__main__":
    sys.exit(main())
