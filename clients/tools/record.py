"""``perception record DIR``: record frames and detections into a recording ``replay`` reads."""

from __future__ import annotations

import json
import logging
import os
import queue
import shutil
import sys
import threading
import time
from pathlib import Path
from typing import Any

import cv2

from clients.tools.common import payload_of, tool_parser, wait_until_stopped
from schemas import keys
from schemas.detections import DetectionSet
from schemas.frames import RgbdFrame
from schemas.wire import WireError, decode
from service.bus import open_session, setup_logging

log = logging.getLogger(__name__)

TUM_HEADER = "# {what}\n# file: '{name}'\n# timestamp filename\n"


class RecordingWriter:
    """Writes the TUM RGB-D layout (+ intrinsics.json, detections.jsonl) into a temp dir.

    ``close()`` renames it into place, so an interrupted recording is never half-written.
    """

    def __init__(self, out_dir: Path) -> None:
        self.out_dir = out_dir
        self.tmp = out_dir.with_name(f".{out_dir.name}.partial-{os.getpid()}")
        if out_dir.exists():
            raise FileExistsError(f"{out_dir} already exists")
        (self.tmp / "rgb").mkdir(parents=True)
        (self.tmp / "depth").mkdir()
        self._rgb = open(self.tmp / "rgb.txt", "w")  # noqa: SIM115 - closed in close()
        self._depth = open(self.tmp / "depth.txt", "w")  # noqa: SIM115
        self._dets = open(self.tmp / "detections.jsonl", "w")  # noqa: SIM115
        self._rgb.write(TUM_HEADER.format(what="color images", name=out_dir.name))
        self._depth.write(TUM_HEADER.format(what="depth images", name=out_dir.name))
        self.frames = 0
        self.detection_sets = 0
        self._intrinsics_written = False

    def add_frame(self, frame: RgbdFrame) -> None:
        """Write one color/depth pair."""
        stamp = f"{frame.stamp_ns / 1e9:.6f}"
        cv2.imwrite(str(self.tmp / "rgb" / f"{stamp}.png"), frame.color_array())
        cv2.imwrite(str(self.tmp / "depth" / f"{stamp}.png"), frame.depth_array())
        self._rgb.write(f"{stamp} rgb/{stamp}.png\n")
        self._depth.write(f"{stamp} depth/{stamp}.png\n")
        if not self._intrinsics_written:
            (self.tmp / "intrinsics.json").write_text(
                json.dumps(frame.intrinsics.model_dump(), indent=2)
            )
            if frame.mount is not None:
                (self.tmp / "mount.json").write_text(json.dumps(frame.mount.model_dump()))
            self._intrinsics_written = True
        self.frames += 1

    def add_detections(self, ds: DetectionSet) -> None:
        """Append one DetectionSet as a JSON line."""
        self._dets.write(ds.model_dump_json() + "\n")
        self.detection_sets += 1

    def close(self) -> Path:
        """Finish and move the recording into place."""
        for f in (self._rgb, self._depth, self._dets):
            f.close()
        if self.frames == 0:
            shutil.rmtree(self.tmp)
            raise RuntimeError("no frame received: nothing recorded")
        self.tmp.rename(self.out_dir)
        return self.out_dir


def main(argv: list[str] | None = None) -> int:
    """Record until Ctrl-C, ``--duration`` or ``--frames``."""
    ap = tool_parser("perception record", __doc__)
    ap.add_argument("out", type=Path, help="recording directory to create")
    ap.add_argument("--duration", type=float, help="stop after S seconds")
    ap.add_argument("--frames", type=int, help="stop after N frames")
    args = ap.parse_args(argv)
    setup_logging(args.log_level)
    try:
        writer = RecordingWriter(args.out)
    except FileExistsError as exc:
        print(f"perception record: {exc}", file=sys.stderr)
        return 2
    items: queue.Queue[tuple[str, bytes]] = queue.Queue(maxsize=256)
    stop = threading.Event()
    bad = {"n": 0}

    def feed(kind: str) -> Any:
        def cb(sample: Any) -> None:
            try:
                items.put_nowait((kind, payload_of(sample)))
            except queue.Full:
                log.warning("event=record_overflow kind=%s", kind)

        return cb

    def write_loop() -> None:
        while not (stop.is_set() and items.empty()):
            try:
                kind, payload = items.get(timeout=0.1)
            except queue.Empty:
                continue
            try:
                if kind == "frame":
                    if args.frames and writer.frames >= args.frames:
                        continue  # frames still queued when the limit was reached
                    writer.add_frame(decode(payload, RgbdFrame))
                    if args.frames and writer.frames >= args.frames:
                        stop.set()
                else:
                    writer.add_detections(decode(payload, DetectionSet))
            except WireError as exc:
                bad["n"] += 1
                log.warning("event=record_rejected error=%r", str(exc))

    session = open_session(args)
    thread = threading.Thread(target=write_loop, name="record-writer")
    thread.start()
    try:
        subs = [
            session.declare_subscriber(keys.camera_rgbd(args.robot), feed("frame")),
            session.declare_subscriber(keys.detections(args.robot), feed("dets")),
        ]
        t0 = time.monotonic()
        wait_until_stopped(stop, args.duration)
        for s in subs:
            s.undeclare()
    finally:
        stop.set()
        thread.join()
        session.close()
    try:
        out = writer.close()
    except RuntimeError as exc:
        print(f"perception record: {exc}", file=sys.stderr)
        return 1
    print(
        f"recorded {writer.frames} frames and {writer.detection_sets} detection sets "
        f"in {time.monotonic() - t0:.1f} s to {out} ({bad['n']} malformed rejected)"
    )
    return 0
