"""A fast seeded generator of bad payloads: random, truncated, oversized and type-confused."""

from __future__ import annotations

import contextlib
import copy
import itertools
import math
import random
import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import msgpack
import numpy as np
from wheelchair_perception.schemas.base import WireModel
from wheelchair_perception.schemas.control import Odometry, UserCommand, VelocityCommand
from wheelchair_perception.schemas.detections import Detection, DetectionSet
from wheelchair_perception.schemas.frames import CameraIntrinsics, CameraMount, RgbdFrame
from wheelchair_perception.schemas.wire import WireError, decode, encode, max_payload_bytes

NAN, INF = math.nan, math.inf

# Values that stand in for a field of another type, or for a number that must be refused.
CONFUSERS: list[Any] = [
    None,
    True,
    False,
    0,
    -1,
    1,
    2**31,
    2**63 - 1,
    -(2**63),
    2**64 - 1,
    1e308,
    -1e308,
    5e-324,
    NAN,
    INF,
    -INF,
    -0.0,
    0.5,
    "",
    "x",
    "x" * 100,
    "nan",
    "inf",
    "-inf",
    "1e999",
    "0x10",
    b"",
    b"\x00" * 7,
    b"\xff" * 64,
    [],
    [0],
    [1, 2, 3],
    [NAN, NAN, NAN],
    [INF, 0, 0],
    [[1, 2]] * 4,
    {},
    {"a": 1},
    {"schema": "RgbdFrame"},
    [None] * 3,
]

# msgpack headers that claim huge sizes, followed by almost nothing: a decoder must refuse them
# by the claimed length, before allocating it.
BOMBS: list[bytes] = [
    b"\xc6\x7f\xff\xff\xff",  # bin32, 2 GiB
    b"\xc6\xff\xff\xff\xff",  # bin32, 4 GiB
    b"\xdb\x7f\xff\xff\xff",  # str32, 2 GiB
    b"\xdd\x7f\xff\xff\xff",  # array32, 2^31 items
    b"\xdf\x7f\xff\xff\xff",  # map32, 2^31 pairs
    b"\xc9\x7f\xff\xff\xff\x01",  # ext32, 2 GiB
    b"\xc5\xff\xff",  # bin16, 64 KiB
]


def _small_frame(h: int = 12, w: int = 16, *, seed: int = 0, mount: bool = True) -> RgbdFrame:
    rng = np.random.default_rng(seed)
    color = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
    depth = rng.integers(500, 4000, (h, w), dtype=np.uint16)
    return RgbdFrame.from_arrays(
        color,
        depth,
        CameraIntrinsics.kinect_v1(w, h),
        seq=7,
        stamp_ns=time.time_ns(),
        mount=CameraMount(height_m=1.0, tilt_deg=10.0) if mount else None,
    )


def _detection(label: str = "desk") -> Detection:
    return Detection(
        id=3,
        label=label,
        score=0.8,
        corners_px=[(1.0, 2.0), (30.0, 2.0), (30.0, 40.0), (1.0, 40.0)],
        inliers=25,
        center_m=(0.1, 0.2, 2.0),
        size_m=(1.2, 0.6, 0.75),
        yaw_deg=5.0,
        distance_m=1.8,
        corners_m=[(0.0, 0.0, 2.0)] * 8,
        base_position_m=(2.0, 0.1, 0.4),
        base_yaw_deg=3.0,
        n_points=900,
        uncertainty_m=0.01,
    )


def templates(now_ns: int | None = None) -> dict[str, list[WireModel]]:
    """Valid messages of each schema the fuzzer mutates (stamps at ``now_ns``)."""
    now = time.time_ns() if now_ns is None else now_ns
    door = _detection("door").model_copy(update={"yaw_deg": -20.0})
    return {
        "RgbdFrame": [_small_frame(), _small_frame(6, 8, seed=1, mount=False)],
        "DetectionSet": [
            DetectionSet(
                seq=1,
                stamp_ns=now,
                published_ns=now,
                detections=[_detection(), door],
                timings_ms={"total": 120.0, "2d": 50.0},
            ),
            DetectionSet(seq=2, stamp_ns=now),
        ],
        "UserCommand": [UserCommand(stamp_ns=now, v_mps=0.0, omega_radps=0.0)],
        "Odometry": [Odometry(stamp_ns=now, x_m=1.0, y_m=2.0, yaw_rad=0.3, v_mps=0.0)],
        "VelocityCommand": [VelocityCommand(stamp_ns=now, v_mps=0.0, omega_radps=0.0)],
        "Detection": [_detection()],
    }


def _leaf_paths(value: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    """Paths to every leaf and every container of a decoded message (dict keys, list indices)."""
    out: list[tuple[Any, ...]] = [prefix] if prefix else []
    if isinstance(value, dict):
        for k, v in value.items():
            out += _leaf_paths(v, (*prefix, k))
    elif isinstance(value, list):
        for i, v in enumerate(value[:4]):
            out += _leaf_paths(v, (*prefix, i))
    return out


def _set(tree: Any, path: tuple[Any, ...], value: Any) -> None:
    for p in path[:-1]:
        tree = tree[p]
    tree[path[-1]] = value


@dataclass
class _Template:
    payload: bytes
    tree: dict[str, Any]
    paths: list[tuple[Any, ...]]

    def fresh(self) -> dict[str, Any]:
        """A new mutable copy of the decoded message (unpacking is the fastest deep copy)."""
        tree: dict[str, Any] = msgpack.unpackb(self.payload, raw=False)
        return tree


@dataclass
class FuzzStats:
    """What a fuzz run produced and how the decoder answered."""

    generated: int = 0
    by_strategy: Counter[str] = field(default_factory=Counter)
    rejected: int = 0
    accepted: int = 0
    rejected_fields: Counter[str] = field(default_factory=Counter)
    unexpected: list[str] = field(default_factory=list)
    largest_bytes: int = 0
    seconds: float = 0.0

    def as_dict(self) -> dict[str, Any]:
        """JSON-friendly figures."""
        return {
            "generated": self.generated,
            "rejected": self.rejected,
            "accepted": self.accepted,
            "by_strategy": dict(self.by_strategy),
            "top_rejected_fields": dict(self.rejected_fields.most_common(12)),
            "unexpected": self.unexpected[:20],
            "largest_bytes": self.largest_bytes,
            "seconds": round(self.seconds, 2),
        }


class PayloadFuzzer:
    """Bad payloads for one schema, from a seed: the same seed gives the same payloads.

    Args:
        schema: the schema the receiver expects (``RgbdFrame``, ``DetectionSet``, …).
        seed: generator seed.
        oversize_every: one payload in this many is larger than the schema's size limit
            (0: never). Those are the expensive ones (a frame's limit is 16 MiB).
        robot: robot id of the templates.
    """

    STRATEGIES: tuple[tuple[str, float], ...] = (
        ("random_bytes", 0.08),
        ("random_msgpack", 0.07),
        ("truncate", 0.15),
        ("flip", 0.15),
        ("splice", 0.07),
        ("field", 0.26),
        ("drop_field", 0.05),
        ("extra_field", 0.03),
        ("header", 0.05),
        ("other_schema", 0.04),
        ("bomb", 0.05),
    )

    def __init__(
        self, schema: str, *, seed: int = 0, oversize_every: int = 0, robot: str = "jiaolong"
    ) -> None:
        self.schema = schema
        # random.Random: a scalar draw costs ~0.1 µs, a numpy Generator call ~2–20 µs.
        self.rng = random.Random(seed)
        self.oversize_every = oversize_every
        all_t = templates()
        self._own = [
            self._template(
                m.model_copy(update={"robot": robot}) if "robot" in type(m).model_fields else m
            )
            for m in all_t[schema]
        ]
        self._others = [encode(m) for name, ms in all_t.items() if name != schema for m in ms]
        names, weights = zip(*self.STRATEGIES, strict=True)
        self._names = list(names)
        self._weights = list(itertools.accumulate(weights))
        self._n = 0

    @staticmethod
    def _template(msg: WireModel) -> _Template:
        payload = encode(msg)
        tree = msgpack.unpackb(payload, raw=False)
        return _Template(payload, tree, _leaf_paths(tree))

    def _pick(self, seq: list[Any]) -> Any:
        return seq[self.rng.randrange(len(seq))]

    def _confuser(self) -> Any:
        # A copy: a later mutation must never write into the shared list (a cycle).
        value = self._pick(CONFUSERS)
        return copy.deepcopy(value) if isinstance(value, list | dict) else value

    def _int(self, lo: int, hi: int) -> int:
        """An integer in [lo, hi) (randrange is 5x slower)."""
        return lo + int(self.rng.random() * (hi - lo))

    def _random_value(self, depth: int = 0) -> Any:
        r = self._int(0, 8 if depth < 3 else 5)
        if r == 0:
            return self._int(-(2**62), 2**62)
        if r == 1:
            return self.rng.gauss(0.0, 1.0) * 10.0 ** self._int(-5, 300)
        if r == 2:
            return self.rng.randbytes(self._int(0, 64)).decode("latin-1")
        if r == 3:
            return self.rng.randbytes(self._int(0, 256))
        if r == 4:
            return self._confuser()
        if r == 5:
            return [self._random_value(depth + 1) for _ in range(self._int(0, 5))]
        keys = [
            "schema",
            "version",
            "robot",
            "seq",
            "stamp_ns",
            "intrinsics",
            "color",
            "depth",
            "detections",
            "v_mps",
            "x",
        ]
        return {self._pick(keys): self._random_value(depth + 1) for _ in range(self._int(0, 6))}

    def one(self) -> tuple[str, bytes]:
        """The next (strategy, payload)."""
        self._n += 1
        if self.oversize_every and self._n % self.oversize_every == 0:
            t = self._pick(self._own)
            limit = max_payload_bytes(self.schema)
            return "oversize", t.payload + b"\x00" * (limit + 1 - len(t.payload))
        name = self.rng.choices(self._names, cum_weights=self._weights)[0]
        return name, getattr(self, f"_{name}")()

    def __iter__(self) -> Iterator[tuple[str, bytes]]:
        while True:
            yield self.one()

    # -- strategies -------------------------------------------------------------------------

    def _random_bytes(self) -> bytes:
        n = min(int(self.rng.expovariate(1 / 200)), 65536)
        head = self._pick([b"", b"\x80", b"\x8f", b"\xde\x00\x10", b"\xdf"])
        return head + self.rng.randbytes(n)

    def _random_msgpack(self) -> bytes:
        value = self._random_value()
        if isinstance(value, dict) and self.rng.random() < 0.5:
            value.update({"schema": self.schema, "version": 1})
        return msgpack.packb(value, use_bin_type=True)

    def _truncate(self) -> bytes:
        t = self._pick(self._own).payload
        return t[: self._int(0, len(t))]

    def _flip(self) -> bytes:
        t = bytearray(self._pick(self._own).payload)
        # Mostly the msgpack structure at the front (the bulk pixels at the end decode anyway).
        span = min(len(t), 400) if self.rng.random() < 0.8 else len(t)
        for _ in range(self._int(1, 9)):
            t[self._int(0, span)] = self._int(0, 256)
        return bytes(t)

    def _splice(self) -> bytes:
        t = self._pick(self._own).payload
        i, j = sorted((self._int(0, len(t)), self._int(0, len(t))))
        r = self._int(0, 3)
        if r == 0:
            return t[:i] + t[j:]
        if r == 1:
            return t[:i] + t[i:j] + t[i:j] + t[j:]
        return t[:i] + self.rng.randbytes(self._int(1, 32)) + t[i:]

    def _field(self) -> bytes:
        t = self._pick(self._own)
        tree = t.fresh()
        for _ in range(1 + int(self.rng.random() < 0.2)):
            path = self._pick(t.paths)
            value = self._confuser() if self.rng.random() < 0.7 else self._random_value()
            with contextlib.suppress(KeyError, IndexError, TypeError):
                _set(tree, path, value)
        return msgpack.packb(tree, use_bin_type=True)

    def _drop_field(self) -> bytes:
        tree = self._pick(self._own).fresh()
        tree.pop(self._pick(list(tree)), None)
        return msgpack.packb(tree, use_bin_type=True)

    def _extra_field(self) -> bytes:
        tree = self._pick(self._own).fresh()
        tree[self._pick(["evil", "__class__", "model_config", "x" * 40, ""])] = 1
        return msgpack.packb(tree, use_bin_type=True)

    def _header(self) -> bytes:
        tree = self._pick(self._own).fresh()
        key = self._pick(["schema", "version"])
        tree[key] = self._pick(
            [
                None,
                2,
                0,
                -1,
                "1",
                1.0,
                True,
                "RgbdFrame ",
                "Frame",
                "WireModel",
                "BaseModel",
                [1],
                b"RgbdFrame",
                2**64 - 1,
            ]
        )
        return msgpack.packb(tree, use_bin_type=True)

    def _other_schema(self) -> bytes:
        return self._pick(self._others)

    def _bomb(self) -> bytes:
        bomb = self._pick(BOMBS) + self.rng.randbytes(self._int(0, 16))
        r = self._int(0, 4)
        if r == 0:
            return bomb
        if r == 1:  # deep nesting: a stack, not a heap, exhaustion
            return b"\x91" * self._int(100, 5000) + b"\x00"
        # A valid-looking message whose bulk field (or any field) claims gigabytes.
        tree = self._pick(self._own).fresh()
        target = self._pick([k for k in tree if isinstance(tree[k], bytes)] or list(tree))
        tree.pop(target, None)
        pk = msgpack.Packer(use_bin_type=True)
        body = pk.pack_map_header(len(tree) + 1) + b"".join(
            pk.pack(k) + pk.pack(v) for k, v in tree.items()
        )
        return body + pk.pack(target) + bomb


def check_decoder(fuzzer: PayloadFuzzer, cls: type[WireModel], n: int) -> FuzzStats:
    """Decode ``n`` fuzzed payloads in-process: each must be a message or a ``WireError``.

    Returns:
        Counts by strategy, rejections by field, and any exception other than WireError.
    """
    stats = FuzzStats()
    t0 = time.perf_counter()
    for _ in range(n):
        strategy, payload = fuzzer.one()
        stats.generated += 1
        stats.by_strategy[strategy] += 1
        stats.largest_bytes = max(stats.largest_bytes, len(payload))
        try:
            decode(payload, cls)
        except WireError as exc:
            stats.rejected += 1
            stats.rejected_fields[exc.field.split(".")[0]] += 1
        except Exception as exc:  # the property under test: nothing but WireError escapes
            stats.unexpected.append(f"{strategy}: {type(exc).__name__}: {exc}"[:300])
        else:
            stats.accepted += 1
    stats.seconds = time.perf_counter() - t0
    return stats


def invalid_payloads(
    schema: str, cls: type[WireModel], n: int, *, seed: int, oversize_every: int = 0
) -> tuple[list[bytes], FuzzStats]:
    """``n`` payloads that the decoder refuses (those it would accept are skipped and counted)."""
    fuzzer = PayloadFuzzer(schema, seed=seed, oversize_every=oversize_every)
    stats = FuzzStats()
    out: list[bytes] = []
    t0 = time.perf_counter()
    while len(out) < n:
        strategy, payload = fuzzer.one()
        stats.generated += 1
        try:
            decode(payload, cls)
        except WireError as exc:
            stats.rejected += 1
            stats.by_strategy[strategy] += 1
            stats.rejected_fields[exc.field.split(".")[0]] += 1
            stats.largest_bytes = max(stats.largest_bytes, len(payload))
            out.append(payload)
        else:
            stats.accepted += 1
    stats.seconds = time.perf_counter() - t0
    return out, stats


def float_leaves(msg: WireModel) -> list[tuple[Any, ...]]:
    """Paths of every float in a message's wire form (for NaN / inf injection)."""
    tree = msgpack.unpackb(encode(msg), raw=False)
    return [p for p in _leaf_paths(tree) if isinstance(_get(tree, p), float)]


def _get(tree: Any, path: tuple[Any, ...]) -> Any:
    for p in path:
        tree = tree[p]
    return tree


def with_value(msg: WireModel, path: tuple[Any, ...], value: Any) -> bytes:
    """The wire form of ``msg`` with the value at ``path`` replaced (re-packed, no validation)."""
    tree = msgpack.unpackb(encode(msg), raw=False)
    _set(tree, path, value)
    return bytes(msgpack.packb(tree, use_bin_type=True))
