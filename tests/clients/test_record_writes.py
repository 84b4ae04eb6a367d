"""`perception record` checks every write, keeps what was written, refuses future stamps.

Before: with a full disk it printed "recorded 25 frames" and exited 0 with 0 colour images
written; an unwritable path gave a traceback; a frame stamped an hour ahead was recorded.
"""

from __future__ import annotations

import logging
import os
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import wheelchair_perception.clients.tools.record as record
from wheelchair_perception.clients.tools.record import RecordingError, RecordingWriter, _LineFile
from wheelchair_perception.drivers.replay import ReplaySource
from wheelchair_perception.schemas.detections import DetectionSet
from wheelchair_perception.schemas.frames import CameraIntrinsics, RgbdFrame
from wheelchair_perception.schemas.wire import encode

from tests.helpers import one_line_error

BASE_NS = time.time_ns() - 10_000_000_000  # stamps in the recent past
K = CameraIntrinsics(fx=52.5, fy=52.5, cx=31.5, cy=23.5, width=64, height=48, depth_scale=1000.0)


def _frame(i: int, *, ahead_s: float = 0.0) -> RgbdFrame:
    rng = np.random.default_rng(i)  # noise: PNGs that do not compress, so a small disk fills
    color = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)
    depth = np.full((48, 64), 1000 + i, np.uint16)
    stamp = BASE_NS + i * 33_000_000 + int(ahead_s * 1e9)
    return RgbdFrame.from_arrays(color, depth, K, seq=i, stamp_ns=stamp)


def _replayed(out: Path) -> list[int]:
    with ReplaySource(out, realtime=False) as src:
        frames = list(src)
        assert src.skipped == 0, "every listed pair is complete"
    # Depth is recorded at 5000 units per metre (TUM), the frame index in its millimetres.
    return [round(float(f.depth_m()[0, 0]) * 1000) - 1000 for f in frames]


@pytest.fixture
def tmpfs(tmp_path: Path) -> Iterator[Callable[[str], Path]]:
    """Mount a small tmpfs (root only; the tests that need one skip elsewhere)."""
    mounts: list[Path] = []

    def mount(options: str) -> Path:
        where = tmp_path / f"mnt{len(mounts)}"
        where.mkdir()
        if os.geteuid() != 0:
            pytest.skip("mounting a tmpfs needs root")
        r = subprocess.run(
            ["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(where)],
            capture_output=True,
            text=True,
        )
        if r.returncode != 0:
            pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()}")
        mounts.append(where)
        return where

    yield mount
    for where in mounts:
        subprocess.run(["umount", "-l", str(where)], check=False)


def _failing_encode_after(n: int, monkeypatch: pytest.MonkeyPatch) -> None:
    """cv2.imencode fails (returns False, as imwrite did on a full disk) after ``n`` calls."""
    real = cv2.imencode
    calls = {"n": 0}

    def imencode(ext: str, img: np.ndarray, *args: Any) -> tuple[bool, Any]:
        calls["n"] += 1
        if calls["n"] > n:
            return False, None
        return real(ext, img, *args)

    monkeypatch.setattr(record.cv2, "imencode", imencode)


# ---------------------------------------------------------------------------- the writer
def test_a_failed_image_write_raises_and_keeps_the_complete_pairs(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    writer = RecordingWriter(tmp_path / "rec")
    _failing_encode_after(2 * 3 + 1, monkeypatch)  # 3 pairs, then the 4th colour but no depth
    for i in range(3):
        writer.add_frame(_frame(i))
    with pytest.raises(RecordingError, match="cannot encode"):
        writer.add_frame(_frame(3))
    assert writer.frames == 3
    out = writer.close()
    assert _replayed(out) == [0, 1, 2]
    assert len(list((out / "rgb").iterdir())) == 3, "the half-written pair's colour is removed"


def test_a_full_disk_raises_with_the_reason(tmpfs: Callable[[str], Path]) -> None:
    disk = tmpfs("size=256k")
    writer = RecordingWriter(disk / "rec")
    with pytest.raises(RecordingError, match="No space left on device"):
        for i in range(1000):
            writer.add_frame(_frame(i))
    assert 0 < writer.frames < 1000
    out = writer.close()
    assert _replayed(out) == list(range(writer.frames))


def test_a_failed_text_write_raises_and_leaves_whole_lines(tmp_path: Path) -> None:
    writer = RecordingWriter(tmp_path / "rec")
    writer._dets = _LineFile(Path("/dev/full"))  # every write: ENOSPC
    with pytest.raises(RecordingError, match="No space left on device"):
        writer.add_detections(DetectionSet(seq=0, stamp_ns=time.time_ns()))
    assert writer.detection_sets == 0

    class HalfWrites:
        """A file whose write stores half the bytes, then fails (a disk filling mid-line)."""

        def __init__(self, path: Path) -> None:
            self.f = open(path, "ab", buffering=0)  # noqa: SIM115
            self.full = False

        def write(self, data: memoryview) -> int:
            if self.full:
                raise OSError(28, "No space left on device")
            self.full = True
            return int(self.f.write(data[: len(data) // 2]))

        def truncate(self, size: int) -> int:
            return int(self.f.truncate(size))

        def close(self) -> None:
            self.f.close()

    lines = _LineFile(tmp_path / "lines.txt")
    lines.write("first line\n")
    lines._f = HalfWrites(tmp_path / "lines.txt")  # type: ignore[assignment]
    with pytest.raises(RecordingError, match=r"lines\.txt"):
        lines.write("second line, cut in the middle\n")
    lines.close()
    assert (tmp_path / "lines.txt").read_text() == "first line\n"


def test_an_unwritable_place_is_a_recording_error(
    tmp_path: Path, tmpfs: Callable[[str], Path]
) -> None:
    (tmp_path / "afile").write_text("x")
    with pytest.raises(RecordingError, match="Not a directory"):
        RecordingWriter(tmp_path / "afile" / "rec")
    read_only = tmpfs("ro,size=64k")
    with pytest.raises(RecordingError, match="Read-only file system"):
        RecordingWriter(read_only / "rec")


# ---------------------------------------------------------------------------- main()
class _Sample:
    def __init__(self, data: bytes) -> None:
        self.payload = self
        self._data = data

    def to_bytes(self) -> bytes:
        return self._data


class _FakeSession:
    """Stands in for Zenoh: once both subscribers exist, delivers ``samples`` to them."""

    def __init__(self, samples: list[tuple[str, bytes]]) -> None:
        self.samples = samples
        self.callbacks: dict[str, Callable[[Any], None]] = {}

    def declare_subscriber(self, key: str, cb: Callable[[Any], None]) -> Any:
        kind = "frame" if key.endswith("camera/rgbd") else "dets"
        self.callbacks[kind] = cb
        if len(self.callbacks) == 2:
            threading.Thread(target=self._feed, daemon=True).start()
        return self

    def _feed(self) -> None:
        for kind, data in self.samples:
            self.callbacks[kind](_Sample(data))
            time.sleep(0.002)

    def undeclare(self) -> None:
        pass

    def close(self) -> None:
        pass


def _record(
    out: Path, samples: list[tuple[str, bytes]], frames: int, monkeypatch: pytest.MonkeyPatch
) -> int:
    session = _FakeSession(samples)
    monkeypatch.setattr(record, "open_session", lambda args: session)
    # The detections' advanced subscriber, on the fake session: a plain one, payloads handed on.
    monkeypatch.setattr(
        record,
        "subscribe_advanced",
        lambda s, key, on_payload, _misses, **_kw: s.declare_subscriber(
            key, lambda sample: on_payload(sample.payload.to_bytes(), key)
        ),
    )
    return record.main([str(out), "--frames", str(frames), "--duration", "60"])


def test_record_refuses_future_stamps_and_counts_them(
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    caplog: pytest.LogCaptureFixture,
) -> None:
    caplog.set_level(logging.WARNING, logger="wheelchair_perception.clients.tools.record")
    now = time.time_ns()
    samples = [
        ("frame", encode(_frame(0))),
        ("frame", encode(_frame(1, ahead_s=3600.0))),  # an hour ahead: refused
        ("dets", encode(DetectionSet(seq=0, stamp_ns=now))),
        ("dets", encode(DetectionSet(seq=1, stamp_ns=now + 10 * 365 * 86400 * 10**9))),
        ("dets", b"\x81\xa6schema\xa4junk"),  # malformed
        ("frame", encode(_frame(2))),
        ("frame", encode(_frame(2))),  # the same stamp again: the first is kept
        ("frame", encode(_frame(3))),
    ]
    assert _record(tmp_path / "rec", samples, 3, monkeypatch) == 0
    out = capsys.readouterr()
    assert "recorded 3 frames and 1 detection sets" in out.out
    assert "1 malformed and 2 future-stamped rejected, 1 duplicate-stamp frames skipped" in out.out
    future = [r for r in caplog.records if "kind=future_stamp" in r.getMessage()]
    assert len(future) == 1, "rate-limited: one line for the two"
    assert "ahead of this host's clock" in future[0].getMessage()
    assert _replayed(tmp_path / "rec") == [0, 2, 3]
    assert len((tmp_path / "rec" / "detections.jsonl").read_text().splitlines()) == 1


def test_record_exits_2_on_a_failed_write_and_keeps_what_was_written(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    _failing_encode_after(2 * 2, monkeypatch)  # 2 pairs, then every image fails
    samples = [("frame", encode(_frame(i))) for i in range(25)]
    assert _record(tmp_path / "rec", samples, 25, monkeypatch) == 2
    out = capsys.readouterr()
    assert "recorded" not in out.out
    errors = [ln for ln in out.err.splitlines() if ln.startswith("perception record: error:")]
    assert len(errors) == 1, out.err
    assert "cannot encode" in errors[0] and f"kept 2 frames in {tmp_path / 'rec'}" in errors[0]
    assert _replayed(tmp_path / "rec") == [0, 1]
    assert not list(tmp_path.glob(".rec.partial-*"))


def test_record_to_an_unwritable_path_is_one_line_exit_2(tmp_path: Path) -> None:
    (tmp_path / "afile").write_text("x")
    line = one_line_error("record", str(tmp_path / "afile" / "rec"))
    assert line.startswith("perception record: error: cannot create the recording")
    assert "Not a directory" in line
