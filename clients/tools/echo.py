"""``perception echo [KEY]``: print the decoded messages on a key expression, live."""

from __future__ import annotations

import json
import logging
import sys
import threading
import time

from wheelchair_perception.plumbing.bus import MissCounter, open_session, subscribe_advanced
from wheelchair_perception.plumbing.logs import setup_logging
from wheelchair_perception.plumbing.reach import watch_reach
from wheelchair_perception.schemas import keys
from wheelchair_perception.schemas.wire import WireError, decode_any

from .common import summarize, tool_parser, wait_until_stopped

log = logging.getLogger(__name__)

_EPILOG = (
    "Output: one line a message on stdout, `HH:MM:SS KEY: summary`; with --json one JSON object "
    'a line (JSON Lines): {"key": KEY, "schema": "DetectionSet", "message": {...}}, the '
    "message as in schemas/json/ without the color and depth bytes. A message that does not "
    "decode prints `KEY: rejected: why`; their count goes to stderr at the end. Detections, "
    "metrics and the controller's status come from cached (advanced) publishers: their last "
    "sample is printed at once, and samples missed (gaps the caches could not fill) are counted "
    "on stderr at the end."
)


def main(argv: list[str] | None = None) -> int:
    """Subscribe to KEY (default: everything of the robot) and print one line a message."""
    ap = tool_parser("perception echo", __doc__, epilog=_EPILOG)
    ap.add_argument("key", nargs="?", help="key expression (default: wheelchair/<robot>/**)")
    ap.add_argument(
        "--json", action="store_true", help="machine-readable: one JSON object a line on stdout"
    )
    ap.add_argument("--count", type=int, help="stop after N messages")
    ap.add_argument("--duration", type=float, help="stop after S seconds")
    ap.add_argument("--no-frames", action="store_true", help="skip camera frames")
    args = ap.parse_args(argv)
    setup_logging(args.log_level)
    key = args.key or f"{keys.robot_prefix(args.robot)}/**"
    stop = threading.Event()
    lock = threading.Lock()
    seen = {"n": 0, "bad": 0}
    misses = MissCounter(log)

    def on_sample(payload: bytes, k: str) -> None:
        if args.no_frames and k.endswith("/camera/rgbd"):
            return
        try:
            msg = decode_any(payload)
        except WireError as exc:
            with lock:
                seen["bad"] += 1
            print(f"{k}: rejected: {exc}", flush=True)
            return
        if args.json:
            data = msg.model_dump(mode="json", exclude={"color", "depth"})
            line = json.dumps({"key": k, "schema": type(msg).__name__, "message": data})
        else:
            line = f"{time.strftime('%H:%M:%S')} {k}: {summarize(msg)}"
        with lock:
            seen["n"] += 1
            print(line, flush=True)
            if args.count and seen["n"] >= args.count:
                stop.set()

    session = open_session(args)
    watch_reach(session, args, "perception echo")
    try:
        # Advanced: the last cached sample of each detections / metrics / status publisher
        # at once (echo --count 1 answers without waiting), gaps counted; frames as ever.
        sub = subscribe_advanced(session, key, on_sample, misses)
        wait_until_stopped(stop, args.duration)
        sub.undeclare()
    finally:
        session.close()
    if seen["bad"]:
        print(f"{seen['bad']} malformed messages rejected", file=sys.stderr)
    if misses.total:
        where = ", ".join(f"{k}: {n}" for k, n in sorted(misses.by_key().items()))
        print(f"{misses.total} samples missed ({where})", file=sys.stderr)
    return 0
