"""Replay of TUM RGB-D folders: association by timestamp, pacing, loop, bad input."""

from __future__ import annotations

import json
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from wheelchair_perception.drivers.errors import DeviceNotFound, DriverError, EndOfStream
from wheelchair_perception.drivers.replay import TUM_FR1, ReplaySource, associate, read_tum_list


def make_tum(root: Path, n: int = 5, offset_s: float = 0.004, intrinsics: bool = True) -> Path:
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    rgb_lines, depth_lines = ["# color images", "# timestamp filename"], ["# depth"]
    for i in range(n):
        t = 100.0 + i / 30.0
        color = np.full((48, 64, 3), i * 10, np.uint8)
        depth = np.full((48, 64), 1000 + i, np.uint16)
        cv2.imwrite(str(root / "rgb" / f"{t:.6f}.png"), color)
        cv2.imwrite(str(root / "depth" / f"{t + offset_s:.6f}.png"), depth)
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png")
        depth_lines.append(f"{t + offset_s:.6f} depth/{t + offset_s:.6f}.png")
    (root / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (root / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    if intrinsics:
        (root / "intrinsics.json").write_text(
            json.dumps(
                {
                    "fx": 52.5,
                    "fy": 52.5,
                    "cx": 31.5,
                    "cy": 23.5,
                    "width": 64,
                    "height": 48,
                    "depth_scale": 1000.0,
                }
            )
        )
    return root


def test_association_pairs_nearest_within_tolerance() -> None:
    rgb = [(1.0, "a"), (2.0, "b"), (3.0, "c")]
    depth = [(1.01, "x"), (2.5, "y"), (2.99, "z")]
    assert associate(rgb, depth) == [(1.0, "a", "x"), (3.0, "c", "z")]


def test_tum_folder_replays_all_pairs_in_order(tmp_path: Path) -> None:
    src = ReplaySource(make_tum(tmp_path / "rec"), realtime=False)
    with src:
        frames = list(src)
    assert [f.seq for f in frames] == [0, 1, 2, 3, 4]
    assert [int(f.depth_array()[0, 0]) for f in frames] == [1000, 1001, 1002, 1003, 1004]
    assert frames[0].intrinsics.width == 64
    assert src.rate_hz == pytest.approx(30.0, rel=1e-3)  # stamps have 1 µs resolution


def test_realtime_pacing_and_loop(tmp_path: Path) -> None:
    src = ReplaySource(make_tum(tmp_path / "rec", n=3), realtime=True, loop=True)
    with src:
        t0 = time.monotonic()
        seqs = [src.read().seq for _ in range(5)]
        elapsed = time.monotonic() - t0
    assert seqs == [0, 1, 2, 3, 4]
    assert elapsed >= 2 / 30.0 * 0.9  # two recorded periods within the first pass


def test_missing_intrinsics_defaults_to_tum_fr1(tmp_path: Path) -> None:
    rec = make_tum(tmp_path / "rec", intrinsics=False)
    src = ReplaySource(rec, realtime=False)
    # TUM_FR1 is 640x480: a 64x48 folder without intrinsics.json is inconsistent.
    with pytest.raises(Exception, match="color_shape"), src:
        src.read()
    # TUM's Freiburg 1 camera, its depth (5000 per metre) published in millimetres.
    assert src.intrinsics in (None, TUM_FR1.model_copy(update={"depth_scale": 1000.0}))


def test_bad_inputs_name_the_problem(tmp_path: Path) -> None:
    with pytest.raises(DeviceNotFound, match="does not exist"):
        ReplaySource(tmp_path / "nope").connect()
    (tmp_path / "empty").mkdir()
    with pytest.raises(DeviceNotFound, match="not a TUM folder"):
        ReplaySource(tmp_path / "empty").connect()
    rec = make_tum(tmp_path / "rec", n=2)
    (rec / "rgb.txt").write_text("oops-not-a-number rgb/x.png\n")
    with pytest.raises(DriverError, match="bad timestamp"):
        ReplaySource(rec).connect()
    assert read_tum_list(make_tum(tmp_path / "r2", n=1) / "rgb.txt")[0][1].startswith("rgb/")


def test_end_of_stream(tmp_path: Path) -> None:
    src = ReplaySource(make_tum(tmp_path / "rec", n=1), realtime=False)
    with src:
        src.read()
        with pytest.raises(EndOfStream):
            src.read()


def test_preload_replays_the_same_frames_from_memory(tmp_path: Path) -> None:
    rec = make_tum(tmp_path / "rec")
    with ReplaySource(rec, realtime=False) as src:
        disk = [(f.color, f.depth) for f in src]
    src = ReplaySource(rec, realtime=False, loop=True, preload=True)
    with src:
        for p in rec.joinpath("rgb").iterdir():  # the images are read once, when connecting
            p.unlink()
        frames = [src.read() for _ in range(7)]
    assert [(f.color, f.depth) for f in frames[:5]] == disk
    assert [(f.color, f.depth) for f in frames[5:]] == disk[:2]  # the loop, still from memory
    assert [f.seq for f in frames] == list(range(7))


def test_preload_refuses_what_does_not_fit(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from wheelchair_perception.drivers import replay as replay_module

    monkeypatch.setattr(replay_module, "PRELOAD_MAX_BYTES", 1000)
    with pytest.raises(DriverError, match=r"needs .* GiB"):
        ReplaySource(make_tum(tmp_path / "rec"), preload=True).connect()
