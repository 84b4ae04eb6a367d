"""Bad input: decoders in-process, then ``perception serve`` and the controller over real Zenoh."""

from __future__ import annotations

import json
import math
import os
import re
import signal
import threading
import time
import tracemalloc
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
import zenoh
from wheelchair_perception.plumbing.bus import decode_sample, zenoh_config
from wheelchair_perception.schemas import keys
from wheelchair_perception.schemas.base import WireModel
from wheelchair_perception.schemas.control import Odometry, UserCommand, VelocityCommand
from wheelchair_perception.schemas.detections import DetectionSet
from wheelchair_perception.schemas.frames import CameraIntrinsics, CameraMount, RgbdFrame
from wheelchair_perception.schemas.wire import (
    MAX_PAYLOAD_BYTES,
    MESSAGES,
    WireError,
    decode,
    encode,
)

from tests.helpers import REPO, children_of, free_port, perception, stop, wait_for
from tests.reliability.common import Hub
from tests.reliability.fuzz import (
    BOMBS,
    PayloadFuzzer,
    check_decoder,
    float_leaves,
    invalid_payloads,
    templates,
    with_value,
)

# Normal suite: a few thousand payloads per target; FUZZ_N (with -m slow: 100 000) for the run
# whose figures go to docs/RELIABILITY.md.
N_FAST = 5000
N_SLOW = int(os.environ.get("FUZZ_N", "100000"))
PACE_HZ = 1000.0  # bad frames a second into the service
RESULTS = Path(os.environ.get("FUZZ_OUT", str(REPO / "out" / "fuzz")))


def _record(name: str, figures: dict[str, Any]) -> None:
    print(f"\n{name}: {json.dumps(figures)}")
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / f"{name}.json").write_text(json.dumps(figures, indent=1))


# ----------------------------------------------------------------------------- in-process


DECODED = ["RgbdFrame", "DetectionSet", "UserCommand", "Odometry", "VelocityCommand", "Detection"]


@pytest.mark.parametrize("schema", DECODED)
def test_decoder_raises_only_wire_error(schema: str) -> None:
    stats = check_decoder(PayloadFuzzer(schema, seed=11), MESSAGES[schema], 2000)
    assert not stats.unexpected, stats.unexpected
    assert stats.rejected > 0.85 * stats.generated, stats.as_dict()


@pytest.mark.slow
@pytest.mark.timeout(1800)
@pytest.mark.parametrize("schema", DECODED)
def test_decoder_raises_only_wire_error_100k(schema: str) -> None:
    stats = check_decoder(
        PayloadFuzzer(schema, seed=12, oversize_every=20_000), MESSAGES[schema], N_SLOW
    )
    _record(f"decoder_{schema}", stats.as_dict())
    assert not stats.unexpected, stats.unexpected


def _all_messages() -> Iterator[tuple[str, Any]]:
    for name, msgs in templates().items():
        for m in msgs:
            yield name, m


@pytest.mark.parametrize(
    "bad",
    [math.nan, math.inf, -math.inf, "nan", "inf", "-inf", "1e999"],
    ids=["nan", "inf", "-inf", "str-nan", "str-inf", "str--inf", "str-1e999"],
)
def test_nan_and_inf_are_refused_in_every_float_field(bad: Any) -> None:
    """Intrinsics, mount, poses, boxes, commands, odometry: not one float field takes NaN/inf."""
    checked = []
    for name, msg in _all_messages():
        for path in float_leaves(msg):
            with pytest.raises(WireError):
                decode(with_value(msg, path, bad), MESSAGES[name])
            checked.append(f"{name}.{'.'.join(map(str, path))}")
    # The fields the pipeline and the controller compute with are among those checked.
    for must in (
        "RgbdFrame.intrinsics.fx",
        "RgbdFrame.intrinsics.depth_scale",
        "RgbdFrame.mount.tilt_deg",
        "UserCommand.v_mps",
        "UserCommand.omega_radps",
        "Odometry.x_m",
        "Odometry.yaw_rad",
        "VelocityCommand.v_mps",
        "DetectionSet.detections.0.center_m.2",
        "DetectionSet.detections.0.distance_m",
        "DetectionSet.detections.0.corners_px.0.0",
    ):
        assert must in checked, must


def test_size_bombs_are_refused_without_allocating() -> None:
    frame = templates()["RgbdFrame"][0]
    tree = msgpack.unpackb(encode(frame), raw=False)
    tree.pop("color")
    pk = msgpack.Packer(use_bin_type=True)
    head = (
        pk.pack_map_header(len(tree) + 1)
        + b"".join(pk.pack(k) + pk.pack(v) for k, v in tree.items())
        + pk.pack("color")
    )
    tracemalloc.start()
    try:
        for bomb in BOMBS:
            for payload in (bomb, bomb + b"\x00" * 100, head + bomb):
                t0 = time.perf_counter()
                with pytest.raises(WireError):
                    decode(payload, RgbdFrame)
                assert time.perf_counter() - t0 < 0.05
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 4 * 2**20, f"decoding size bombs allocated {peak} bytes"
    # Larger than the limit: refused by its length before msgpack sees it.
    big = bytes(MAX_PAYLOAD_BYTES["RgbdFrame"] + 1)
    t0 = time.perf_counter()
    with pytest.raises(WireError, match="exceeds"):
        decode(big, RgbdFrame)
    assert time.perf_counter() - t0 < 0.01
    with pytest.raises(WireError, match="exceeds"):
        decode(bytes(300_000), UserCommand)


def test_zenoh_max_message_size_drops_oversized_messages() -> None:
    """The secure configs cap Zenoh's reassembly buffer (default 1 GiB) at 32 MiB."""
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    conf = zenoh_config(listen=[ep])
    conf.insert_json5("transport/link/rx/max_message_size", str(32 * 2**20))
    conf.insert_json5("transport/shared_memory/enabled", "false")
    rx = zenoh.open(conf)
    tx_conf = zenoh_config(connect=[ep])
    tx_conf.insert_json5("transport/shared_memory/enabled", "false")
    tx = zenoh.open(tx_conf)
    sizes: list[int] = []
    try:
        sub = rx.declare_subscriber("fuzz/big", lambda s: sizes.append(len(s.payload)))
        time.sleep(0.5)
        pub = tx.declare_publisher("fuzz/big", congestion_control=zenoh.CongestionControl.BLOCK)
        pub.put(bytes(40 * 2**20))
        pub.put(bytes(20 * 2**20))
        wait_for(lambda: bool(sizes), 10, "the 20 MiB sample")
        time.sleep(0.5)
        assert sizes == [20 * 2**20]
        pub.undeclare()
        sub.undeclare()
    finally:
        tx.close()
        rx.close()


# ----------------------------------------------------------------------------- perception serve


def _good_frames(recording: Path, n: int = 6) -> list[RgbdFrame]:
    from wheelchair_perception.drivers.replay import ReplaySource

    src = ReplaySource(recording, realtime=False)
    with src:
        return [src.read() for _ in range(min(n, len(src)))]


def edge_frames(base: RgbdFrame) -> dict[str, RgbdFrame]:
    """Frames that decode (every number finite) but push the pipeline to its limits."""
    k = base.intrinsics
    h, w = base.depth_shape

    def intr(**upd: float) -> CameraIntrinsics:
        return k.model_copy(update=upd)

    def frame(**upd: Any) -> RgbdFrame:
        return base.model_copy(update=upd)

    tiny_c, tiny_d = bytes(3), bytes(2)
    one = CameraIntrinsics(fx=1, fy=1, cx=0, cy=0, width=1, height=1)
    line = CameraIntrinsics(fx=525, fy=525, cx=319.5, cy=0, width=640, height=1)
    return {
        "no_depth": frame(depth=bytes(h * w * 2)),
        "depth_max": frame(depth=b"\xff\xff" * (h * w)),
        "black": frame(color=bytes(h * w * 3)),
        "white": frame(color=b"\xff" * (h * w * 3)),
        "fx_tiny": frame(intrinsics=intr(fx=5e-324, fy=5e-324)),
        "fx_huge": frame(intrinsics=intr(fx=1e308, fy=1e308)),
        "cx_far": frame(intrinsics=intr(cx=-1e308, cy=1e308)),
        "depth_scale_tiny": frame(intrinsics=intr(depth_scale=5e-324)),
        "depth_scale_huge": frame(intrinsics=intr(depth_scale=1e308)),
        "tilt_89": frame(mount=CameraMount(height_m=5.0, tilt_deg=89.0, x_m=1e300)),
        "tilt_-89": frame(mount=CameraMount(height_m=0.0, tilt_deg=-89.0)),
        "one_pixel": frame(
            intrinsics=one, color_shape=(1, 1, 3), color=tiny_c, depth_shape=(1, 1), depth=tiny_d
        ),
        "one_row": frame(
            intrinsics=line,
            color_shape=(1, 640, 3),
            color=bytes(640 * 3),
            depth_shape=(1, 640),
            depth=b"\x10\x10" * 640,
        ),
        "seq_max": frame(seq=2**63 - 1),
    }


class _Serve:
    def __init__(self, model: Path, tmp: Path) -> None:
        self.hub = Hub(free_port())
        self.log = tmp / "serve.log"
        self.proc = perception(
            "serve",
            "--model",
            str(model),
            "--workers",
            "2",
            "--max-age-ms",
            "3000",
            "--connect",
            self.hub.endpoint,
            log=self.log,
        )
        names = {"serve", "serve-worker-0", "serve-worker-1"}
        wait_for(lambda: self.alive() and names <= self.hub.alive, 120, "perception serve")
        self.workers = sorted(children_of(self.proc.pid))
        self.pub = self.hub.session.declare_publisher(
            keys.camera_rgbd(), congestion_control=zenoh.CongestionControl.BLOCK
        )

    def alive(self) -> bool:
        assert self.proc.poll() is None, self.log.read_text()[-3000:]
        return True

    def metrics_after(self, t_ns: int, timeout_s: float = 30.0) -> Any:
        wait_for(
            lambda: self.alive() and (m := self.hub.metric()) is not None and m.stamp_ns > t_ns,
            timeout_s,
            "fresh Metrics",
        )
        return self.hub.metric()

    def close(self) -> None:
        try:
            self.pub.undeclare()
            rc = stop(self.proc, signal.SIGTERM, timeout_s=20)
            assert rc == 0, self.log.read_text()[-3000:]
        finally:
            self.hub.close()


def _fuzz_serve(
    model: Path, recording: Path, tmp: Path, n: int, *, oversize: int, name: str
) -> dict[str, Any]:
    payloads, gen = invalid_payloads("RgbdFrame", RgbdFrame, n, seed=21)
    big = bytes(MAX_PAYLOAD_BYTES["RgbdFrame"] + 1)
    good = _good_frames(recording)
    svc = _Serve(model, tmp)
    try:
        # Phase 1: invalid payloads (and a few over the size limit) at PACE_HZ, which the
        # service's loop mostly keeps up with (faster, latest-frame-wins drops most unread).
        # None decodes, so no worker is busy and every one is decoded or dropped.
        t0 = time.monotonic()
        for i, p in enumerate(payloads):
            svc.pub.put(p)
            if oversize and i % max(1, n // oversize) == 0:
                svc.pub.put(big)
            # One at a time: a burst arrives in one Zenoh batch and all but its last are dropped.
            time.sleep(max(0.0, t0 + (i + 1) / PACE_HZ - time.monotonic()))
        sent = n + (oversize and len(range(0, n, max(1, n // oversize))))
        send_s = time.monotonic() - t0
        wait_for(
            lambda: svc.alive() and (m := svc.hub.metric()) is not None and m.frames_in >= sent,
            120,
            f"the service to receive {sent} payloads",
        )
        m1 = svc.metrics_after(time.time_ns())
        assert m1.frames_in == sent
        # Refused on arrival (head unreadable: "wire"; stamped in the future: "future_stamp"),
        # refused by the full decode ("wire"), or dropped unread by latest-frame-wins.
        refused = m1.errors.get("wire", 0) + m1.errors.get("future_stamp", 0)
        assert refused + m1.dropped == sent, m1
        assert m1.frames_out == 0 and m1.stale == 0 and "worker_died" not in m1.errors, m1

        # Phase 2: frames that decode but carry extreme (finite) numbers, one at a time.
        edges = edge_frames(good[0])
        outcome: dict[str, str] = {}
        for i, (label, f) in enumerate(edges.items()):
            seq = 1_000_000 + i if label != "seq_max" else f.seq
            n_before: int = svc.hub.n_sets
            svc.pub.put(encode(f.model_copy(update={"seq": seq, "stamp_ns": time.time_ns()})))

            def published(n_before: int = n_before) -> bool:
                return svc.hub.n_sets > n_before

            try:
                wait_for(published, 8, label)
                outcome[label] = "published"
            except AssertionError:
                outcome[label] = "not published"
        m2 = svc.metrics_after(time.time_ns())
        assert "worker_died" not in m2.errors, m2
        assert sorted(children_of(svc.proc.pid)) == svc.workers, "a worker was replaced"

        # Phase 3: real frames again: detections flow.
        n_before = svc.hub.n_sets
        t_good = time.time_ns()
        for i in range(3):
            for f in good:
                svc.pub.put(
                    encode(f.model_copy(update={"seq": 2_000_000 + i, "stamp_ns": time.time_ns()}))
                )
                time.sleep(0.1)
        wait_for(lambda: svc.hub.n_sets >= n_before + 3, 60, "DetectionSets after the fuzz")
        with svc.hub.lock:
            after = [ds for t, ds in svc.hub.sets if ds.stamp_ns >= t_good]
        assert any(d.detections for d in after), "the service finds objects again"
        assert svc.hub.bad == 0, "every published DetectionSet and Metrics decodes"
        m3 = svc.metrics_after(time.time_ns())
        figures = {
            "payloads_sent": sent,
            "oversized_sent": sent - n,
            "send_s": round(send_s, 2),
            "frames_in": m1.frames_in,
            "wire_errors": m1.errors.get("wire", 0),
            "future_stamp_errors": m1.errors.get("future_stamp", 0),
            "dropped_latest_wins": m1.dropped,
            "generator": gen.as_dict(),
            "edge_frames": outcome,
            "errors_after_edges": m2.errors,
            "frames_out_after_edges": m2.frames_out,
            "sets_after_fuzz": len(after),
            "final_metrics": {
                "frames_in": m3.frames_in,
                "frames_out": m3.frames_out,
                "errors": m3.errors,
                "dropped": m3.dropped,
                "stale": m3.stale,
            },
            "workers_replaced": 0,
            "service_exit": "clean",
        }
    finally:
        svc.close()
    _record(name, figures)
    return figures


@pytest.mark.timeout(240)
def test_serve_survives_fuzzed_frames(
    room_model: Path, room_recording: Path, tmp_path: Path
) -> None:
    _fuzz_serve(room_model, room_recording, tmp_path, N_FAST, oversize=2, name="serve_fast")


@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_serve_survives_100k_fuzzed_frames(
    room_model: Path, room_recording: Path, tmp_path: Path
) -> None:
    _fuzz_serve(room_model, room_recording, tmp_path, N_SLOW, oversize=10, name="serve_100k")


# ----------------------------------------------------------------------------- controller


CONTROLLER_NODE = REPO / "clients" / "controller" / "node.py"  # the source file
CONTROLLER_INPUTS: dict[str, tuple[str, type[WireModel]]] = {  # key → schema decoded
    "cmd_user": ("UserCommand", UserCommand),
    "odom": ("Odometry", Odometry),
    "detections": ("DetectionSet", DetectionSet),
    "camera_rgbd": ("RgbdFrame", RgbdFrame),
}


def _bad_counts(log: Path) -> dict[str, int]:
    lines = re.findall(r"event=controller_stats .*? bad=(\S+)", log.read_text())
    if not lines or lines[-1] == "0":
        return {}
    return {k: int(v) for k, v in (item.split(":") for item in lines[-1].split(","))}


class _VelocityLog:
    def __init__(self, session: zenoh.Session) -> None:
        self.lock = threading.Lock()
        self.cmds: list[tuple[float, VelocityCommand]] = []
        self.bad = 0
        self.sub = session.declare_subscriber(keys.cmd_vel(), self._on)

    def _on(self, sample: Any) -> None:
        cmd = decode_sample(sample, VelocityCommand)
        with self.lock:
            if cmd is None:
                self.bad += 1
            else:
                self.cmds.append((time.monotonic(), cmd))

    def since(self, t: float) -> list[VelocityCommand]:
        with self.lock:
            return [c for tc, c in self.cmds if tc >= t]


def _hostile_valid(now: int) -> list[tuple[str, bytes]]:
    """Messages that decode but must not move the chair: future, ancient, other robot."""
    hour = 3600 * 10**9
    return [
        ("cmd_user", encode(UserCommand(stamp_ns=now + hour, v_mps=3.0, omega_radps=6.0))),
        ("cmd_user", encode(UserCommand(stamp_ns=0, v_mps=3.0, omega_radps=0.0))),
        ("cmd_user", encode(UserCommand(stamp_ns=2**63, v_mps=-3.0, omega_radps=-6.0))),
        ("cmd_user", encode(UserCommand(robot="other", stamp_ns=now, v_mps=3.0, omega_radps=0.0))),
        (
            "odom",
            encode(
                Odometry(
                    stamp_ns=now,
                    x_m=1e308,
                    y_m=-1e308,
                    yaw_rad=1e300,
                    v_mps=1e300,
                    omega_radps=-1e300,
                )
            ),
        ),
    ]


def _fuzz_controller(tmp: Path, n_per_input: int, name: str) -> dict[str, Any]:
    if not CONTROLLER_NODE.exists():
        pytest.skip("clients/controller/node.py does not exist yet")
    hub = Hub(free_port())
    log = tmp / "controller.log"
    proc = perception("controller", "--connect", hub.endpoint, "--log-level", "INFO", log=log)
    vel = _VelocityLog(hub.session)
    pubs = {
        k: hub.session.declare_publisher(
            getattr(keys, k)(), congestion_control=zenoh.CongestionControl.BLOCK
        )
        for k in CONTROLLER_INPUTS
    }
    sent: Counter[str] = Counter()
    figures: dict[str, Any] = {"per_input": n_per_input}

    def put_garbage(k: str, j: int) -> None:
        pubs[k].put(garbage[k][j % n_per_input])
        sent[CONTROLLER_INPUTS[k][0]] += 1

    try:
        wait_for(
            lambda: proc.poll() is None and "controller" in hub.alive,
            60,
            "the controller's liveliness",
        )
        garbage = {}
        for i, (k, (schema, cls)) in enumerate(CONTROLLER_INPUTS.items()):
            garbage[k], gen = invalid_payloads(schema, cls, n_per_input, seed=31 + i)
            figures[f"generator_{schema}"] = gen.as_dict()
        # Phase 1: garbage and hostile-but-valid messages only: the chair never moves.
        t1 = time.monotonic()
        hostile = _hostile_valid(time.time_ns())
        every = max(1, n_per_input // (4 * len(hostile)))
        for j in range(n_per_input):
            for k in pubs:
                put_garbage(k, j)
            if j % every == 0:
                hk, hp = hostile[(j // every) % len(hostile)]
                pubs[hk].put(hp)
        figures["phase1_send_s"] = round(time.monotonic() - t1, 2)
        time.sleep(1.0)
        phase1 = vel.since(t1)
        assert phase1, "the controller publishes while fuzzed"
        moving = [c for c in phase1 if c.v_mps != 0.0 or c.omega_radps != 0.0]
        assert not moving, f"motion from garbage: {moving[:3]}"
        assert proc.poll() is None, log.read_text()[-3000:]
        figures["phase1_commands_all_zero"] = len(phase1)

        # Phase 2: a valid joystick stream with garbage interleaved: the chair follows the
        # user, never faster, never backwards. Depth obstacles are on (the default), so valid
        # depth frames with the camera's mount come too (no reading: nothing in the way).
        t2 = time.monotonic()
        j = 0
        k_small = CameraIntrinsics(
            fx=60.0, fy=60.0, cx=31.5, cy=23.5, width=64, height=48, depth_scale=1000.0
        )
        no_depth = np.zeros((48, 64), np.uint16)
        black = np.zeros((48, 64, 3), np.uint8)
        while time.monotonic() < t2 + 3.0:
            for _ in range(10):
                for k in pubs:
                    put_garbage(k, j)
                j += 1
            # The valid messages last: the controller keeps the newest depth frame of a tick.
            now = time.time_ns()
            pubs["cmd_user"].put(encode(UserCommand(stamp_ns=now, v_mps=0.4, omega_radps=0.0)))
            pubs["odom"].put(encode(Odometry(stamp_ns=now, x_m=0.0, y_m=0.0, yaw_rad=0.0)))
            pubs["detections"].put(encode(DetectionSet(seq=j, stamp_ns=now)))
            pubs["camera_rgbd"].put(
                encode(
                    RgbdFrame.from_arrays(
                        black, no_depth, k_small, seq=j, stamp_ns=now, mount=CameraMount()
                    )
                )
            )
            time.sleep(0.05)
        phase2 = vel.since(t2)
        assert all(0.0 <= c.v_mps <= 0.4 + 1e-9 for c in phase2), [c.v_mps for c in phase2]
        assert all(math.isfinite(c.omega_radps) and abs(c.omega_radps) <= 6 for c in phase2)
        assert max(c.v_mps for c in phase2) > 0.0, "valid commands still drive the chair"
        figures["phase2_max_v"] = max(c.v_mps for c in phase2)

        # Phase 3: the joystick goes silent, the garbage goes on: back to zero, and it stays.
        t3 = time.monotonic()
        for j in range(min(n_per_input, 2000)):
            for k in pubs:
                put_garbage(k, j)
            if j % 100 == 0:
                time.sleep(0.02)
        time.sleep(max(0.0, t3 + 2.5 - time.monotonic()))
        moving_at = [tc - t3 for tc, c in vel.cmds if tc >= t3 and (c.v_mps or c.omega_radps)]
        stop_after = max(moving_at) if moving_at else 0.0
        assert stop_after < 1.0, f"still moving {stop_after:.2f} s after the joystick stopped"
        assert vel.since(t3 + 1.0), "the controller still publishes"
        figures["phase3_last_motion_after_s"] = round(stop_after, 3)
        assert vel.bad == 0
        time.sleep(1.0)
    finally:
        for pub in pubs.values():
            pub.undeclare()
        rc = stop(proc, signal.SIGINT, timeout_s=15)
        vel.sub.undeclare()
        hub.close()
    assert rc == 0, log.read_text()[-3000:]
    bad = _bad_counts(log)
    figures["garbage_sent"] = dict(sent)
    figures["controller_bad_counts"] = bad
    # Every bad joystick, odometry and detection message is counted; of the frames only the
    # newest per tick is decoded (latest wins), so fewer are.
    for schema in ("UserCommand", "Odometry", "DetectionSet"):
        assert bad.get(schema, 0) == sent[schema], (schema, bad, dict(sent))
    assert 1 <= bad.get("RgbdFrame", 0) <= sent["RgbdFrame"]
    _record(name, figures)
    return figures


@pytest.mark.timeout(240)
def test_controller_never_moves_on_garbage(tmp_path: Path) -> None:
    _fuzz_controller(tmp_path, 1500, "controller_fast")


@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_controller_never_moves_on_100k_garbage(tmp_path: Path) -> None:
    _fuzz_controller(tmp_path, N_SLOW // 4, "controller_100k")
