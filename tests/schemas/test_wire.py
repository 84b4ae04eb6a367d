"""Round trips of every message, and a fuzz of the decoders that may only raise WireError."""

from __future__ import annotations

import contextlib
import math

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from wheelchair_perception.schemas import (
    CameraIntrinsics,
    CameraMount,
    ControllerStatus,
    ControlMode,
    DeskInfo,
    Detection,
    DetectionSet,
    DoorInfo,
    Metrics,
    Odometry,
    Pose2D,
    ReloadReply,
    ReloadRequest,
    RgbdFrame,
    StageStats,
    UserCommand,
    VelocityCommand,
    WireError,
    decode,
    encode,
)
from wheelchair_perception.schemas.wire import MESSAGES, decode_any, max_payload_bytes

K = CameraIntrinsics(fx=60.0, fy=60.0, cx=15.5, cy=11.5, width=32, height=24, depth_scale=1000)


def small_frame(seq: int = 3) -> RgbdFrame:
    rng = np.random.default_rng(seq)
    color = rng.integers(0, 255, (24, 32, 3), dtype=np.uint8)
    depth = rng.integers(0, 5000, (24, 32), dtype=np.uint16)
    return RgbdFrame.from_arrays(
        color, depth, K, seq=seq, stamp_ns=123456789, mount=CameraMount(height_m=0.9)
    )


def detection() -> Detection:
    return Detection(
        id=7,
        label="door",
        score=0.93,
        corners_px=[(1.0, 2.0), (30.0, 2.5), (29.0, 20.0), (0.5, 21.0)],
        inliers=42,
        center_m=(0.1, 0.2, 2.3),
        size_m=(1.0, 0.2, 2.0),
        yaw_deg=12.5,
        distance_m=2.1,
        corners_m=[(float(i), 0.0, 2.0) for i in range(8)],
        base_position_m=(2.3, -0.1, 1.0),
        n_points=1234,
        uncertainty_m=0.008,
        door=DoorInfo(
            opening_width_m=0.82,
            required_width_m=1.0,
            passable=False,
            approach=Pose2D(x_m=1.3, y_m=0.0, yaw_deg=0.0),
        ),
    )


SAMPLES = [
    small_frame(),
    detection(),
    DetectionSet(
        seq=3, stamp_ns=10, published_ns=20, detections=[detection()], timings_ms={"features": 12.5}
    ),
    DetectionSet(seq=4, stamp_ns=11),
    Metrics(
        component="perception",
        stamp_ns=1,
        uptime_s=2.0,
        fps_in=30.0,
        fps_out=29.5,
        dropped=1,
        queue_depth=0,
        stages={"2d": StageStats(p50_ms=10, p95_ms=12, count=30)},
        errors={"wire": 2},
    ),
    UserCommand(stamp_ns=5, v_mps=0.5, omega_radps=-0.1),
    Odometry(stamp_ns=5, x_m=1.0, y_m=2.0, yaw_rad=0.3),
    VelocityCommand(stamp_ns=6, v_mps=0.4, omega_radps=0.2, mode=ControlMode.DOOR, user_weight=0.3),
    ControllerStatus(stamp_ns=7, mode=ControlMode.SHARED, message="door 0.82 m: too narrow"),
    ReloadRequest(model_dir="/var/lib/wheelchair/models/home", requested_by="dashboard"),
    ReloadReply(ok=False, model_id="home@0123456789ab", error="no manifest", switched_ns=None),
]


def test_every_message_has_a_sample() -> None:
    assert {type(s).__name__ for s in SAMPLES} == set(MESSAGES)


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda m: type(m).__name__)
def test_round_trip(msg) -> None:  # type: ignore[no-untyped-def]
    payload = encode(msg)
    assert decode(payload, type(msg)) == msg
    assert decode_any(payload) == msg
    raw = msgpack.unpackb(payload)
    assert raw["schema"] == type(msg).__name__ and raw["version"] == 2


def test_frame_arrays_are_views_of_the_payload_bytes() -> None:
    f = decode(encode(small_frame()), RgbdFrame)
    assert f.color_array().shape == (24, 32, 3)
    assert f.depth_array().dtype == np.dtype("<u2")
    d = f.depth_m()
    assert np.isnan(d[f.depth_array() == 0]).all()
    assert np.allclose(d[f.depth_array() > 0], f.depth_array()[f.depth_array() > 0] / 1000.0)


def _raw(msg) -> dict:  # type: ignore[no-untyped-def]
    return msgpack.unpackb(encode(msg))


def _pack(d: dict) -> bytes:
    return msgpack.packb(d, use_bin_type=True)


@pytest.mark.parametrize(
    ("mutate", "field"),
    [
        (lambda d: d.update(color=d["color"][:-1]), "color"),
        (lambda d: d.update(depth=b"\0" * 10), "depth"),
        (lambda d: d.update(color_shape=[24, 32, 4]), "color_shape"),
        (lambda d: d.update(depth_shape=[24, 31]), "depth_shape"),
        (lambda d: d.update(seq=-1), "seq"),
        (lambda d: d.update(seq="three"), "seq"),
        (lambda d: d["intrinsics"].update(fx=float("nan")), "intrinsics.fx"),
        (lambda d: d.update(extra_field=1), "extra_field"),
        (lambda d: d.update(schema="DetectionSet"), "schema"),
        (lambda d: d.update(version=3), "version"),
        (lambda d: d.pop("stamp_ns"), "stamp_ns"),
        (lambda d: d.update(color_encoding="rgb16"), "color_encoding"),
    ],
)
def test_bad_frames_name_the_field(mutate, field: str) -> None:  # type: ignore[no-untyped-def]
    d = _raw(small_frame())
    mutate(d)
    with pytest.raises(WireError) as exc:
        decode(_pack(d), RgbdFrame)
    assert exc.value.field.startswith(field.split(".")[0]), exc.value
    assert field.split(".")[0] in str(exc.value)


def test_nan_and_inf_are_refused_in_detections() -> None:
    for bad in (math.nan, math.inf, -math.inf):
        d = _raw(DetectionSet(seq=1, stamp_ns=1, detections=[detection()]))
        d["detections"][0]["yaw_deg"] = bad
        with pytest.raises(WireError, match="yaw_deg"):
            decode(_pack(d), DetectionSet)


def test_oversized_payload_is_refused_before_unpacking() -> None:
    limit = max_payload_bytes("DetectionSet")
    with pytest.raises(WireError, match="exceeds"):
        decode(b"\x00" * (limit + 1), DetectionSet)
    # A bin header that claims more than the limit is refused by the unpacker, unallocated.
    claim = b"\x81\xa5color\xc6" + (0x7FFFFFFF).to_bytes(4, "big")
    with pytest.raises(WireError, match="payload"):
        decode(claim, RgbdFrame)


payloads = st.one_of(
    st.binary(max_size=512),
    st.builds(
        lambda v: msgpack.packb(v, use_bin_type=True),
        st.recursive(
            st.none()
            | st.booleans()
            | st.integers(-(2**63), 2**64 - 1)
            | st.floats()
            | st.text(max_size=20)
            | st.binary(max_size=40),
            lambda c: (
                st.lists(c, max_size=5) | st.dictionaries(st.text(max_size=10), c, max_size=5)
            ),
            max_leaves=20,
        ),
    ),
)


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(payloads)
def test_fuzz_decoders_only_raise_wire_error(payload: bytes) -> None:
    for cls in (RgbdFrame, DetectionSet, Metrics, UserCommand):
        with contextlib.suppress(WireError):
            decode(payload, cls)


@settings(max_examples=300, deadline=None)
@given(st.data())
def test_fuzz_truncated_and_type_confused_real_messages(data: st.DataObject) -> None:
    msg = data.draw(st.sampled_from(SAMPLES))
    payload = encode(msg)
    cut = data.draw(st.integers(0, len(payload) - 1))
    with pytest.raises(WireError):
        decode(payload[:cut], type(msg))
    d = msgpack.unpackb(payload)
    key = data.draw(st.sampled_from(sorted(k for k in d if k not in ("schema", "version"))))
    d[key] = data.draw(
        st.one_of(
            st.text(max_size=5),
            st.lists(st.integers(-(2**63), 2**63), max_size=3),
            st.dictionaries(st.text(max_size=3), st.integers(-9, 9), max_size=2),
            st.binary(max_size=4),
        )
    )
    with contextlib.suppress(WireError):
        decode(_pack(d), type(msg))


def test_a_version_1_detection_decodes_with_the_defaults_of_the_fields_added_since() -> None:
    """A writer of wire version 1 (a recording, a node not yet upgraded) is still read."""
    det = Detection(
        label="door",
        score=0.9,
        corners_px=[(0, 0), (10, 0), (10, 10), (0, 10)],
        door=DoorInfo(opening_width_m=0.9, required_width_m=0.8, passable=True),
    )
    raw = _raw(DetectionSet(seq=1, stamp_ns=1, detections=[det]))
    raw["version"] = 1
    for d in raw["detections"]:
        d.pop("source")
        for k in ("state", "opening_height_m", "reason"):
            d["door"].pop(k)
    got = decode(_pack(raw), DetectionSet).detections[0]
    assert got.source == "appearance"
    assert got.door is not None and got.door.state == "unknown" and got.door.passable
    raw["version"] = 0
    with pytest.raises(WireError, match="version"):
        decode(_pack(raw), DetectionSet)


@pytest.mark.parametrize("complete", [True, False])
def test_a_field_added_to_a_nested_message_is_left_out_at_its_default(complete: bool) -> None:
    """DeskInfo.knee_width_complete came after wire version 2 shipped: a reader without it
    refuses unknown keys, so it goes out only when it says something (False)."""
    desk = DeskInfo(
        knee_height_m=0.7,
        knee_width_m=0.8,
        required_height_m=0.65,
        required_width_m=1.0,
        dockable=False,
        knee_width_complete=complete,
    )
    det = Detection(label="desk", score=0.9, corners_px=[(0, 0), (9, 0), (9, 9), (0, 9)], desk=desk)
    msg = DetectionSet(seq=1, stamp_ns=1, detections=[det])
    raw = _raw(msg)
    assert ("knee_width_complete" in raw["detections"][0]["desk"]) is (not complete)
    got = decode(encode(msg), DetectionSet).detections[0].desk
    assert got is not None and got.knee_width_complete is complete
