"""`perception bench controller`: the ControllerNode's loop over real Zenoh with live inputs."""

from __future__ import annotations

import argparse
import json
import logging
import multiprocessing as mp
import os
import platform
import resource
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
from wheelchair_perception.clients.controller.config import ControllerConfig
from wheelchair_perception.plumbing.children import stop_child
from wheelchair_perception.plumbing.cliopts import CommandParser, add_log_arg
from wheelchair_perception.plumbing.logs import setup_logging
from wheelchair_perception.schemas import keys

log = logging.getLogger(__name__)

RESULTS_BLOCK = "SIM-CONTROLLER-LOOP"


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _inputs() -> tuple[Any, Any, Any]:
    """A rendered 640x480 frame of the door scene 2.5 m before the door, its ground-truth
    DetectionSet, and the chair pose (what the feeder publishes, restamped)."""
    from wheelchair_perception.clients.controller.geometry import Pose2
    from wheelchair_perception.drivers.synthetic.render import Renderer

    from .sim_detections import GroundTruthDetections
    from .sim_trial import make_world
    from .sim_world import SimCamera

    cfg = ControllerConfig()
    cam = SimCamera()
    world = make_world("door", {"opening_width_m": 1.2}, cfg)
    pose = world.objects[0].anchor.forward(-2.5)
    res = Renderer(world.scene, mount=cam.mount, seed=0).render(pose.as_tuple())
    gt = GroundTruthDetections(cfg.chair, cam)
    gt.reset(world, 0)
    for i in range(50):  # the source misses 5 % of frames: take the first set with the door
        ds = gt.detect(Pose2(*pose.as_tuple()), 0, i)
        if ds.detections:
            return res, ds, pose
    raise RuntimeError("the door is not in view of the benchmark's pose")


def feeder(
    endpoint: str,
    duration_s: float,
    user_hz: float,
    det_hz: float,
    depth_hz: float,
    odom_hz: float,
    ready: Any,
    counts: Any,
) -> None:
    """Publish UserCommand, DetectionSet, RgbdFrame and Odometry at their rates (own process).

    Each stream is paced on its own absolute schedule; every message carries the wall-clock
    stamp of its publication, so the node sees live, fresh inputs.
    """
    import zenoh
    from wheelchair_perception.plumbing.bus import zenoh_config
    from wheelchair_perception.schemas.control import Odometry, UserCommand
    from wheelchair_perception.schemas.wire import encode

    res, ds0, pose = _inputs()
    zenoh.init_log_from_env_or("error")
    session = zenoh.open(zenoh_config(connect=[endpoint]))
    pubs = {
        "user": session.declare_publisher(keys.cmd_user()),
        "detections": session.declare_publisher(keys.detections()),
        "depth": session.declare_publisher(keys.camera_rgbd()),
        "odom": session.declare_publisher(keys.odom()),
    }
    seqs = {k: 0 for k in pubs}

    def message(kind: str, now: int) -> bytes:
        s = seqs[kind]
        if kind == "user":
            return encode(UserCommand(stamp_ns=now, v_mps=0.4, omega_radps=0.0))
        if kind == "detections":
            return encode(ds0.model_copy(update={"seq": s, "stamp_ns": now, "published_ns": now}))
        if kind == "depth":
            return encode(res.frame(s, now))
        return encode(
            Odometry(
                stamp_ns=now, x_m=pose.x, y_m=pose.y, yaw_rad=pose.yaw, v_mps=0.0, omega_radps=0.0
            )
        )

    rates = {"user": user_hz, "detections": det_hz, "depth": depth_hz, "odom": odom_hz}
    active = {k: r for k, r in rates.items() if r > 0}
    ready.set()
    t0 = time.monotonic()
    nxt = dict.fromkeys(active, t0)
    end = t0 + duration_s
    while True:
        kind = min(nxt, key=lambda k: nxt[k])
        due = nxt[kind]
        if due >= end:
            break
        delay = due - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        pubs[kind].put(message(kind, time.time_ns()))
        seqs[kind] += 1
        nxt[kind] = due + 1.0 / active[kind]
    for k, n in seqs.items():
        counts[k] = n
    for p in pubs.values():
        p.undeclare()
    session.close()


def _pct(xs: np.ndarray) -> dict[str, float]:
    if xs.size == 0:
        return {}
    return {
        "min": float(xs.min()),
        "p50": float(np.percentile(xs, 50)),
        "p95": float(np.percentile(xs, 95)),
        "p99": float(np.percentile(xs, 99)),
        "max": float(xs.max()),
        "mean": float(xs.mean()),
    }


def run(
    duration_s: float = 60.0,
    rate_hz: float = 20.0,
    user_hz: float = 20.0,
    det_hz: float = 5.0,
    depth_hz: float = 30.0,
    odom_hz: float = 20.0,
    depth_stride: int = 8,
) -> dict[str, Any]:
    """Run the node for duration_s against a feeder process; return the loop's figures.

    Args:
        duration_s: measured time, seconds (after the feeder is ready).
        rate_hz: the node's configured loop rate, Hz.
        user_hz: joystick rate, Hz.
        det_hz: DetectionSet rate, Hz.
        depth_hz: RgbdFrame (640x480) rate, Hz; 0 = the node does not subscribe to depth.
        odom_hz: odometry rate, Hz (0 = none).
        depth_stride: the node's depth pixel step.

    Returns:
        The figures (JSON-ready).
    """
    import zenoh
    from wheelchair_perception.clients.controller.node import ControllerNode
    from wheelchair_perception.plumbing.bus import zenoh_config

    load_before = os.getloadavg()
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    zenoh.init_log_from_env_or("error")
    session = zenoh.open(zenoh_config(listen=[endpoint]))
    cfg = ControllerConfig(rate_hz=rate_hz)
    node = ControllerNode(session, cfg, use_depth=depth_hz > 0, depth_stride=depth_stride)
    starts: list[float] = []
    compute: list[float] = []
    modes: dict[str, int] = {}
    tick = node.tick

    def timed_tick() -> Any:
        t = time.perf_counter()
        starts.append(t)
        out = tick()
        compute.append((time.perf_counter() - t) * 1e3)
        m = out.status.mode.value
        modes[m] = modes.get(m, 0) + 1
        return out

    node.tick = timed_tick  # type: ignore[method-assign]
    ctx = mp.get_context("spawn")
    ready = ctx.Event()
    counts = ctx.Manager().dict()
    proc = ctx.Process(
        target=feeder,
        args=(endpoint, duration_s + 1.0, user_hz, det_hz, depth_hz, odom_hz, ready, counts),
        daemon=True,
    )
    proc.start()
    try:
        if not ready.wait(120):
            raise RuntimeError("the feeder did not start within 120 s")
        time.sleep(0.5)  # its session has connected; inputs are flowing
        stop = threading.Event()
        node.inbox.reset_counts()  # count what arrives while measured
        ru0 = resource.getrusage(resource.RUSAGE_SELF)
        t0 = time.perf_counter()
        timer = threading.Timer(duration_s, stop.set)
        timer.start()
        node.run(stop)
        wall = time.perf_counter() - t0
        ru1 = resource.getrusage(resource.RUSAGE_SELF)
        proc.join(30)
    finally:  # (SIGTERM, as Process.terminate sends; a daemon child, never killed here)
        stop_child(proc, signals=(signal.SIGTERM,), timeout_s=5, kill=False)
        node.close()
        session.close()
    load_after = os.getloadavg()
    st = np.asarray(starts)
    periods = np.diff(st) * 1e3
    comp = np.asarray(compute)
    period_ms = 1e3 / rate_hz
    return {
        "duration_s": wall,
        "rate_hz_configured": rate_hz,
        "ticks": len(starts),
        "rate_hz_achieved": (len(starts) - 1) / (st[-1] - st[0]) if len(starts) > 1 else 0.0,
        "period_ms": _pct(periods),
        "overruns": node.overruns,
        "periods_over_1p5x": int(np.sum(periods > 1.5 * period_ms)),
        "compute_ms": _pct(comp),
        "cpu_s_node_process": (ru1.ru_utime + ru1.ru_stime) - (ru0.ru_utime + ru0.ru_stime),
        "inputs_hz": {"user": user_hz, "detections": det_hz, "depth": depth_hz, "odom": odom_hz},
        "published": dict(counts),
        "received": dict(node.inbox.received),
        "bad_messages": node.bad_messages,
        "modes": modes,
        "depth_stride": depth_stride,
        "loadavg_before": list(load_before),
        "loadavg_after": list(load_after),
        "cpus": os.cpu_count(),
        "machine": platform.platform(),
        "python": platform.python_version(),
    }


def markdown(r: dict[str, Any], command: str) -> str:
    """The controller-loop block of the SIM section of docs/RESULTS.md."""
    p, c = r["period_ms"], r["compute_ms"]
    hz = r["inputs_hz"]
    lb, la = r["loadavg_before"], r["loadavg_after"]
    return "\n".join(
        [
            "### Controller loop rate (target ≥ 20 Hz)",
            "",
            f"Produced by `{command}`: the ControllerNode in one process, subscribed over real "
            "Zenoh on loopback, against a feeder process publishing live inputs — UserCommand "
            f"{hz['user']:.0f} Hz, Odometry {hz['odom']:.0f} Hz, DetectionSets "
            f"{hz['detections']:.0f} Hz (a door), 640×480 RgbdFrames {hz['depth']:.0f} Hz "
            f"(rendered door scene; the node turns the newest into obstacle points every tick, "
            f"stride {r['depth_stride']}). Machine: {r['cpus']} cores shared with other "
            f"engineers' jobs; load average (1/5/15 min) {lb[0]:.2f} / {lb[1]:.2f} / "
            f"{lb[2]:.2f} before, {la[0]:.2f} / {la[1]:.2f} / {la[2]:.2f} after.",
            "",
            "| | |",
            "|---|---|",
            f"| configured rate | {r['rate_hz_configured']:.0f} Hz |",
            f"| duration, ticks | {r['duration_s']:.1f} s, {r['ticks']} |",
            f"| achieved rate | {r['rate_hz_achieved']:.2f} Hz |",
            f"| period p50 / p95 / p99 / max | {p['p50']:.1f} / {p['p95']:.1f} / "
            f"{p['p99']:.1f} / {p['max']:.1f} ms |",
            f"| overruns (tick ended past its slot) | {r['overruns']} |",
            f"| periods > 1.5 × {1e3 / r['rate_hz_configured']:.0f} ms | "
            f"{r['periods_over_1p5x']} |",
            f"| compute per tick p50 / p95 / max | {c['p50']:.2f} / {c['p95']:.2f} / "
            f"{c['max']:.2f} ms |",
            f"| node process CPU | {100 * r['cpu_s_node_process'] / r['duration_s']:.0f} % "
            "of one core |",
            "| inputs received (user / odom / detections / depth) | "
            + " / ".join(
                str(r["received"].get(k, 0)) for k in ("user", "odom", "detections", "depth")
            )
            + " |",
            "",
        ]
    )


def build_parser() -> argparse.ArgumentParser:
    """The `perception bench controller` options."""
    ap = CommandParser(
        prog="perception bench controller",
        description="The controller node's loop over loopback Zenoh with live inputs: achieved "
        "rate, period percentiles, overruns, compute per tick.",
    )
    ap.add_argument("--duration", type=float, default=60.0, help="seconds (default 60)")
    ap.add_argument("--rate", type=float, default=20.0, help="node loop rate, Hz (default 20)")
    ap.add_argument("--user-rate", type=float, default=20.0, help="UserCommand Hz (20)")
    ap.add_argument("--det-rate", type=float, default=5.0, help="DetectionSet Hz (5)")
    ap.add_argument("--depth-rate", type=float, default=30.0, help="RgbdFrame Hz (30; 0 = none)")
    ap.add_argument("--odom-rate", type=float, default=20.0, help="Odometry Hz (20; 0 = none)")
    ap.add_argument("--depth-stride", type=int, default=8, help="node's depth pixel step")
    ap.add_argument("--out", type=Path, default=Path("out/bench_controller"), help="folder")
    ap.add_argument(
        "--docs",
        type=Path,
        default=None,
        metavar="DOCS_DIR",
        help="also write the figures into the SIM section of DOCS_DIR/RESULTS.md",
    )
    add_log_arg(ap, daemon=False)
    return ap


def main(argv: list[str] | None = None) -> int:
    """`perception bench controller [--duration S] [--out DIR]`: figures to stdout and JSON."""
    args = build_parser().parse_args(argv)
    setup_logging(args.log_level)
    if args.duration <= 0:
        print("perception bench controller: error: --duration must be > 0", file=sys.stderr)
        return 2
    r = run(
        args.duration,
        args.rate,
        args.user_rate,
        args.det_rate,
        args.depth_rate,
        args.odom_rate,
        args.depth_stride,
    )
    command = "perception bench controller " + " ".join(argv if argv is not None else sys.argv[1:])
    r["command"] = command
    args.out.mkdir(parents=True, exist_ok=True)
    out = args.out / "bench_controller.json"
    out.write_text(json.dumps(r, indent=1))
    p, c = r["period_ms"], r["compute_ms"]
    print(
        f"controller loop: {r['ticks']} ticks in {r['duration_s']:.1f} s = "
        f"{r['rate_hz_achieved']:.2f} Hz (configured {r['rate_hz_configured']:.0f}); period "
        f"p50 {p.get('p50', float('nan')):.1f} p95 {p.get('p95', float('nan')):.1f} "
        f"p99 {p.get('p99', float('nan')):.1f} max {p.get('max', float('nan')):.1f} ms; "
        f"overruns {r['overruns']}; compute p50 {c['p50']:.2f} p95 {c['p95']:.2f} ms; "
        f"received {r['received']}; load {r['loadavg_before'][0]:.2f} -> "
        f"{r['loadavg_after'][0]:.2f}"
    )
    print(f"wrote {out}")
    if args.docs is not None:
        from .sim_report import write_results_block

        write_results_block(args.docs / "RESULTS.md", RESULTS_BLOCK, markdown(r, command))
    return 0


if __name__ == "__main__":
    sys.exit(main())
