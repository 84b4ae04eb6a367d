"""``perception query [LABEL]``: ask the service for the latest detection of each label."""

from __future__ import annotations

import json
import sys
import time
from typing import Any

from wheelchair_perception.plumbing.bus import open_session
from wheelchair_perception.plumbing.logs import setup_logging
from wheelchair_perception.plumbing.reach import REACH_TIMEOUT_S, watch_reach
from wheelchair_perception.schemas import keys
from wheelchair_perception.schemas.detections import Detection
from wheelchair_perception.schemas.wire import WireError, decode

from .common import payload_of, summarize, tool_parser

_EPILOG = (
    "Output: one line a detection on stdout; with --json one document "
    '{"detections": [Detection, ...]} (schemas/json/Detection.json). Exit 1 when no live '
    "detection answered within --timeout."
)


def main(argv: list[str] | None = None) -> int:
    """Query ``…/perception/latest/<LABEL>`` (all labels by default) and print the replies."""
    ap = tool_parser("perception query", __doc__, epilog=_EPILOG)
    ap.add_argument("label", nargs="?", default="**", help="class label (default: all)")
    ap.add_argument(
        "--json", action="store_true", help="machine-readable: one JSON document on stdout"
    )
    ap.add_argument("--timeout", type=float, default=2.0, help="seconds to wait for replies")
    args = ap.parse_args(argv)
    setup_logging(args.log_level)
    session = open_session(args)
    watch_reach(session, args, "perception query", timeout_s=min(REACH_TIMEOUT_S, args.timeout))
    found: list[Detection] = []
    try:
        # A fresh session may ask before the service's queryable is routed to it: ask again
        # until an answer comes or the timeout is spent.
        deadline = time.monotonic() + args.timeout
        replies: list[Any] = []
        while not replies and time.monotonic() < deadline:
            step = max(0.05, min(0.5, deadline - time.monotonic()))
            replies = list(session.get(keys.latest(args.robot, args.label), timeout=step))
        for reply in replies:
            if reply.ok is None:
                err = reply.err.payload.to_string() if reply.err is not None else "?"
                print(f"error reply: {err}", file=sys.stderr)
                continue
            try:
                found.append(decode(payload_of(reply.ok), Detection))
            except WireError as exc:
                print(f"rejected reply on {reply.ok.key_expr}: {exc}", file=sys.stderr)
    finally:
        session.close()
    if args.json:
        print(json.dumps({"detections": [d.model_dump(mode="json") for d in found]}))
    else:
        for d in found:
            print(summarize(d))
        if not found:
            print(
                f"no live detection for {args.label!r} (is `perception serve` running?)",
                file=sys.stderr,
            )
    return 0 if found else 1
