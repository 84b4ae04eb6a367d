"""A probe process for the link-cut test: logs what it receives as JSON lines, plays a joystick."""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from pathlib import Path
from typing import Any

import zenoh
from wheelchair_perception.plumbing.bus import close_session
from wheelchair_perception.plumbing.children import install_stop_handlers
from wheelchair_perception.schemas import keys
from wheelchair_perception.schemas.control import (
    ControllerStatus,
    Odometry,
    UserCommand,
    VelocityCommand,
)
from wheelchair_perception.schemas.detections import DetectionSet, Metrics
from wheelchair_perception.schemas.wire import WireError, decode, encode


def main(argv: list[str] | None = None) -> int:
    """Subscribe to detections, metrics, cmd/vel and controller status; write one line each."""
    ap = argparse.ArgumentParser(prog="netns_probe", description=__doc__)
    ap.add_argument("--zenoh-config", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True, help="JSON-lines file")
    ap.add_argument(
        "--joystick-v",
        type=float,
        default=None,
        help="publish this forward speed on cmd/user (and odometry) at 20 Hz",
    )
    args = ap.parse_args(argv)
    stop = threading.Event()
    install_stop_handlers(stop)
    zenoh.init_log_from_env_or("error")
    lock = threading.Lock()
    out = open(args.out, "a", buffering=1)  # noqa: SIM115 - closed in finally

    def write(kind: str, **fields: Any) -> None:
        with lock:
            out.write(json.dumps({"t": time.time(), "kind": kind, **fields}) + "\n")

    def on_sample(sample: Any) -> None:
        key = str(sample.key_expr)
        payload = bytes(sample.payload.to_bytes())
        try:
            if key.endswith("/perception/detections"):
                ds = decode(payload, DetectionSet)
                write("detections", seq=ds.seq, stamp_ns=ds.stamp_ns, n=len(ds.detections))
            elif key.endswith("/metrics"):
                m = decode(payload, Metrics)
                write(
                    "metrics",
                    component=m.component,
                    frames_in=m.frames_in,
                    frames_out=m.frames_out,
                    dropped=m.dropped,
                    stale=m.stale,
                )
            elif key.endswith("/cmd/vel"):
                v = decode(payload, VelocityCommand)
                write("cmd_vel", v=v.v_mps, omega=v.omega_radps, mode=v.mode.value)
            elif key.endswith("/controller/status"):
                st = decode(payload, ControllerStatus)
                write("status", mode=st.mode.value, stale=st.stale_inputs)
        except WireError as exc:
            write("bad", key=key, error=str(exc))

    session = zenoh.open(zenoh.Config.from_file(str(args.zenoh_config)))
    subs = [
        session.declare_subscriber(k, on_sample)
        for k in (
            keys.detections(),
            f"{keys.robot_prefix()}/*/metrics",
            keys.cmd_vel(),
            keys.controller_status(),
        )
    ]
    write("ready")
    peers: set[str] = set()
    try:
        while not stop.wait(0.05):
            now_peers = {str(z) for z in session.info.peers_zid()}
            if now_peers != peers:  # a session to a peer opened or closed (lease expiry)
                peers = now_peers
                write("peers", zids=sorted(peers))
            if args.joystick_v is not None:
                now = time.time_ns()
                session.put(
                    keys.cmd_user(),
                    encode(UserCommand(stamp_ns=now, v_mps=args.joystick_v, omega_radps=0.0)),
                )
                session.put(
                    keys.odom(), encode(Odometry(stamp_ns=now, x_m=0.0, y_m=0.0, yaw_rad=0.0))
                )
    finally:
        close_session(session, subs)
        out.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
