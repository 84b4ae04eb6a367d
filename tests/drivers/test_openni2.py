"""OpenNI2 driver up to the device boundary, with OpenNI2's own Dummy device."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from wheelchair_perception.drivers.errors import DeviceNotFound, DriverError
from wheelchair_perception.drivers.openni2 import (
    OpenNI2Source,
    find_openni2_lib,
    intrinsics_from_fov,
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
