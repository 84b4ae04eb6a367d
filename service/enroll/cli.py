"""``perception enroll LABEL --from PATH | --live [--box …] [--model BASE] --out MODEL``."""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import queue
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from wheelchair_perception.plumbing.logs import setup_logging
from wheelchair_perception.schemas import keys
from wheelchair_perception.schemas.frames import RgbdFrame

from ..vision2d.errors import Vision2DError
from .build import EnrollConfig, EnrollSummary, enroll
from .errors import EnrollError
from .follow import FollowConfig
from .target import parse_box

logger = logging.getLogger(__name__)

EXIT_BAD_INPUT = 2
PROG = "perception enroll"
#: Live frames are kept at this rate at most (a 10 s pass: 150 frames), Hz.
LIVE_RATE_HZ = 15.0

#: Opens a recording (``capture replay``'s reader, handed in by the dispatcher: the service
#: may not import the drivers) as an iterable of frames with ``connect``/``disconnect``.
OpenRecording = Callable[..., Any]


def _parser() -> argparse.ArgumentParser:
    from wheelchair_perception.plumbing.cliopts import command_parser

    p = command_parser(
        PROG,
        "Teach the 2D model a new object from a pass of the chair's RGB-D camera "
        "around it (about 10 s, moving round it by ±45°): the object is found in the first "
        "frame (--box, else the depth cluster on the floor nearest the image centre), "
        "followed, and crops at distinct viewpoints are added to --model as a new class.",
        daemon=False,
        zenoh=True,  # --live
        epilog="Output: the stages as `[stage] detail` on stderr, a summary table on stdout; "
        "with --json "
        'one JSON document {"model": OUT, "label": ..., "views": ..., ...} (the summary\'s '
        "fields) on stdout, its warnings on stderr.",
    )
    p.add_argument("label", help="name of the new class")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--from", dest="path", type=Path, help="what `capture replay` reads")
    src.add_argument("--live", action="store_true", help="frames from the camera key")
    p.add_argument("--seconds", type=float, default=10.0, help="--live: seconds to record")
    p.add_argument("--box", help="U1,V1,U2,V2: the object in the first frame, pixels")
    p.add_argument("--model", type=Path, help="model to add the class to (default: a new one)")
    p.add_argument("--out", type=Path, required=True, help="model directory to write")
    p.add_argument(
        "--spacing-deg", type=float, default=15.0, help="angle between kept views, degrees"
    )
    p.add_argument("--max-frames", type=int, default=600, help="frames read at most")
    p.add_argument("--augment", action="store_true", help="add 15° synthetic views of each crop")
    p.add_argument(
        "--json", action="store_true", help="machine-readable: the summary as JSON on stdout"
    )
    p.add_argument("--robot", default=keys.DEFAULT_ROBOT, help="--live: robot id")
    return p


def _recording_frames(
    path: Path, open_recording: OpenRecording | None, limit: int
) -> Iterator[RgbdFrame]:
    """The recording's frames in order (at most ``limit``)."""
    if open_recording is None:
        raise EnrollError("reading recordings needs `perception enroll` (the dispatcher)")
    if not path.exists():
        raise EnrollError(f"recording {path} does not exist")
    source = open_recording(path, realtime=False)
    try:
        source.connect()
    except Exception as exc:
        raise EnrollError(f"cannot read {path}: {' '.join(str(exc).split())}") from exc
    n = 0
    try:
        for frame in source:
            if n >= limit:
                break
            n += 1
            yield frame
    finally:
        source.disconnect()
    if n == 0:
        why = getattr(source, "failure", None)
        raise EnrollError(f"{path} holds no readable frame" + (f" ({why})" if why else ""))


def _live_frames(args: argparse.Namespace) -> list[RgbdFrame]:
    """Frames from the camera key for ``--seconds`` (at most LIVE_RATE_HZ of them a second)."""
    from wheelchair_perception.plumbing.bus import open_session, subscribe_threadsafe
    from wheelchair_perception.schemas.wire import WireError, check_stamp, decode

    payloads: queue.Queue[bytes] = queue.Queue(maxsize=4)
    from wheelchair_perception.plumbing.reach import watch_reach

    session = open_session(args)
    watch_reach(session, args, PROG)
    frames: list[RgbdFrame] = []
    done = threading.Event()

    def on_payload(payload: bytes, _key: str) -> None:
        if not done.is_set():
            # Latest-frame-wins: the pass has plenty of frames.
            with contextlib.suppress(queue.Full):
                payloads.put_nowait(payload)

    sub = subscribe_threadsafe(session, keys.camera_rgbd(args.robot), on_payload)
    t_end = time.monotonic() + args.seconds
    last = -1.0
    try:
        while time.monotonic() < t_end and len(frames) < args.max_frames:
            try:
                payload = payloads.get(timeout=0.1)
            except queue.Empty:
                continue
            now = time.monotonic()
            if now - last < 1.0 / LIVE_RATE_HZ:
                continue
            try:
                frame = decode(payload, RgbdFrame)
                check_stamp(frame.stamp_ns)
            except WireError as exc:
                logger.warning("event=bad_input kind=frame detail=%r", str(exc))
                continue
            frames.append(frame)
            last = now
            _say("record", f"{len(frames)} frames")
    finally:
        done.set()
        sub.undeclare()
        session.close()
    if not frames:
        raise EnrollError(
            f"no frame on {keys.camera_rgbd(args.robot)} in {args.seconds:g} s: is the capture "
            f"running?"
        )
    return frames


def _say(stage: str, detail: str) -> None:
    print(f"[{stage}] {detail}", file=sys.stderr, flush=True)


def _print_summary(s: EnrollSummary, out: Path) -> None:
    print(f"model      {out}")
    print(f"class      {s.label} (found by {s.found_by})")
    print(f"frames     {s.frames} read, {s.tracked_frames} tracked")
    print(f"views      {s.views} kept, {s.features_per_view:.0f} keypoints per view")
    print(
        f"viewpoints yaw {s.yaw_deg[0]:+.0f}..{s.yaw_deg[1]:+.0f}° "
        f"(spread {s.yaw_spread_deg:.0f}°), pitch {s.pitch_deg[0]:+.0f}..{s.pitch_deg[1]:+.0f}°"
    )
    if s.size_lwh_m is not None:
        size = " × ".join(f"{v:.2f}" for v in s.size_lwh_m)
        print(f"size       {size} m (l × w × h, its views' boxes; completes partly seen boxes)")
    else:
        print("size       not measured (fewer than two views gave a box)")
    print(f"classes    {len(s.classes)}: {', '.join(s.classes)}")
    print(f"time       {s.seconds:.1f} s")
    for w in s.warnings:
        print(f"{PROG}: warning: {w}", file=sys.stderr)


def _run(args: argparse.Namespace, open_recording: OpenRecording | None) -> int:
    from ..vision2d.store import check_model_destination, load_model, save_model

    box = parse_box(args.box) if args.box is not None else None
    if not 1 <= args.max_frames <= 100_000:
        raise EnrollError("--max-frames must be between 1 and 100000")
    if args.live and not 0 < args.seconds <= 600:
        raise EnrollError("--seconds must be in (0, 600]")
    # Before any work: --out must not be a folder of the user's files.
    check_model_destination(args.out)
    base = None
    if args.model is not None:
        _say("load", str(args.model))
        base = load_model(args.model)
    config = EnrollConfig(follow=FollowConfig(spacing_deg=args.spacing_deg), augment=args.augment)
    if args.live:
        _say("record", f"{args.seconds:g} s from {keys.camera_rgbd(args.robot)}")
        frames: Any = _live_frames(args)
        source = f"live:{keys.camera_rgbd(args.robot)}"
    else:
        _say("read", str(args.path))
        frames = _recording_frames(args.path, open_recording, args.max_frames)
        source = str(args.path)
    model, summary = enroll(
        frames, args.label, box=box, base=base, config=config, progress=_say, source=source
    )
    _say("save", str(args.out))
    save_model(model, args.out)
    if args.json:
        print(json.dumps({"model": str(args.out), **summary.to_dict()}))
        for w in summary.warnings:
            print(f"{PROG}: warning: {w}", file=sys.stderr)
    else:
        _print_summary(summary, args.out)
    return 0


def main(argv: list[str] | None = None, *, open_recording: OpenRecording | None = None) -> int:
    """``perception enroll``; ``open_recording`` is ``capture replay``'s reader class."""
    args = _parser().parse_args(argv)
    setup_logging(getattr(logging, args.log_level))
    try:
        return _run(args, open_recording)
    except (EnrollError, Vision2DError, FileExistsError, OSError, ValueError) as exc:
        print(f"{PROG}: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return EXIT_BAD_INPUT
