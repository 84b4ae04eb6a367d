"""Synthetic source, paths, TUM recordings, montage, training views and the capture CLI."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from wheelchair_perception.drivers.cli import main
from wheelchair_perception.drivers.errors import DriverError, EndOfStream
from wheelchair_perception.drivers.synthetic.paths import PATH_NAMES, camera_path
from wheelchair_perception.drivers.synthetic.record import (
    RECORDING_START_NS,
    make_montage,
    write_recording,
)
from wheelchair_perception.drivers.synthetic.render import Renderer
from wheelchair_perception.drivers.synthetic.scene import build_scene
from wheelchair_perception.drivers.synthetic.source import SyntheticSource
from wheelchair_perception.drivers.synthetic.truth import GroundTruthObject
from wheelchair_perception.drivers.synthetic.views import DEFAULT_LIGHTS, write_training_views

# --------------------------------------------------------------------------------------------
# Paths and source


@pytest.mark.parametrize("name", PATH_NAMES)
def test_paths_have_n_smooth_poses(name: str) -> None:
    poses = camera_path(name, 60)
    assert len(poses) == 60
    xy = np.array([p[:2] for p in poses])
    steps = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    assert steps.max() < 0.2  # no jumps at 30 Hz
    yaw = np.unwrap([p[2] for p in poses])
    assert np.abs(np.diff(yaw)).max() < math.radians(6)
    assert camera_path(name, 60, seed=0) == poses
    if name != "static":
        assert camera_path(name, 60, seed=3) != poses


def test_room_tour_shows_door_and_desk() -> None:
    scene = build_scene("room")
    r = Renderer(scene, noise=None)
    poses = camera_path("room_tour", 20)
    full = {"door": 0, "desk": 0}
    for p in poses:
        for o in r.render(p).objects:
            if o.label in full and not o.truncated and o.visible_fraction > 0.9:
                full[o.label] += 1
    assert full["door"] >= 5 and full["desk"] >= 14, full


def test_drive_to_door_ends_facing_the_door() -> None:
    scene = build_scene("door", opening_width_m=1.1)
    poses = camera_path("drive_to_door", 30, scene=scene)
    gt = Renderer(scene, noise=None).render(poses[-1]).object("door")
    assert gt is not None
    assert abs(gt.yaw_deg) < 1.0 and abs(gt.center_base[1]) < 0.01
    assert gt.affordance["opening_width_m"] == pytest.approx(1.1)


def test_source_reads_frames_and_ground_truth() -> None:
    src = SyntheticSource("desk", "static", n_frames=3, seed=1, start_ns=10**18)
    with pytest.raises(DriverError):
        src.read()
    with src:
        frames = list(src)
        assert [f.seq for f in frames] == [0, 1, 2]
        assert frames[1].stamp_ns - frames[0].stamp_ns == round(1e9 / 30)
        assert frames[0].mount is not None
        with pytest.raises(EndOfStream):
            src.read()
        gt = src.ground_truth(1)
        assert [o.label for o in gt] == ["desk"]
        assert gt[0].affordance["knee_height_m"] == pytest.approx(0.71)
    looping = SyntheticSource("flat_wall", "static", n_frames=2, loop=True)
    with looping:
        got = [looping.read().seq for _ in range(5)]
        assert got == [0, 1, 2, 3, 4]
        assert looping.read_latest(max_age_ms=10_000).seq == 5  # wall-clock stamps


def test_ground_truth_round_trips_as_dict() -> None:
    gt = SyntheticSource("bed", "static", n_frames=1)
    with gt:
        obj = gt.ground_truth(0)[0]
    back = GroundTruthObject.from_dict(json.loads(json.dumps(obj.to_dict())))
    assert back.label == "bed" and back.affordance["free_side"] in ("left", "right")
    assert np.array_equal(back.corners_cam, obj.corners_cam)


# --------------------------------------------------------------------------------------------
# Recording


def test_tum_recording_round_trip(tmp_path: Path) -> None:
    out = write_recording(tmp_path / "rec", scene="room", path="room_tour", seed=2, frames=3)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rec"]  # no temporary left behind
    k = json.loads((out / "intrinsics.json").read_text())
    assert list(k) == ["fx", "fy", "cx", "cy", "width", "height", "depth_scale"]
    assert k["depth_scale"] == 1000.0
    rgb = [
        ln.split() for ln in (out / "rgb.txt").read_text().splitlines() if not ln.startswith("#")
    ]
    depth = [
        ln.split() for ln in (out / "depth.txt").read_text().splitlines() if not ln.startswith("#")
    ]
    assert (out / "rgb.txt").read_text().startswith("# color images\n")
    assert len(rgb) == len(depth) == 3
    stamps = [float(t) for t, _ in rgb]
    assert stamps[0] == RECORDING_START_NS / 1e9
    assert np.allclose(np.diff(stamps), 1 / 30, atol=2e-6)
    gt = json.loads((out / "groundtruth.json").read_text())
    src = SyntheticSource("room", "room_tour", n_frames=3, seed=2, start_ns=RECORDING_START_NS)
    with src:
        for seq, ((_, c_rel), (_, d_rel)) in enumerate(zip(rgb, depth, strict=True)):
            color = cv2.imread(str(out / c_rel), cv2.IMREAD_COLOR)
            dimg = cv2.imread(str(out / d_rel), cv2.IMREAD_UNCHANGED)
            res = src.render(seq)
            assert dimg.dtype == np.uint16 and np.array_equal(dimg, res.depth)
            assert np.array_equal(color, res.color)
            frame_gt = gt["frames"][seq]
            assert frame_gt["rgb"] == c_rel
            assert [o["label"] for o in frame_gt["objects"]] == [o.label for o in res.objects]
            o0 = GroundTruthObject.from_dict(frame_gt["objects"][0])
            assert np.allclose(o0.corners_px, res.objects[0].corners_px)
    mount = json.loads((out / "mount.json").read_text())
    assert mount == {"height_m": 1.0, "tilt_deg": 10.0, "x_m": 0.0, "y_m": 0.0}
    poses = (out / "groundtruth.txt").read_text().splitlines()
    assert len([p for p in poses if not p.startswith("#")]) == 3
    png = make_montage(out, tmp_path / "m.png", n=2)
    assert cv2.imread(str(png)).shape[0] > 300


def test_recording_is_replayable(tmp_path: Path) -> None:
    replay = pytest.importorskip("wheelchair_perception.drivers.replay")
    out = write_recording(tmp_path / "rec", scene="desk", path="static", frames=2, noise=False)
    src = replay.ReplaySource(out, realtime=False)
    with src:
        frames = list(src)
    assert len(frames) == 2 and src.intrinsics is not None and src.intrinsics.fx == 525.0
    assert frames[0].mount is not None and frames[0].mount.tilt_deg == 10.0


def test_recording_failure_leaves_nothing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import wheelchair_perception.drivers.synthetic.record as record

    calls = {"n": 0}
    real = record.cv2.imwrite

    def flaky(path: str, img: np.ndarray) -> bool:
        calls["n"] += 1
        if calls["n"] > 3:
            raise OSError("disk full")
        return bool(real(path, img))

    monkeypatch.setattr(record.cv2, "imwrite", flaky)
    with pytest.raises(OSError):
        write_recording(tmp_path / "rec", scene="flat_wall", path="static", frames=4)
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(FileExistsError):
        (tmp_path / "exists").mkdir()
        write_recording(tmp_path / "exists", scene="flat_wall", path="static", frames=1)


# --------------------------------------------------------------------------------------------
# Training views


def test_training_views_caltech_layout_and_texture(tmp_path: Path) -> None:
    # Bounded version of the default set: extremes of yaw, every pitch, the dim light.
    recs = write_training_views(
        tmp_path / "views", yaw_step_deg=25.0, yaw_range_deg=75.0, lights=DEFAULT_LIGHTS[1:]
    )
    _check_views(tmp_path / "views", recs, n_expected=5 * 7 * 3)


@pytest.mark.slow
def test_training_views_default_set(tmp_path: Path) -> None:
    recs = write_training_views(tmp_path / "views")
    _check_views(tmp_path / "views", recs, n_expected=5 * 11 * 3 * len(DEFAULT_LIGHTS))


def _check_views(root: Path, recs: list[dict], n_expected: int) -> None:
    assert len(recs) == n_expected
    index = json.loads((root / "views.json").read_text())
    assert index["views"] == recs
    sift = cv2.SIFT_create()
    for r in recs:
        path = root / r["file"]
        label = r["label"]
        assert path.parent.name == label and path.name.startswith(f"{label}_yaw")
        assert f"_pitch{round(r['pitch_deg']):02d}_l{r['light']}.png" in path.name
        img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        h, w = img.shape
        assert (w, h) == (r["width"], r["height"]) and max(w, h) == 360
        # The crop is the GT rectangle: its corners are the image corners.
        want = [[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]]
        assert np.allclose(r["corners_px"], want, atol=1e-6), r["file"]
        assert r["gt_yaw_deg"] == pytest.approx(r["yaw_deg"], abs=1e-6)
        n_kp = len(sift.detect(img, None))
        assert n_kp >= 50, f"{r['file']}: only {n_kp} SIFT keypoints"


# --------------------------------------------------------------------------------------------
# CLI


def test_cli_record_and_montage(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rec, png = tmp_path / "rec", tmp_path / "docs" / "m.png"
    argv = ["capture", "synthetic", "--scene", "desk", "--path", "drive_to_desk", "--seed", "1"]
    argv += ["--frames", "3", "--record", str(rec), "--montage", str(png), "--log-level", "WARNING"]
    assert main(argv) == 0
    assert len(list((rec / "rgb").iterdir())) == 3 and png.exists()
    err = capsys.readouterr().err  # the rendering shows its progress (issue 17.6)
    assert "rendering" in err and "3/3" in err
    assert main(argv) == 2  # refuses to overwrite
    assert main([*argv, "--overwrite", "--no-noise"]) == 0


def test_cli_training_views(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["synthetic", "--training-views", str(tmp_path / "v"), "--labels", "box"]
    assert main([*argv, "--yaw-step", "75"]) == 0
    assert (tmp_path / "v" / "box" / "box_yaw+00_pitch00_l0.png").exists()
    assert "rendering training views" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["capture", "synthetic", "--scene", "nowhere"])


def test_source_realtime_pacing() -> None:
    import time

    src = SyntheticSource("flat_wall", "static", n_frames=4, rate_hz=50.0, realtime=True)
    with src:
        t0 = time.monotonic()
        frames = list(src)
        elapsed = time.monotonic() - t0
    assert len(frames) == 4 and elapsed >= 3 / 50.0 - 0.005
    assert src.rate_hz == 50.0
