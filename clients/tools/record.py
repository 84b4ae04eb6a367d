"""``perception record DIR``: record frames and detections into a recording ``replay`` reads.

``--format tum`` (the default, the thesis benchmarks' layout): TUM RGB-D ``rgb.txt``/``depth.txt``
lists of ``timestamp filename`` lines, colour PNGs and 16-bit depth PNGs at the TUM convention of
5000 units per metre (said in ``depth.txt``'s header and in ``intrinsics.json``; a depth beyond
13.1 m is recorded as no reading), ``intrinsics.json``, ``mount.json`` and
``detections.jsonl``. ``--format mcap``: a rosbag2 MCAP recording of ROS 2 messages
(``record_mcap.py``).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import queue
import shutil
import sys
import threading
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any, Union

import cv2
import numpy as np
from wheelchair_perception.plumbing.bus import MissCounter, open_session, subscribe_advanced
from wheelchair_perception.plumbing.logs import BadInputLog, setup_logging
from wheelchair_perception.plumbing.reach import watch_reach
from wheelchair_perception.schemas import keys
from wheelchair_perception.schemas.detections import DetectionSet
from wheelchair_perception.schemas.frames import RgbdFrame
from wheelchair_perception.schemas.wire import (
    DEFAULT_FUTURE_TOLERANCE_S,
    StampError,
    WireError,
    check_stamp,
    decode,
)

from .common import payload_of, tool_parser, wait_until_stopped

if TYPE_CHECKING:
    from .record_mcap import McapRecordingWriter

log = logging.getLogger(__name__)

TUM_HEADER = "# {what}\n# file: '{name}'\n# timestamp filename\n"
#: Depth PNG units per metre of the TUM RGB-D benchmark (its readers divide by 5000).
TUM_DEPTH_SCALE = 5000.0
TUM_DEPTH_HEADER = (
    "# depth images: 16-bit PNG, {scale:g} units per metre (TUM RGB-D), 0 = no reading\n"
)


class RecordingError(Exception):
    """A write of the recording failed (disk full, unwritable folder…); the message says which."""


def _reason(exc: OSError) -> str:
    return exc.strerror or str(exc)


class _LineFile:
    """An append-only text file written a whole line at a time, or not at all.

    Unbuffered, so a full disk fails the write that hit it (not a later flush), and a line
    written in part is truncated away: the file always ends with a complete line.
    """

    def __init__(self, path: Path, shown: Path | None = None) -> None:
        self.path = path
        self.shown = shown or path  # the name in messages: where the file ends up
        self._f = open(path, "ab", buffering=0)  # noqa: SIM115 - closed in close()
        self._size = 0

    def write(self, text: str) -> None:
        data = memoryview(text.encode("utf-8"))
        done = 0
        try:
            while done < len(data):
                n = self._f.write(data[done:])
                if not n:
                    raise OSError(f"no byte written to {self.shown}")
                done += n
        except OSError as exc:
            with contextlib.suppress(OSError):
                self._f.truncate(self._size)
            raise RecordingError(f"cannot write {self.shown}: {_reason(exc)}") from exc
        self._size += done

    def close(self) -> None:
        self._f.close()


def _write_file(path: Path, data: bytes, shown: Path) -> None:
    """Write a file whole; a partial file (a full disk) is removed. ``shown``: its final name."""
    try:
        with open(path, "wb") as fh:
            fh.write(data)
    except OSError as exc:
        with contextlib.suppress(OSError):
            path.unlink()
        raise RecordingError(f"cannot write {shown}: {_reason(exc)}") from exc


def _write_png(path: Path, image: np.ndarray, shown: Path) -> None:
    # Encoded in memory, written by Python: a failed write raises with the OS's reason, where
    # cv2.imwrite only returns False (a full disk once recorded "25 frames" and 0 images).
    try:
        ok, buf = cv2.imencode(".png", image)
    except cv2.error as exc:
        raise RecordingError(f"cannot encode {path.name}: {exc}") from exc
    if not ok:
        raise RecordingError(f"cannot encode {path.name} as PNG")
    _write_file(path, buf.tobytes(), shown)


def tum_depth(frame: RgbdFrame) -> np.ndarray:
    """The frame's depth at ``TUM_DEPTH_SCALE`` units per metre (uint16; 0 = no reading,
    also where the depth is beyond the uint16 range at that scale, 13.1 m)."""
    depth, scale = frame.depth_array(), frame.intrinsics.depth_scale
    if scale == TUM_DEPTH_SCALE:
        return depth
    units = np.rint(depth.astype(np.float64) * (TUM_DEPTH_SCALE / scale))
    return np.where(units <= 65535, units, 0).astype(np.uint16)


class RecordingWriter:
    """Writes the TUM RGB-D layout (+ intrinsics.json, detections.jsonl) into a temp dir.

    ``close()`` renames it into place, so an interrupted recording is never half-written. Every
    write is checked: a failed one raises :class:`RecordingError` and leaves what was written
    before it consistent (a pair is listed only once both images are on disk).

    Raises:
        FileExistsError: ``out_dir`` exists.
        RecordingError: the temporary folder or its files cannot be created.
    """

    def __init__(self, out_dir: Path) -> None:
        self.out_dir = out_dir
        self.tmp = out_dir.with_name(f".{out_dir.name}.partial-{os.getpid()}")
        if out_dir.exists():
            raise FileExistsError(f"{out_dir} already exists")
        self._files: list[_LineFile] = []
        self.frames = 0
        self.detection_sets = 0
        self._intrinsics_written = False
        try:
            (self.tmp / "rgb").mkdir(parents=True)
            (self.tmp / "depth").mkdir()
            self._rgb = self._open("rgb.txt")
            self._depth = self._open("depth.txt")
            self._dets = self._open("detections.jsonl")
            self._rgb.write(TUM_HEADER.format(what="color images", name=out_dir.name))
            self._depth.write(
                TUM_HEADER.format(what="depth images", name=out_dir.name)
                + TUM_DEPTH_HEADER.format(scale=TUM_DEPTH_SCALE)
            )
        except OSError as exc:
            self.abort()
            raise RecordingError(f"cannot create the recording {out_dir}: {_reason(exc)}") from exc
        except RecordingError:
            self.abort()
            raise

    def _open(self, name: str) -> _LineFile:
        f = _LineFile(self.tmp / name, self.out_dir / name)
        self._files.append(f)
        return f

    def _close_files(self) -> None:
        for f in self._files:
            with contextlib.suppress(OSError):
                f.close()
        self._files = []

    def abort(self) -> None:
        """Close and remove the temporary folder (nothing was recorded that should be kept)."""
        self._close_files()
        shutil.rmtree(self.tmp, ignore_errors=True)

    def _write(self, name: str, data: bytes) -> None:
        _write_file(self.tmp / name, data, self.out_dir / name)

    def add_frame(self, frame: RgbdFrame) -> bool:
        """Write one color/depth pair.

        Returns:
            False when a pair with the same stamp (microseconds, the file name) was already
            recorded: this one is skipped, the first kept.

        Raises:
            RecordingError: a file could not be written (the pair is then not listed).
        """
        stamp = f"{frame.stamp_ns / 1e9:.6f}"
        rgb, depth = f"rgb/{stamp}.png", f"depth/{stamp}.png"
        color = self.tmp / rgb
        if color.exists():
            return False
        if not self._intrinsics_written:
            # The recorded scale, not the frame's: the depth PNGs are at the TUM convention.
            intr = frame.intrinsics.model_copy(update={"depth_scale": TUM_DEPTH_SCALE})
            self._write("intrinsics.json", json.dumps(intr.model_dump(), indent=2).encode())
            if frame.mount is not None:
                self._write("mount.json", json.dumps(frame.mount.model_dump()).encode())
            self._intrinsics_written = True
        _write_png(color, frame.color_array(), self.out_dir / rgb)
        try:
            _write_png(self.tmp / depth, tum_depth(frame), self.out_dir / depth)
        except RecordingError:
            with contextlib.suppress(OSError):
                color.unlink()  # a colour image without its depth is no pair
            raise
        self._rgb.write(f"{stamp} {rgb}\n")
        self._depth.write(f"{stamp} {depth}\n")
        self.frames += 1
        return True

    def add_detections(self, ds: DetectionSet) -> None:
        """Append one DetectionSet as a JSON line.

        Raises:
            RecordingError: the line could not be written.
        """
        self._dets.write(ds.model_dump_json() + "\n")
        self.detection_sets += 1

    def close(self) -> Path:
        """Finish and move the recording into place (also after a failed write: what was
        written is kept).

        Raises:
            RuntimeError: no frame was recorded (the temporary folder is removed).
            RecordingError: the recording could not be moved into place (it stays in ``tmp``).
        """
        self._close_files()
        if self.frames == 0:
            shutil.rmtree(self.tmp, ignore_errors=True)
            raise RuntimeError("no frame received: nothing recorded")
        try:
            self.tmp.rename(self.out_dir)
        except OSError as exc:
            raise RecordingError(
                f"cannot move the recording into {self.out_dir} ({_reason(exc)}); "
                f"its {self.frames} frames are in {self.tmp}"
            ) from exc
        return self.out_dir


#: Either recording writer (the same add_frame / add_detections / close / abort).
AnyWriter = Union["RecordingWriter", "McapRecordingWriter"]


def _parser() -> argparse.ArgumentParser:
    """The command line of ``perception record``."""
    ap = tool_parser("perception record", __doc__)
    ap.add_argument("out", type=Path, help="recording directory to create")
    ap.add_argument(
        "--format",
        choices=("tum", "mcap"),
        default="tum",
        help="tum: TUM RGB-D folder (+ detections.jsonl); mcap: rosbag2 MCAP of ROS 2 messages "
        "(Image, CameraInfo, /tf_static, vision_msgs/Detection3DArray) (default: tum)",
    )
    ap.add_argument("--duration", type=float, help="stop after S seconds")
    ap.add_argument("--frames", type=int, help="stop after N frames")
    ap.add_argument(
        "--future-tolerance-s",
        type=float,
        default=DEFAULT_FUTURE_TOLERANCE_S,
        help="refuse messages stamped more than this far ahead of this host's clock "
        f"(default: {DEFAULT_FUTURE_TOLERANCE_S:g} s)",
    )
    return ap


def _write_item(
    kind: str,
    payload: bytes,
    writer: AnyWriter,
    args: argparse.Namespace,
    bad: BadInputLog,
    stop: threading.Event,
) -> None:
    """Decode one message and write it; sets ``stop`` once ``--frames`` frames are written.

    Raises:
        StampError: stamped too far ahead.
        WireError: malformed.
        RecordingError: the write failed.
    """
    if kind == "frame":
        if args.frames and writer.frames >= args.frames:
            return  # frames still queued when the limit was reached
        frame = decode(payload, RgbdFrame)
        check_stamp(frame.stamp_ns, future_tolerance_s=args.future_tolerance_s)
        if not writer.add_frame(frame):
            bad.report("duplicate_stamp", f"seq={frame.seq}", message=kind)
        if args.frames and writer.frames >= args.frames:
            stop.set()
    else:
        ds = decode(payload, DetectionSet)
        check_stamp(ds.stamp_ns, future_tolerance_s=args.future_tolerance_s)
        writer.add_detections(ds)


def _rejected(counts: Mapping[str, int]) -> str:
    """The summary's account of what was not recorded."""
    rejected = (
        f"{counts.get('malformed', 0)} malformed and "
        f"{counts.get('future_stamp', 0)} future-stamped rejected"
    )
    if counts.get("duplicate_stamp"):
        rejected += f", {counts['duplicate_stamp']} duplicate-stamp frames skipped"
    return rejected


def _finish(
    writer: AnyWriter,
    bad: BadInputLog,
    failed: list[RecordingError],
    t0: float,
    missed: int = 0,
) -> int:
    """Close the recording and print its summary; ``main``'s exit status.

    ``missed``: detection sets lost on the way (gaps the service's cache could not fill).
    """
    try:
        out: Path | None = writer.close()
    except RuntimeError as exc:
        if not failed:
            print(f"perception record: error: {exc}", file=sys.stderr)
            return 1
        out = None
    except RecordingError as exc:
        failed.append(exc)
        out = None
    rejected = _rejected(bad.counts)
    if missed:
        rejected += f", {missed} detection sets missed"
    if failed:
        kept = f"kept {writer.frames} frames in {out}" if out is not None else "nothing kept"
        print(f"perception record: error: {failed[0]}; {kept}", file=sys.stderr)
        return 2
    print(
        f"recorded {writer.frames} frames and {writer.detection_sets} detection sets "
        f"in {time.monotonic() - t0:.1f} s to {out} ({rejected})"
    )
    return 0


def _subscribe(
    session: Any, robot: str, put: Callable[[str, bytes], None], misses: MissCounter
) -> list[Any]:
    """The recording's subscriptions: frames plain; detection sets advanced, without history
    (no query for older sets on joining; the first heartbeat may still bring the few sets the
    service cached just before): a gap is recovered from the service's cache, or counted in
    ``misses`` (the summary says how many)."""
    return [
        session.declare_subscriber(keys.camera_rgbd(robot), lambda s: put("frame", payload_of(s))),
        subscribe_advanced(
            session, keys.detections(robot), lambda p, _k: put("dets", p), misses, history=None
        ),
    ]


def main(argv: list[str] | None = None) -> int:
    """Record until Ctrl-C, ``--duration`` or ``--frames``.

    Returns:
        0; 2 when the recording cannot be created or a write fails (what was written before is
        kept), or on bad arguments; 1 when no frame came.
    """
    args = _parser().parse_args(argv)
    setup_logging(args.log_level)
    try:
        writer: AnyWriter
        if args.format == "mcap":
            from .record_mcap import McapRecordingWriter

            writer = McapRecordingWriter(args.out)
        else:
            writer = RecordingWriter(args.out)
    except (FileExistsError, RecordingError) as exc:
        print(f"perception record: error: {exc}", file=sys.stderr)
        return 2
    items: queue.Queue[tuple[str, bytes]] = queue.Queue(maxsize=256)
    stop = threading.Event()
    bad = BadInputLog(log)
    failed: list[RecordingError] = []
    misses = MissCounter(log)  # detection sets lost on the way

    def put(kind: str, payload: bytes) -> None:
        try:
            items.put_nowait((kind, payload))
        except queue.Full:
            # The writer is behind (a slow disk): counted, one line per interval.
            bad.report(f"{kind}.overflow", "writer behind, message dropped")

    def write_loop() -> None:
        while not (stop.is_set() and items.empty()):
            try:
                kind, payload = items.get(timeout=0.1)
            except queue.Empty:
                continue
            if failed:
                continue  # drain: nothing more is written after a failed write
            try:
                _write_item(kind, payload, writer, args, bad, stop)
            except StampError as exc:
                # A stamp from the future would sort after every later frame of the recording.
                bad.report("future_stamp", exc, message=kind)
            except WireError as exc:
                bad.report("malformed", exc, message=kind)
            except RecordingError as exc:
                log.error("event=record_write_failed error=%r", str(exc))
                failed.append(exc)
                stop.set()

    try:
        session = open_session(args)
    except BaseException:
        writer.abort()  # the dispatcher reports the error; leave no empty partial folder
        raise
    watch_reach(session, args, "perception record")
    thread = threading.Thread(target=write_loop, name="record-writer")
    t0 = time.monotonic()
    thread.start()
    try:
        subs = _subscribe(session, args.robot, put, misses)
        wait_until_stopped(stop, args.duration)
        for s in subs:
            s.undeclare()
    finally:
        stop.set()
        thread.join()
        session.close()
    return _finish(writer, bad, failed, t0, misses.total)
