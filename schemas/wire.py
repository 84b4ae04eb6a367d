"""The wire format: msgpack maps with a schema name and version, validated on decode."""

from __future__ import annotations

import threading
import time
from typing import Any, TypeVar

import msgpack
from pydantic import ValidationError

from .base import WireModel
from .control import (
    ControllerStatus,
    Odometry,
    ReloadReply,
    ReloadRequest,
    UserCommand,
    VelocityCommand,
)
from .detections import Detection, DetectionSet, Metrics
from .frames import RgbdFrame

#: The version this code writes. 2 added Detection.source and the doorway state, opening
#: height, desk top height and knee depth, bed top height and "unknown" free side.
WIRE_VERSION = 2
#: The oldest version this code reads: every field added since has a default, so a payload of
#: an older writer (a recording, a node not yet upgraded) decodes with those defaults.
MIN_WIRE_VERSION = 1
SCHEMA_KEY = "schema"
VERSION_KEY = "version"

# Every message type that travels on the wire, by its schema name.
MESSAGES: dict[str, type[WireModel]] = {
    cls.__name__: cls
    for cls in (
        RgbdFrame,
        Detection,
        DetectionSet,
        Metrics,
        UserCommand,
        Odometry,
        VelocityCommand,
        ControllerStatus,
        ReloadRequest,
        ReloadReply,
    )
}

MiB = 1 << 20
# Refused before unpacking: a frame of 1920x1080 (color + depth) is about 10 MiB.
MAX_PAYLOAD_BYTES: dict[str, int] = {"RgbdFrame": 16 * MiB, "DetectionSet": 1 * MiB}
DEFAULT_MAX_PAYLOAD_BYTES = 256 * 1024

M = TypeVar("M", bound=WireModel)


class WireError(ValueError):
    """A payload that is not a valid message; ``field`` names what is wrong."""

    def __init__(self, field: str, problem: str, schema: str | None = None) -> None:
        self.field = field
        self.problem = problem
        self.schema = schema
        where = f"{schema}." if schema else ""
        super().__init__(f"{where}{field}: {problem}")


# How far ahead of the receiver's clock a stamp may be (clock skew between hosts on one LAN).
DEFAULT_FUTURE_TOLERANCE_S = 0.5


class StampError(WireError):
    """A message stamped too far ahead of the receiver's clock (a wrong clock, or forged)."""


def check_stamp(
    stamp_ns: int,
    *,
    now_ns: int | None = None,
    future_tolerance_s: float = DEFAULT_FUTURE_TOLERANCE_S,
    schema: str | None = None,
) -> None:
    """Refuse a stamp more than ``future_tolerance_s`` ahead of this host's wall clock.

    Every ingress (serve, controller, dashboard, record) calls this before it uses a message, so
    that one message from a host with a wrong clock never becomes the "newest" stamp that makes
    every later, correct message look old.

    Args:
        stamp_ns: the message's stamp, UNIX epoch ns.
        now_ns: the receiver's wall clock, ns (default: ``time.time_ns()``).
        future_tolerance_s: accepted clock skew, seconds.
        schema: the message's schema name, for the error.

    Raises:
        StampError: the stamp is too far in the future.
    """
    now = time.time_ns() if now_ns is None else now_ns
    ahead_s = (stamp_ns - now) * 1e-9
    if ahead_s > future_tolerance_s:
        raise StampError(
            "stamp_ns",
            f"{ahead_s:.3f} s ahead of this host's clock (tolerance {future_tolerance_s:g} s): "
            "check the sender's clock (NTP)",
            schema,
        )


_local = threading.local()


def _packer() -> msgpack.Packer:
    # A Packer is not thread-safe; one per thread keeps its internal buffer warm.
    p = getattr(_local, "packer", None)
    if p is None:
        p = _local.packer = msgpack.Packer(use_bin_type=True)
    return p


def _plain(value: Any) -> Any:
    if isinstance(value, tuple):
        return [_plain(v) for v in value]
    if isinstance(value, list):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    return value


def _omit_defaults(msg: WireModel, body: dict[str, Any]) -> None:
    """Leave out the additive fields at their default (a message's WIRE_OMIT_AT_DEFAULT),
    in nested messages too: older readers refuse unknown keys."""
    for omit in getattr(msg, "WIRE_OMIT_AT_DEFAULT", ()):
        if omit in body and body[omit] == type(msg).model_fields[omit].default:
            del body[omit]
    for name in type(msg).model_fields:
        value, sub = getattr(msg, name), body.get(name)
        if isinstance(value, WireModel) and isinstance(sub, dict):
            _omit_defaults(value, sub)
        elif isinstance(value, (list, tuple)) and isinstance(sub, list):
            for v, b in zip(value, sub, strict=False):
                if isinstance(v, WireModel) and isinstance(b, dict):
                    _omit_defaults(v, b)


def encode(msg: WireModel) -> bytes:
    """Encode a message as a msgpack map with ``schema`` and ``version`` keys.

    Args:
        msg: any message of ``MESSAGES``.

    Returns:
        The payload bytes.
    """
    name = type(msg).__name__
    if name not in MESSAGES:
        raise TypeError(f"{name} is not a wire message")
    if isinstance(msg, RgbdFrame):
        # Bulk bytes go out as memoryviews: no intermediate copy (≈0.2 ms a VGA frame).
        body: dict[str, Any] = {
            k: getattr(msg, k) for k in ("robot", "frame_id", "seq", "stamp_ns", "color_encoding")
        }
        body["intrinsics"] = msg.intrinsics.model_dump()
        body["color_shape"] = list(msg.color_shape)
        body["depth_shape"] = list(msg.depth_shape)
        body["mount"] = None if msg.mount is None else msg.mount.model_dump()
        if msg.depth_encoding != "raw":
            # Only when coded: a raw frame's payload stays what every version-2 reader knows.
            body["depth_encoding"] = msg.depth_encoding
        body["color"] = memoryview(msg.color)
        body["depth"] = memoryview(msg.depth)
    else:
        body = _plain(msg.model_dump(mode="json"))
        _omit_defaults(msg, body)
    body[SCHEMA_KEY] = name
    body[VERSION_KEY] = WIRE_VERSION
    return bytes(_packer().pack(body))


def max_payload_bytes(schema: str) -> int:
    """The largest payload accepted for a schema, bytes."""
    return MAX_PAYLOAD_BYTES.get(schema, DEFAULT_MAX_PAYLOAD_BYTES)


def _unpack(payload: bytes | bytearray | memoryview, limit: int) -> Any:
    try:
        return msgpack.unpackb(
            payload,
            raw=False,
            strict_map_key=True,
            max_bin_len=limit,
            max_str_len=min(limit, 64 * 1024),
            max_array_len=100_000,
            max_map_len=1024,
            max_ext_len=0,
        )
    except (
        ValueError,
        TypeError,
        msgpack.ExtraData,
        msgpack.FormatError,
        msgpack.StackError,
    ) as exc:
        raise WireError("payload", f"not a valid msgpack message ({exc})") from None
    except Exception as exc:  # msgpack raises a few odd types on corrupt input
        raise WireError("payload", f"not a valid msgpack message ({type(exc).__name__})") from None


def _check_header(data: Any, expected: str | None) -> str:
    if not isinstance(data, dict):
        raise WireError("payload", f"expected a map, got {type(data).__name__}", expected)
    name = data.pop(SCHEMA_KEY, None)
    version = data.pop(VERSION_KEY, None)
    if not isinstance(name, str) or name not in MESSAGES:
        raise WireError(SCHEMA_KEY, f"unknown schema {name!r}", expected)
    if expected is not None and name != expected:
        raise WireError(SCHEMA_KEY, f"expected {expected}, got {name}", expected)
    if (
        not isinstance(version, int)
        or isinstance(version, bool)
        or not MIN_WIRE_VERSION <= version <= WIRE_VERSION
    ):
        raise WireError(
            VERSION_KEY,
            f"unsupported version {version!r}, need {MIN_WIRE_VERSION}..{WIRE_VERSION}",
            name,
        )
    return name


def _validate(cls: type[M], data: dict[str, Any]) -> M:
    try:
        return cls.model_validate(data)
    except ValidationError as exc:
        err = exc.errors()[0]
        loc = ".".join(str(p) for p in err.get("loc", ()))
        msg = err.get("msg", "invalid")
        cause = (err.get("ctx") or {}).get("error")
        if not loc and isinstance(cause, ValueError) and ": " in str(cause):
            # Whole-message checks (sizes against shapes) name their field first.
            loc, msg = str(cause).split(": ", 1)
        raise WireError(loc or "payload", msg, cls.__name__) from None


def decode(payload: bytes | bytearray | memoryview, cls: type[M]) -> M:
    """Decode and validate a payload that must be a ``cls`` message.

    Args:
        payload: the bytes received.
        cls: the expected message class.

    Returns:
        The validated message.

    Raises:
        WireError: anything wrong; ``field`` names the offending field.
    """
    name = cls.__name__
    limit = max_payload_bytes(name)
    if len(payload) > limit:
        raise WireError("payload", f"{len(payload)} bytes exceeds the {limit}-byte limit", name)
    data = _unpack(payload, limit)
    _check_header(data, name)
    return _validate(cls, data)


def decode_any(payload: bytes | bytearray | memoryview) -> WireModel:
    """Decode a payload of any known schema (the name travels in the message)."""
    limit = max(max(MAX_PAYLOAD_BYTES.values()), DEFAULT_MAX_PAYLOAD_BYTES)
    if len(payload) > limit:
        raise WireError("payload", f"{len(payload)} bytes exceeds the {limit}-byte limit")
    data = _unpack(payload, limit)
    name = _check_header(data, None)
    if len(payload) > max_payload_bytes(name):
        raise WireError("payload", f"{len(payload)} bytes exceeds the limit", name)
    return _validate(MESSAGES[name], data)
