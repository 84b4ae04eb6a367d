"""Replay skips an unreadable pair (counted, logged rate-limited) and stops when none is readable.

Before: the publisher retried the same unreadable pair forever (5 errors a second, no frame).
"""

from __future__ import annotations

import logging
import subprocess
import sys
from pathlib import Path

import pytest
from wheelchair_perception.drivers.errors import EndOfStream
from wheelchair_perception.drivers.replay import ReplaySource, UnreadableRecording

from tests.drivers.test_replay import make_tum
from tests.helpers import REPO, free_port
from tests.service.vision2d.crafted import huge_png


def _pairs(rec: Path) -> list[tuple[Path, Path]]:
    rgb = sorted((rec / "rgb").iterdir())
    depth = sorted((rec / "depth").iterdir())
    return list(zip(rgb, depth, strict=True))


def _break(path: Path) -> None:
    path.write_bytes(b"\x89PNG\r\n\x1a\n not an image any more")


def test_unreadable_pairs_are_skipped_counted_and_logged_once(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    rec = make_tum(tmp_path / "rec", n=6)
    pairs = _pairs(rec)
    _break(pairs[1][0])
    pairs[2][1].unlink()  # a missing depth image
    huge_png(pairs[4][0], 20000, 20000)  # 400 MP claimed: refused from the header
    caplog.set_level(logging.WARNING, logger="wheelchair_perception.drivers.replay")
    with ReplaySource(rec, realtime=False) as src:
        frames = list(src)  # ends: the reads never stall on a bad pair
    assert [int(f.depth_array()[0, 0]) for f in frames] == [1000, 1003, 1005]
    assert [f.seq for f in frames] == [0, 1, 2]
    assert src.skipped == 3 and src.failure is None
    skips = [r for r in caplog.records if "replay_pair_skipped" in r.getMessage()]
    assert len(skips) == 1, "one line per interval, the rest counted"
    assert "not a PNG or JPEG" in skips[0].getMessage() or "unreadable" in skips[0].getMessage()


def test_a_huge_image_is_named_in_the_reason(tmp_path: Path) -> None:
    rec = make_tum(tmp_path / "rec", n=1)
    huge_png(_pairs(rec)[0][0], 20000, 20000)
    src = ReplaySource(rec, realtime=False)
    with src, pytest.raises(UnreadableRecording, match=r"20000x20000 pixels"):
        src.read()


def test_a_recording_with_nothing_readable_stops(tmp_path: Path) -> None:
    rec = make_tum(tmp_path / "rec", n=4)
    for color, _ in _pairs(rec):
        _break(color)
    for loop in (False, True):  # looping does not retry forever either
        src = ReplaySource(rec, realtime=False, loop=loop)
        with src, pytest.raises(UnreadableRecording, match="none of its 4 image pairs"):
            src.read()
        assert src.skipped == 4
        assert src.failure is not None and "none of its 4 image pairs is readable" in src.failure
        assert isinstance(UnreadableRecording(""), EndOfStream)  # the publisher stops on it


def test_consecutive_failures_stop_a_long_recording(tmp_path: Path) -> None:
    rec = make_tum(tmp_path / "rec", n=8)
    pairs = _pairs(rec)
    for color, _ in pairs[2:5]:
        _break(color)
    src = ReplaySource(rec, realtime=False, max_consecutive_unreadable=3)
    with src:
        assert [src.read().seq for _ in range(2)] == [0, 1]
        with pytest.raises(UnreadableRecording, match="3 image pairs in a row"):
            src.read()
    # Two bad pairs in a row are under the limit: skipped, and the replay goes on.
    pairs[4][0].write_bytes(pairs[0][0].read_bytes())
    with ReplaySource(rec, realtime=False, max_consecutive_unreadable=3) as src:
        assert len(list(src)) == 6 and src.skipped == 2


def test_preload_skips_unreadable_pairs(tmp_path: Path) -> None:
    rec = make_tum(tmp_path / "rec", n=5)
    _break(_pairs(rec)[0][0])  # the first pair too, which used to size the preload
    with ReplaySource(rec, realtime=False, preload=True) as src:
        frames = list(src)
    assert [int(f.depth_array()[0, 0]) for f in frames] == [1001, 1002, 1003, 1004]
    assert src.skipped == 1


def test_capture_replay_exits_2_when_nothing_is_readable(tmp_path: Path) -> None:
    rec = make_tum(tmp_path / "rec", n=3)
    for color, _ in _pairs(rec):
        _break(color)
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "wheelchair_perception.cli",
            "capture",
            "replay",
            str(rec),
            "--loop",
            "--log-level",
            "ERROR",
            "--listen",
            f"tcp/127.0.0.1:{free_port()}",
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,  # before: it never ended
    )
    assert r.returncode == 2, r.stderr
    errors = [ln for ln in r.stderr.splitlines() if "perception capture replay: error:" in ln]
    assert len(errors) == 1, r.stderr
    assert "none of its 3 image pairs is readable" in errors[0]
    assert "Traceback" not in r.stderr
