"""OpenNI2 driver up to the device boundary, with OpenNI2's own Dummy device."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from wheelchair_perception.drivers.errors import DeviceNotFound, DriverError
from wheelchair_perception.drivers.openni2 import (
    LivePairer,
    OpenNI2Source,
    StreamClock,
    find_openni2_lib,
    intrinsics_from_fov,
    live_pairing_window_us,
)


def _openni_available() -> str | None:
    try:
        import openni  # noqa: F401
    except ImportError:
        return "PyPI 'openni' bindings are not installed"
    try:
        lib = Path(find_openni2_lib())
    except DeviceNotFound as exc:
        return str(exc)
    if not (lib / "OpenNI2" / "Drivers" / "libDummyDevice.so").exists():
        return "Debian's OpenNI2 Dummy device driver is missing"
    return None


skip_reason = _openni_available()
needs_openni = pytest.mark.skipif(skip_reason is not None, reason=skip_reason or "")


def test_intrinsics_from_fov() -> None:
    k = intrinsics_from_fov(
        640, 480, hfov_rad=2 * math.atan(320 / 525), vfov_rad=2 * math.atan(240 / 525)
    )
    assert k.fx == pytest.approx(525.0, rel=0.01)
    assert k.fy == pytest.approx(525.0, rel=0.02)


def _interleaved(
    start_gap_us: float, n: int, seed: int = 0
) -> list[tuple[str, float, float, float]]:
    """Dummy-device frames (stream, stamp, host time taken, arrival): each stream stamps from
    its own start; arrival delays 0-10 ms."""
    rng = np.random.default_rng(seed)
    period = 33_000.0
    events = []
    for i in range(n):
        for name, start in (("depth", 0.0), ("color", start_gap_us)):
            due = start + i * period
            events.append((name, i * period, due, due + float(rng.uniform(0, 10_000))))
    return sorted(events, key=lambda e: e[3])


@pytest.mark.parametrize("gap_us", [0.0, 40_000.0, 300_000.0, 2_500_000.0])
def test_streams_started_apart_still_pair(gap_us: float) -> None:
    # Measured on Debian's Dummy device: depth started 0.3 s before color stamps depth frame
    # i at i*33 ms and color frame i at i*33 ms too, 0.3 s later. Raw stamps never pair then
    # (the 3-frame test timed out under load); stamps on the host clock do.
    pairer = LivePairer(live_pairing_window_us(30))
    pairs = []
    for name, device_us, taken_us, arrival_us in _interleaved(gap_us, 300):
        pair = pairer.offer(name, device_us, arrival_us, (name, taken_us))
        if pair is not None:
            pairs.append(pair)
    both_running = 300 - int(gap_us // 33_000)  # depth frames taken after color started
    assert len(pairs) >= 0.95 * both_running
    # Each frame with its nearest partner in time, never the one a period before.
    assert all(c[0] == "color" and d[0] == "depth" for c, d in pairs)
    assert max(abs(c[1] - d[1]) for c, d in pairs) <= 16_667


def test_stream_clock_follows_a_slow_device_clock() -> None:
    clock = StreamClock(drift_ppm=200.0)
    # A device clock 100 ppm slow over an hour: its stamps fall 0.36 s behind the host's.
    errors = []
    for k in range(3600 * 30):
        host = k * 33_333.0
        device = host * (1 - 100e-6)
        errors.append(abs(clock.host_us(device, host + (k % 7) * 1000.0) - host))
    assert max(errors[-1000:]) < 10_000


@needs_openni
def test_no_device_is_a_clear_error() -> None:
    with pytest.raises(DeviceNotFound, match=r"no devices found|could not open"):
        OpenNI2Source(read_timeout_s=15).connect()


@needs_openni
def test_dummy_device_streams_registered_frames() -> None:
    with OpenNI2Source("Dummy", read_timeout_s=15) as src:
        frames = [src.read() for _ in range(3)]
    assert [f.seq for f in frames] == [0, 1, 2]
    f = frames[0]
    assert f.depth_shape == (240, 320) and f.color_shape == (240, 320, 3)
    assert f.intrinsics.depth_scale == 1000.0
    assert f.depth_array().max() > 0
    assert frames[2].stamp_ns >= frames[0].stamp_ns


@needs_openni
def test_calibration_file_overrides_intrinsics(tmp_path: Path) -> None:
    calib = {
        "fx": 300.0,
        "fy": 301.0,
        "cx": 160.0,
        "cy": 120.0,
        "width": 320,
        "height": 240,
        "depth_scale": 1000.0,
    }
    (tmp_path / "k.json").write_text(json.dumps(calib))
    with OpenNI2Source("Dummy", calibration=tmp_path / "k.json", read_timeout_s=15) as src:
        assert src.read().intrinsics.fx == 300.0
    (tmp_path / "bad.json").write_text("{}")
    with pytest.raises(DriverError, match="bad calibration"):
        OpenNI2Source("Dummy", calibration=tmp_path / "bad.json").connect()


@pytest.mark.device
def test_real_camera() -> None:
    try:
        with OpenNI2Source(read_timeout_s=15) as src:
            f = src.read()
    except DeviceNotFound as exc:
        pytest.skip(f"no OpenNI2 camera attached: {exc}")
    assert f.depth_shape == (f.intrinsics.height, f.intrinsics.width)


@needs_openni
def test_unplayable_oni_file_is_a_clear_error(tmp_path: Path) -> None:
    bad = tmp_path / "empty.oni"
    bad.write_bytes(b"not an oni file")
    with pytest.raises(DriverError, match=r"empty\.oni|could not open"):
        OpenNI2Source(oni_file=bad, read_timeout_s=15).connect()
