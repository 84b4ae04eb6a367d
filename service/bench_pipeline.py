"""``perception bench pipeline``: stage costs, the thesis baseline, and the service end to end."""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import signal
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from schemas import keys
from schemas.detections import DetectionSet, Metrics
from schemas.wire import decode

log = logging.getLogger(__name__)

# The thesis's 3D stage as written (§5.4.1) through Open3D, with the radius filter the GUIDE
# measured as the thesis baseline (16 neighbours in 5 cm: 50 in 50 cm costs seconds a frame).
THESIS_LOCATE: dict[str, Any] = {
    "extraction": {
        "method": "open3d",
        "passthrough_max_m": 4.0,
        "selection": "largest",
        "nb_points": 16,
        "radius": 0.05,
    }
}
STAGE_ORDER = (
    "2d.features",
    "2d.quantization",
    "2d.svm",
    "2d.matching",
    "2d.homography",
    "3d.prepare",
    "3d.objects",
    "total",
)


def _single_thread() -> None:
    import cv2
    from threadpoolctl import threadpool_limits

    cv2.setNumThreads(1)
    threadpool_limits(1)
    try:
        import open3d as o3d

        o3d.utility.set_max_threads(1)
    except Exception:
        pass


def stage_costs(
    model: Path, recording: Path, frames: int, locate: dict[str, Any] | None = None, every: int = 1
) -> dict[str, Any]:
    """Per-stage time of the pure pipeline, one frame at a time, one thread."""
    from tqdm import tqdm

    from drivers.replay import ReplaySource
    from service.pipeline import Pipeline, PipelineConfig

    pipeline = Pipeline.from_model(model, PipelineConfig(locate=locate or {}))
    per_stage: dict[str, list[float]] = {}
    n_objects: list[int] = []
    wall: list[float] = []
    with ReplaySource(recording, realtime=False) as src:
        all_frames = [f for i, f in zip(range(frames * every), src, strict=False) if i % every == 0]
    for f in tqdm(all_frames, desc="pipeline stages", leave=False):
        t = time.perf_counter()
        ds = pipeline.process(f)
        wall.append((time.perf_counter() - t) * 1e3)
        n_objects.append(len(ds.detections))
        for k, v in ds.timings_ms.items():
            per_stage.setdefault(k, []).append(v)
    table = {
        k: {
            "mean_ms": float(np.mean(v)),
            "p50_ms": float(np.percentile(v, 50)),
            "p95_ms": float(np.percentile(v, 95)),
        }
        for k, v in per_stage.items()
    }
    return {
        "frames": len(wall),
        "objects_per_frame": float(np.mean(n_objects)),
        "frame_ms": {
            "mean": float(np.mean(wall)),
            "p50": float(np.percentile(wall, 50)),
            "p95": float(np.percentile(wall, 95)),
        },
        "fps_one_core": 1000.0 / float(np.mean(wall)),
        "stages": table,
    }


def end_to_end(
    model: Path, recording: Path, duration_s: float, rate_hz: float | None, workers: int
) -> dict[str, Any]:
    """Replay → ``perception serve`` → this process's subscriber, all real processes."""
    import subprocess
    import sys

    import zenoh

    from service.bus import zenoh_config
    from service.demo import free_port

    hub = f"tcp/127.0.0.1:{free_port()}"
    session = zenoh.open(zenoh_config(listen=[hub]))
    lat: list[float] = []
    metrics: list[Metrics] = []
    lock = threading.Lock()

    def on_sets(sample: Any) -> None:
        ds = decode(bytes(sample.payload.to_bytes()), DetectionSet)
        with lock:
            lat.append((time.time_ns() - ds.stamp_ns) / 1e6)

    def on_metrics(sample: Any) -> None:
        with lock:
            metrics.append(decode(bytes(sample.payload.to_bytes()), Metrics))

    subs = [
        session.declare_subscriber(keys.detections(), on_sets),
        session.declare_subscriber(keys.metrics(), on_metrics),
    ]
    exe = [sys.executable, "-m", "service.cli"]
    common = ["--connect", hub, "--log-level", "WARNING"]
    serve = subprocess.Popen(
        [
            *exe,
            "serve",
            "--model",
            str(model),
            "--workers",
            str(workers),
            "--max-age-ms",
            "1000",
            *common,
        ]
    )
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            names = {
                str(r.ok.key_expr).rsplit("/", 1)[-1]
                for r in session.liveliness().get(keys.alive(), timeout=0.5)
                if r.ok
            }
            if {f"serve-worker-{i}" for i in range(workers)} <= names:
                break
        rate = ["--rate", str(rate_hz)] if rate_hz else ["--fast"]
        capture = subprocess.Popen(
            [*exe, "capture", "replay", str(recording), *rate, "--loop", *common]
        )
        time.sleep(3.0)  # warm-up: first frames, caches
        with lock:
            lat.clear()
            m0 = metrics[-1] if metrics else None
        cpu0 = _cpu_seconds(serve.pid)
        t0 = time.monotonic()
        rss_peak = 0.0
        while time.monotonic() - t0 < duration_s:
            time.sleep(1.0)
            rss_peak = max(rss_peak, _rss_mb(serve.pid))
        elapsed = time.monotonic() - t0
        cpu = (_cpu_seconds(serve.pid) - cpu0) / elapsed * 100.0
        with lock:
            m1 = metrics[-1] if metrics else None
            latency = list(lat)
        capture.send_signal(signal.SIGINT)
        capture.wait(timeout=15)
    finally:
        serve.send_signal(signal.SIGINT)
        try:
            serve.wait(timeout=20)
        except subprocess.TimeoutExpired:
            serve.kill()
        for s in subs:
            s.undeclare()
        session.close()
    if m0 is None or m1 is None:
        raise RuntimeError("the service published no metrics")
    frames_in = m1.frames_in - m0.frames_in
    frames_out = m1.frames_out - m0.frames_out
    arr = np.asarray(latency or [np.nan])
    return {
        "rate_hz": rate_hz,
        "workers": workers,
        "duration_s": elapsed,
        "fps_in": frames_in / elapsed,
        "fps_out": frames_out / elapsed,
        "dropped": m1.dropped - m0.dropped,
        "stale": m1.stale - m0.stale,
        "latency_ms": {
            "p50": float(np.nanpercentile(arr, 50)),
            "p95": float(np.nanpercentile(arr, 95)),
            "p99": float(np.nanpercentile(arr, 99)),
        },
        "cpu_percent": cpu,
        "rss_mb_peak": rss_peak,
        "errors": m1.errors,
        "service_stages": {k: v.model_dump() for k, v in sorted(m1.stages.items())},
    }


def _procs(pid: int) -> list[Any]:
    import psutil

    try:
        p = psutil.Process(pid)
        return [p, *p.children(recursive=True)]
    except psutil.NoSuchProcess:
        return []


def _cpu_seconds(pid: int) -> float:
    total = 0.0
    for p in _procs(pid):
        try:
            t = p.cpu_times()
            total += t.user + t.system
        except Exception:
            pass
    return total


def _rss_mb(pid: int) -> float:
    total = 0.0
    for p in _procs(pid):
        with contextlib.suppress(Exception):
            total += p.memory_info().rss / 2**20
    return total


def plot(results: dict[str, Any], out: Path) -> None:
    """A stage bar chart: where one frame's time goes, ours vs the thesis baseline."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 4))
    names = [s for s in STAGE_ORDER if s != "total"]
    for row, key in enumerate(("thesis_baseline", "ours")):
        stages = results[key]["stages"]
        left = 0.0
        for i, s in enumerate(names):
            w = stages.get(s, {}).get("mean_ms", 0.0)
            ax.barh(row, w, left=left, color=plt.cm.tab10(i), label=s if row == 0 else None)
            left += w
    ax.set_yticks([0, 1], ["thesis baseline", "ours"])
    ax.set_xlabel("mean time per frame, ms (one core)")
    ax.legend(ncol=4, fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.2))
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    """Run the pipeline benchmark; writes DIR/pipeline.json and DIR/pipeline_stages.png."""
    from service.bus import add_log_arg, setup_logging

    ap = argparse.ArgumentParser(prog="perception bench pipeline", description=__doc__)
    ap.add_argument("--out", type=Path, required=True, help="output directory")
    ap.add_argument("--model", type=Path, help="2D model (default: the demo's)")
    ap.add_argument("--recording", type=Path, help="recording (default: the demo's room tour)")
    ap.add_argument("--frames", type=int, default=60, help="frames for the stage costs")
    ap.add_argument("--duration", type=float, default=60.0, help="seconds per end-to-end run")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--quick", action="store_true", help="a bounded smoke version")
    add_log_arg(ap)
    args = ap.parse_args(argv)
    setup_logging(args.log_level)
    from service.demo import demo_model, demo_recording

    model = args.model or demo_model()
    recording = args.recording or demo_recording()
    frames, duration = (6, 4.0) if args.quick else (args.frames, args.duration)
    args.out.mkdir(parents=True, exist_ok=True)
    _single_thread()
    every = max(1, 300 // max(frames, 1)) if args.recording is None else 1
    results: dict[str, Any] = {"machine": _machine()}
    print("stage costs (ours) …", flush=True)
    results["ours"] = stage_costs(model, recording, frames, every=every)
    print("stage costs (thesis baseline: Open3D 3D path, thesis parameters) …", flush=True)
    results["thesis_baseline"] = stage_costs(model, recording, frames, THESIS_LOCATE, every=every)
    print("end to end at 30 Hz …", flush=True)
    results["e2e_30hz"] = end_to_end(model, recording, duration, 30.0, args.workers)
    print("end to end, as fast as possible …", flush=True)
    results["e2e_fast"] = end_to_end(model, recording, duration, None, args.workers)
    base_fps = results["thesis_baseline"]["fps_one_core"]
    results["capacity_ratio_vs_thesis"] = results["e2e_fast"]["fps_out"] / base_fps
    (args.out / "pipeline.json").write_text(json.dumps(results, indent=2))
    plot(results, args.out / "pipeline_stages.png")
    print(report(results))
    return 0


def _machine() -> dict[str, Any]:
    import os
    import platform

    return {
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "load_avg_1m": os.getloadavg()[0],
    }


def report(r: dict[str, Any]) -> str:
    """The figures as a Markdown table."""
    lines = [
        "| stage | ours mean ms | ours p95 ms | thesis baseline mean ms |",
        "|---|---|---|---|",
    ]
    for s in STAGE_ORDER:
        a = r["ours"]["stages"].get(s)
        b = r["thesis_baseline"]["stages"].get(s)
        if a is None or b is None:
            continue
        lines.append(f"| {s} | {a['mean_ms']:.1f} | {a['p95_ms']:.1f} | {b['mean_ms']:.1f} |")
    e, f = r["e2e_30hz"], r["e2e_fast"]
    lines += [
        "",
        "| end to end | fps in | fps out | dropped | p50 ms | p95 ms | p99 ms | CPU % | RSS MB |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, x in (("30 Hz replay", e), ("as fast as possible", f)):
        lines.append(
            f"| {name} | {x['fps_in']:.1f} | {x['fps_out']:.1f} | {x['dropped']} | "
            f"{x['latency_ms']['p50']:.0f} | {x['latency_ms']['p95']:.0f} | "
            f"{x['latency_ms']['p99']:.0f} | {x['cpu_percent']:.0f} | "
            f"{x['rss_mb_peak']:.0f} |"
        )
    lines.append(
        f"\ncapacity vs the sequential thesis baseline: "
        f"{r['capacity_ratio_vs_thesis']:.1f}× (load average at start "
        f"{r['machine']['load_avg_1m']:.1f})"
    )
    return "\n".join(lines)
