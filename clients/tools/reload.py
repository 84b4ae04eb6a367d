"""``perception reload [--model DIR]``: ask the running service to swap its model.

Sends a ReloadRequest on ``wheelchair/<robot>/perception/control/reload`` and prints the
service's ReloadReply, which comes after the switch or the failure (a swap takes the new
workers' start: seconds to tens of seconds). Exit status: 0 switched, 1 the swap failed or was
refused (the old model keeps serving; the error is printed), 2 no reply within ``--timeout``.
On the secure LAN only the roles the router's ACL allows may ask (the dashboard's certificate).
"""

from __future__ import annotations

import json
import logging
import sys
import time
from datetime import datetime, timezone
from typing import Any

from wheelchair_perception.plumbing.bus import open_session
from wheelchair_perception.plumbing.logs import setup_logging
from wheelchair_perception.plumbing.reach import watch_reach
from wheelchair_perception.schemas import keys
from wheelchair_perception.schemas.control import ReloadReply, ReloadRequest
from wheelchair_perception.schemas.wire import WireError, decode, encode

from .common import payload_of, tool_parser

log = logging.getLogger(__name__)

#: Default wait for the reply, s: beyond the service's own limit on a new model's start
#: (``ServeConfig.reload_timeout_s``, 180 s), so that a slow load ends in its failure reply.
DEFAULT_TIMEOUT_S = 200.0


def ask(session: Any, robot: str, request: ReloadRequest, timeout_s: float) -> list[Any]:
    """Send the request; the replies (empty when none came within ``timeout_s``).

    A fresh session may ask before the service's queryable is routed to it: such a query ends at
    once with no reply, and is sent again until ``timeout_s`` is spent. A query the service
    received is never repeated (it would start a second swap).
    """
    key = keys.control_reload(robot)
    payload = encode(request)
    deadline = time.monotonic() + timeout_s
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            return []
        t0 = time.monotonic()
        replies = list(session.get(key, payload=payload, timeout=left))
        if replies:
            return replies
        if time.monotonic() - t0 >= min(left, 1.0) * 0.9:
            return []  # it waited: a queryable had the query and did not answer in time
        time.sleep(min(0.2, max(0.0, deadline - time.monotonic())))


def _print(reply: ReloadReply, as_json: bool) -> None:
    if as_json:
        print(json.dumps(reply.model_dump(mode="json")))
        return
    if reply.ok:
        when = (
            datetime.fromtimestamp(reply.switched_ns / 1e9, tz=timezone.utc).isoformat()
            if reply.switched_ns is not None
            else "?"
        )
        print(f"reloaded: model {reply.model_id} serving since {when}")
    else:
        print(f"reload failed: {reply.error} (still serving {reply.model_id})", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    """Ask for the reload and print the reply (exit 0 ok, 1 failed, 2 no reply)."""
    ap = tool_parser("perception reload", __doc__)
    ap.add_argument(
        "--model",
        help="model folder on the service's host: absolute, or relative to its reload_root "
        "(default: reload the service's own model folder)",
    )
    ap.add_argument(
        "--timeout",
        type=float,
        default=DEFAULT_TIMEOUT_S,
        help=f"seconds to wait for the reply (default {DEFAULT_TIMEOUT_S:g})",
    )
    ap.add_argument("--by", default="perception-reload", help="requester name, for the log")
    ap.add_argument("--json", action="store_true", help="print the reply as JSON on stdout")
    args = ap.parse_args(argv)
    if args.timeout <= 0:
        ap.error("--timeout must be > 0")
    setup_logging(args.log_level)
    try:
        request = ReloadRequest(model_dir=args.model or None, requested_by=args.by[:64])
    except ValueError as exc:
        ap.error(f"--model: {str(exc).splitlines()[-1]}")
    session = open_session(args)
    watch_reach(session, args, "perception reload")
    try:
        replies = ask(session, args.robot, request, args.timeout)
    finally:
        session.close()
    for r in replies:
        if r.ok is None:
            err = r.err.payload.to_string() if r.err is not None else "?"
            print(f"perception reload: error: error reply: {err}", file=sys.stderr)
            return 1
        try:
            reply = decode(payload_of(r.ok), ReloadReply)
        except WireError as exc:
            print(f"perception reload: error: unreadable reply: {exc}", file=sys.stderr)
            return 1
        _print(reply, args.json)
        return 0 if reply.ok else 1
    print(
        f"perception reload: error: no reply on {keys.control_reload(args.robot)} within "
        f"{args.timeout:g} s (is `perception serve` running, and may this node ask?)",
        file=sys.stderr,
    )
    return 2
