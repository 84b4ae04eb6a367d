"""A subscriber for the cluster tests: one JSON line per message, to a file, until SIGTERM.

Usage: python cluster_subscriber.py LISTEN_ENDPOINT OUT_FILE [ROBOT]
Runs as its own process so that a test can place it in a network namespace.
"""

from __future__ import annotations

import json
import sys
import threading
import time
from typing import Any

import zenoh
from wheelchair_perception.plumbing.bus import close_session, zenoh_config
from wheelchair_perception.plumbing.children import install_stop_handlers
from wheelchair_perception.schemas import keys
from wheelchair_perception.schemas.detections import DetectionSet
from wheelchair_perception.schemas.wire import decode


def main() -> int:
    endpoint, out_path = sys.argv[1], sys.argv[2]
    robot = sys.argv[3] if len(sys.argv) > 3 else keys.DEFAULT_ROBOT
    zenoh.init_log_from_env_or("error")
    out = open(out_path, "a", buffering=1)  # noqa: SIM115 - closed at exit
    lock = threading.Lock()

    def write(rec: dict[str, Any]) -> None:
        with lock:
            out.write(json.dumps(rec) + "\n")

    def on_det(sample: Any) -> None:
        ds = decode(bytes(sample.payload.to_bytes()), DetectionSet)
        write(
            {
                "k": "det",
                "seq": ds.seq,
                "stamp": ds.stamp_ns,
                "latency_ms": (time.time_ns() - ds.stamp_ns) / 1e6,
                "dets": [[d.label, d.id] for d in ds.detections],
            }
        )

    def on_shard(sample: Any) -> None:
        ds = decode(bytes(sample.payload.to_bytes()), DetectionSet)
        write({"k": "shard", "m": str(sample.key_expr).rsplit("/", 1)[-1], "seq": ds.seq})

    def on_member(sample: Any) -> None:
        write(
            {
                "k": "member",
                "m": str(sample.key_expr).rsplit("/", 1)[-1],
                "put": sample.kind == zenoh.SampleKind.PUT,
            }
        )

    session = zenoh.open(zenoh_config(listen=[endpoint]))
    subs = [
        session.declare_subscriber(keys.detections(robot), on_det),
        session.declare_subscriber(keys.shard(robot), on_shard),
        session.liveliness().declare_subscriber(keys.member(robot), on_member, history=True),
    ]
    done = threading.Event()
    install_stop_handlers(done)
    write({"k": "ready"})
    done.wait()
    close_session(session, subs)
    out.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
