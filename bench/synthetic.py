"""Time the synthetic renderer per stage: `python -m bench.synthetic [--threads N]`."""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path
from typing import Any

import numpy as np
from wheelchair_perception.plumbing.logs import setup_logging

log = logging.getLogger(__name__)


def bench(
    scene: str = "room",
    path: str = "room_tour",
    frames: int = 30,
    threads: int = 1,
    adaptive: bool = True,
    noise: bool = True,
) -> dict[str, Any]:
    """Render `frames` frames and summarize the per-stage times.

    Args:
        scene: build_scene name.
        path: camera_path name.
        frames: frames to render (after one warm-up frame).
        threads: Open3D ray-casting threads (0 = all cores).
        adaptive: adaptive ray casting (False: one ray per pixel).
        noise: apply the Kinect noise model.

    Returns:
        {"config": …, "wall_ms": {stage: {"median", "p90"}}, "cpu_ms_per_frame": …}.
    """
    from wheelchair_perception.drivers.synthetic.noise import KinectNoise
    from wheelchair_perception.drivers.synthetic.paths import camera_path
    from wheelchair_perception.drivers.synthetic.render import Renderer
    from wheelchair_perception.drivers.synthetic.scene import build_scene

    sc = build_scene(scene)
    r = Renderer(sc, threads=threads, adaptive=adaptive, noise=KinectNoise() if noise else None)
    poses = camera_path(path, frames, scene=sc)
    r.render(poses[0])
    rows = []
    cpu0 = time.process_time()
    for i, p in enumerate(poses):
        r.render(p, frame_index=i)
        rows.append(dict(r.timings_ms))
    cpu = (time.process_time() - cpu0) / len(poses) * 1e3
    stages = {
        k: {
            "median": float(np.median([x[k] for x in rows])),
            "p90": float(np.percentile([x[k] for x in rows], 90)),
        }
        for k in rows[0]
    }
    return {
        "config": {
            "scene": scene,
            "path": path,
            "frames": frames,
            "threads": threads,
            "adaptive": adaptive,
            "noise": noise,
            "size": [r.intrinsics.width, r.intrinsics.height],
        },
        "wall_ms": stages,
        "cpu_ms_per_frame": cpu,
    }


def main(argv: list[str] | None = None) -> int:
    """Print a stage table (and write JSON with --out)."""
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--scene", default="room")
    p.add_argument("--path", default="room_tour")
    p.add_argument("--frames", type=int, default=30)
    p.add_argument("--threads", type=int, default=1, help="Open3D threads (0 = all)")
    p.add_argument("--full-cast", action="store_true", help="one ray per pixel")
    p.add_argument("--no-noise", action="store_true")
    p.add_argument("--out", help="write the result as JSON here")
    p.add_argument("--log-level", default="WARNING")
    args = p.parse_args(argv)
    setup_logging(args.log_level, fmt=logging.BASIC_FORMAT)
    res = bench(
        args.scene,
        args.path,
        args.frames,
        args.threads,
        adaptive=not args.full_cast,
        noise=not args.no_noise,
    )
    print(json.dumps(res["config"]))
    print(f"{'stage':14s} {'median ms':>10s} {'p90 ms':>8s}")
    for k, v in res["wall_ms"].items():
        print(f"{k:14s} {v['median']:10.1f} {v['p90']:8.1f}")
    print(f"cpu per frame  {res['cpu_ms_per_frame']:10.1f}")
    if args.out:
        Path(args.out).write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
