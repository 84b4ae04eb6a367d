"""``perception bench pipeline``: stage costs, the thesis baseline, and the service end to end."""

from __future__ import annotations

import contextlib
import itertools
import json
import logging
import os
import signal
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
from wheelchair_perception.plumbing.children import perception_argv, stop_child
from wheelchair_perception.schemas import keys
from wheelchair_perception.schemas.detections import DetectionSet, Metrics
from wheelchair_perception.schemas.wire import decode

from .pipeline_report import (
    _machine,
    _public,
    _without_raw,
    plot,
    plot_latency,
    report,
    targets,
)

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


def _time_frame(
    process: Any,
    frame: Any,
    wall: list[float],
    n_objects: list[int],
    per_stage: dict[str, list[float]],
) -> None:
    """Process one frame; append its wall time (ms), object count and stage timings."""
    t = time.perf_counter()
    ds = process(frame)
    wall.append((time.perf_counter() - t) * 1e3)
    n_objects.append(len(ds.detections))
    for k, v in ds.timings_ms.items():
        per_stage.setdefault(k, []).append(v)


def stage_costs(
    model: Path, recording: Path, frames: int, locate: dict[str, Any] | None = None, every: int = 1
) -> dict[str, Any]:
    """Per-stage time of the pure pipeline, one frame at a time, one thread."""
    from tqdm import tqdm
    from wheelchair_perception.drivers.replay import ReplaySource
    from wheelchair_perception.service.pipeline import Pipeline, PipelineConfig

    pipeline = Pipeline.from_model(model, PipelineConfig(locate=locate or {}))
    per_stage: dict[str, list[float]] = {}
    n_objects: list[int] = []
    wall: list[float] = []
    with ReplaySource(recording, realtime=False) as src:
        all_frames = [f for i, f in zip(range(frames * every), src, strict=False) if i % every == 0]
    for f in tqdm(all_frames, desc="pipeline stages", leave=False):
        _time_frame(pipeline.process, f, wall, n_objects, per_stage)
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
    model: Path,
    recording: Path,
    duration_s: float,
    rate_hz: float | None,
    workers: int,
    mode: str = "auto",
    warmup_s: float = 3.0,
    serve_config: Path | None = None,
) -> dict[str, Any]:
    """Replay → ``perception serve`` → this process's subscriber, all real processes.

    The subscriber keeps every DetectionSet of the measured window (for the accuracy check)
    and the latency capture → reception; RSS of the service (all its processes) is sampled
    every second.
    """
    import subprocess

    import zenoh
    from wheelchair_perception.plumbing.bus import zenoh_config

    from .demo import free_port

    # Frames go capture → serve directly (serve listens on its own endpoint); this process
    # only receives what a subscriber receives, so it routes no frames.
    hub = f"tcp/127.0.0.1:{free_port()}"
    serve_ep = f"tcp/127.0.0.1:{free_port()}"
    session = zenoh.open(zenoh_config(listen=[hub]))
    lat: list[float] = []
    sets: list[DetectionSet] = []
    metrics: list[Metrics] = []
    lock = threading.Lock()

    def on_sets(sample: Any) -> None:
        ds = decode(bytes(sample.payload.to_bytes()), DetectionSet)
        now = time.time_ns()
        with lock:
            lat.append((now - ds.stamp_ns) / 1e6)
            sets.append(ds)

    def on_metrics(sample: Any) -> None:
        with lock:
            metrics.append(decode(bytes(sample.payload.to_bytes()), Metrics))

    subs = [
        session.declare_subscriber(keys.detections(), on_sets),
        session.declare_subscriber(keys.metrics(), on_metrics),
    ]
    common = ["--log-level", "WARNING"]
    serve = subprocess.Popen(
        perception_argv(
            "serve",
            "--model",
            str(model),
            "--workers",
            str(workers),
            "--pipeline-mode",
            mode,
            *(["--config", str(serve_config)] if serve_config else []),
            "--max-age-ms",
            "1000",
            "--connect",
            hub,
            "--listen",
            serve_ep,
            *common,
        )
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
            perception_argv(
                "capture",
                "replay",
                str(recording),
                *rate,
                "--loop",
                "--preload",  # decoded once: the capture then costs what a camera driver does
                "--connect",
                serve_ep,
                *common,
            )
        )
        first = time.monotonic() + 180
        while time.monotonic() < first and not sets and capture.poll() is None:
            time.sleep(0.2)  # preloading the recording (about 12 ms a frame)
        if not sets:
            raise RuntimeError("no DetectionSet arrived: the capture or the service failed")
        time.sleep(warmup_s)  # warm-up: first frames, first recognitions, caches
        with lock:
            lat.clear()
            sets.clear()
            m0 = metrics[-1] if metrics else None
        cpu0 = _cpu_seconds(serve.pid)
        cap0 = _cpu_seconds(capture.pid)
        per0 = _cpu_by_process(serve.pid)
        t0 = time.monotonic()
        rss: list[float] = []
        pss: list[float] = []
        while time.monotonic() - t0 < duration_s:
            time.sleep(1.0)
            r, q = _memory_mb(serve.pid)
            rss.append(r)
            pss.append(q)
        elapsed = time.monotonic() - t0
        cpu = (_cpu_seconds(serve.pid) - cpu0) / elapsed * 100.0
        cpu_capture = (_cpu_seconds(capture.pid) - cap0) / elapsed * 100.0
        per1 = _cpu_by_process(serve.pid)
        cpu_by = {name: (per1[name] - per0.get(name, 0.0)) / elapsed * 100.0 for name in per1}
        with lock:
            m1 = metrics[-1] if metrics else None
            latency = list(lat)
            window = list(sets)
        if stop_child(capture, signals=(signal.SIGINT,), timeout_s=15, kill=False) is None:
            raise RuntimeError("the capture did not exit within 15 s of SIGINT")
    finally:
        stop_child(serve, signals=(signal.SIGINT,), timeout_s=20, kill_timeout_s=0)
        for sub in subs:
            sub.undeclare()
        session.close()
    if m0 is None or m1 is None:
        raise RuntimeError("the service published no metrics")
    frames_in = m1.frames_in - m0.frames_in
    frames_out = m1.frames_out - m0.frames_out
    arr = np.asarray(latency or [np.nan])
    seqs = [ds.seq for ds in window]
    n_obj = np.bincount([min(len(ds.detections), 4) for ds in window], minlength=5)
    k = max(1, len(rss) // 6)
    return {
        "rate_hz": rate_hz,
        "workers": workers,
        "mode": mode,
        "duration_s": elapsed,
        "fps_in": frames_in / elapsed,
        "fps_out": frames_out / elapsed,
        "dropped": m1.dropped - m0.dropped,
        "stale": m1.stale - m0.stale,
        "received_sets": len(window),
        "seq_gaps": int(sum(1 for a, b in itertools.pairwise(seqs) if b != a + 1)),
        "out_of_order": int(sum(1 for a, b in itertools.pairwise(seqs) if b <= a)),
        "latency_ms": {
            "p50": float(np.nanpercentile(arr, 50)),
            "p95": float(np.nanpercentile(arr, 95)),
            "p99": float(np.nanpercentile(arr, 99)),
            "max": float(np.nanmax(arr)),
        },
        "detections_per_frame": {str(i): int(c) for i, c in enumerate(n_obj) if c},
        "cpu_percent": cpu,
        "cpu_percent_capture": cpu_capture,
        "cpu_percent_by_process": cpu_by,
        "rss_mb_peak": max(rss) if rss else float("nan"),
        "rss_mb_first": float(np.mean(rss[:k])) if rss else float("nan"),
        "rss_mb_last": float(np.mean(rss[-k:])) if rss else float("nan"),
        # PSS: each process's private memory plus its share of what it shares (the libraries
        # every worker maps): the sum is what the daemon uses; the RSS sum counts shared
        # pages once per process.
        "pss_mb_peak": max(pss) if pss else float("nan"),
        "pss_mb_first": float(np.mean(pss[:k])) if pss else float("nan"),
        "pss_mb_last": float(np.mean(pss[-k:])) if pss else float("nan"),
        "errors": m1.errors,
        "service_stages": {k: v.model_dump() for k, v in sorted(m1.stages.items())},
        "_sets": window,
        "_latency": latency,
    }


def tracked_stage_costs(
    model: Path, recording: Path, frames: int, recognize_every: int = 6
) -> dict[str, Any]:
    """Per-stage time of the tracked per-frame path, one core (recognition not timed).

    The recognition of frame k is handed over before frame k + recognize_every, as the
    recognizer process does in the service (there it runs on the other core).
    """
    from wheelchair_perception.drivers.replay import ReplaySource
    from wheelchair_perception.service.pipeline import Pipeline, TrackedPipeline

    pipeline = Pipeline.from_model(model)
    tracked = TrackedPipeline(Pipeline(None, pipeline.config))
    per_stage: dict[str, list[float]] = {}
    wall: list[float] = []
    n_objects: list[int] = []
    pending: list[tuple[int, tuple[int, list[Any]]]] = []
    with ReplaySource(recording, realtime=False) as src:
        for i, f in zip(range(frames), src, strict=False):
            while pending and pending[0][0] <= i:
                _, (seq, dets) = pending.pop(0)
                tracked.recognized(seq, dets)
            if i % recognize_every == 0:
                pending.append((i + recognize_every, (f.seq, pipeline.detect_2d(f, {}))))
            _time_frame(tracked.process, f, wall, n_objects, per_stage)
    skip = min(recognize_every, len(wall) - 1)  # before the first recognition: nothing
    return {
        "frames": len(wall) - skip,
        "recognize_every": recognize_every,
        "objects_per_frame": float(np.mean(n_objects[skip:])),
        "frame_ms": {
            "mean": float(np.mean(wall[skip:])),
            "p50": float(np.percentile(wall[skip:], 50)),
            "p95": float(np.percentile(wall[skip:], 95)),
        },
        "stages": {
            key: {
                "mean_ms": float(np.mean(v[skip:])),
                "p50_ms": float(np.percentile(v[skip:], 50)),
                "p95_ms": float(np.percentile(v[skip:], 95)),
            }
            for key, v in per_stage.items()
            if len(v) > skip
        },
    }


def slow_mode_sets(model: Path, recording: Path, seqs: list[int]) -> list[DetectionSet]:
    """The full pipeline on the given frames of a recording (the slow-mode reference)."""
    from tqdm import tqdm
    from wheelchair_perception.drivers.replay import ReplaySource
    from wheelchair_perception.service.pipeline import Pipeline

    pipeline = Pipeline.from_model(model)
    wanted = set(seqs)
    out: list[DetectionSet] = []
    with ReplaySource(recording, realtime=False) as src:
        frames = [f for i, f in zip(range(max(seqs) + 1), src, strict=False) if i in wanted]
    for f in tqdm(frames, desc="slow mode (full pipeline, every frame)", leave=False):
        out.append(pipeline.process(f))
    return out


def _room_recording(path: str, frames: int) -> Path:
    """A recording of scene `room` along camera path `path`, with ground truth
    (``groundtruth.json``), rendered once and cached."""
    from wheelchair_perception.drivers.synthetic import write_recording

    from .demo import cache_dir

    out = cache_dir() / "recordings" / f"bench-{path}-{frames}-seed0"
    if not (out / "groundtruth.json").exists():
        print(f"rendering the {path} recording into {out} (first use only) …", flush=True)
        write_recording(out, "room", path, seed=0, frames=frames, overwrite=True)
    return out


def bench_recording(frames: int = 900) -> Path:
    """The room tour with ground truth, rendered once and cached."""
    return _room_recording("room_tour", frames)


def look_around_recording(frames: int = 900) -> Path:
    """The chair looking left, ahead and right in turn in the room (objects entering the view
    again and again: time to first detection), rendered once and cached."""
    return _room_recording("look_around", frames)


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


def _cpu_by_process(pid: int) -> dict[str, float]:
    """CPU seconds of the service's parent, each worker (in spawn order) and their helpers."""
    out: dict[str, float] = {}
    procs = _procs(pid)
    if not procs:
        return out
    spawned = [p for p in procs[1:] if "spawn_main" in " ".join(_cmdline(p))]
    workers = sorted((p for p in spawned if p.ppid() == pid), key=lambda p: p.pid)
    named = [("serve", procs[0]), *((f"worker-{i}", w) for i, w in enumerate(workers))]
    for i, w in enumerate(workers):
        helpers = sorted((h for h in spawned if h.ppid() == w.pid), key=lambda p: p.pid)
        named += [(f"worker-{i}-helper-{j}", h) for j, h in enumerate(helpers)]
    for name, p in named:
        with contextlib.suppress(Exception):
            t = p.cpu_times()
            out[name] = t.user + t.system
    return out


def _cmdline(p: Any) -> list[str]:
    try:
        return list(p.cmdline())
    except Exception:
        return []


def _memory_mb(pid: int) -> tuple[float, float]:
    """RSS and PSS of a process and its descendants, summed, MiB (one smaps read each)."""
    rss = pss = 0.0
    for p in _procs(pid):
        with contextlib.suppress(Exception):
            m = p.memory_full_info()
            rss, pss = rss + m.rss / 2**20, pss + m.pss / 2**20
    return rss, pss


def accuracy(
    model: Path, recording: Path, window: list[DetectionSet], max_frames: int
) -> dict[str, Any] | None:
    """Slow mode (full pipeline on every frame) against the service's stream, same frames."""
    from .accuracy import compare, load_truth, score_stream

    if not (recording / "groundtruth.json").exists():
        return None
    truth, size = load_truth(recording)
    n = len(truth)
    by_frame: dict[int, list[DetectionSet]] = {}
    for ds in window:
        by_frame.setdefault(ds.seq % n, []).append(ds)
    frames = sorted(by_frame)
    step = max(1, len(frames) // max_frames)
    chosen = frames[::step][:max_frames]
    slow = slow_mode_sets(model, recording, chosen)
    fast = [ds for f in chosen for ds in by_frame[f]]
    s, f = score_stream(slow, truth, size), score_stream(fast, truth, size)
    diff = compare(s, f)
    for x in (s, f):
        x.pop("_per_match", None)
    return {"frames": len(chosen), "slow": s, "fast": f, "fast_minus_slow": diff}


def _first_detection(recording: Path, sets: list[DetectionSet]) -> dict[str, Any] | None:
    """Time to first detection of the objects entering the view in a 30 Hz window."""
    from .accuracy import first_detection_delays, load_truth

    if not (recording / "groundtruth.json").exists():
        return None
    truth, size = load_truth(recording)
    return first_detection_delays(sets, truth, 30.0, size=size)


def main(argv: list[str] | None = None) -> int:
    """Run the pipeline benchmark; writes DIR/pipeline.json and the PNG plots."""
    from wheelchair_perception.plumbing.cliopts import CommandParser, add_log_arg
    from wheelchair_perception.plumbing.logs import setup_logging

    from .models import bench_model

    ap = CommandParser(prog="perception bench pipeline", description=__doc__)
    ap.add_argument("--out", type=Path, required=True, help="output directory")
    ap.add_argument(
        "--model", type=Path, help="one 2D model for every run (default: 1, 5, 10 classes)"
    )
    ap.add_argument(
        "--recording",
        type=Path,
        help="recording (default: the room tour with ground truth, 900 frames, cached)",
    )
    ap.add_argument(
        "--look-recording",
        type=Path,
        help="recording for the time to first detection, with ground truth (default: the "
        "chair looking around the room, 900 frames, cached)",
    )
    ap.add_argument("--classes", default="1,5,10", help="class counts of the 30 Hz runs")
    ap.add_argument("--frames", type=int, default=60, help="frames for the stage costs")
    ap.add_argument("--duration", type=float, default=60.0, help="seconds per end-to-end run")
    ap.add_argument("--accuracy-frames", type=int, default=300, help="slow-mode frames")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument(
        "--pipeline-mode", default="auto", choices=("auto", "tracked", "full"), help="serve mode"
    )
    ap.add_argument(
        "--serve-config",
        type=Path,
        help="a `perception serve --config` file for the end-to-end runs (e.g. its "
        "pipeline's frame_features); the stage costs use the defaults",
    )
    ap.add_argument("--quick", action="store_true", help="a bounded smoke version")
    add_log_arg(ap, daemon=False)
    args = ap.parse_args(argv)
    setup_logging(args.log_level)

    counts = [int(c) for c in args.classes.split(",") if c.strip()]
    if args.quick:
        counts = counts[-1:]
    models = {str(n): args.model or bench_model(n) for n in counts}
    target = str(counts[-1])  # the largest class count: the figures the targets are about
    recording = args.recording or bench_recording()
    frames, duration = (6, 4.0) if args.quick else (args.frames, args.duration)
    acc_frames = 6 if args.quick else args.accuracy_frames
    args.out.mkdir(parents=True, exist_ok=True)
    _single_thread()
    results: dict[str, Any] = {"machine": _machine(), "classes": counts}
    print(f"stage costs (ours, full pipeline, {target} classes) …", flush=True)
    results["ours"] = stage_costs(models[target], recording, frames)
    print("stage costs (ours, tracked per-frame path) …", flush=True)
    results["tracked"] = tracked_stage_costs(models[target], recording, frames)
    print("stage costs (thesis baseline: Open3D 3D path, thesis parameters) …", flush=True)
    results["thesis_baseline"] = stage_costs(models[target], recording, frames, THESIS_LOCATE)
    results["e2e_30hz"] = {}
    windows: dict[str, list[DetectionSet]] = {}

    def e2e(model: Path, rec: Path, rate_hz: float | None) -> dict[str, Any]:
        return end_to_end(
            model, rec, duration, rate_hz, args.workers, args.pipeline_mode,
            serve_config=args.serve_config,
        )  # fmt: skip

    for n in counts:
        print(f"end to end at 30 Hz, {n} classes, {duration:.0f} s …", flush=True)
        run = e2e(models[str(n)], recording, 30.0)
        windows[str(n)] = run.pop("_sets")
        run["first_detection"] = _first_detection(recording, windows[str(n)])
        results["e2e_30hz"][str(n)] = run
    print(f"end to end, as fast as possible, {target} classes …", flush=True)
    fast = e2e(models[target], recording, None)
    results["e2e_fast"] = _without_raw(fast)
    print(f"time to first detection: looking around at 30 Hz, {target} classes …", flush=True)
    look = args.look_recording or look_around_recording(120 if args.quick else 900)
    seen = e2e(models[target], look, 30.0)
    results["first_detection"] = {
        "recording": str(look),
        "classes": int(target),
        **(_first_detection(look, seen.pop("_sets")) or {}),
        "run": _without_raw(seen),
    }
    base_fps = results["thesis_baseline"]["fps_one_core"]
    results["capacity_ratio_vs_thesis"] = results["e2e_fast"]["fps_out"] / base_fps
    print(f"accuracy: slow mode on up to {acc_frames} frames vs the 30 Hz stream …", flush=True)
    results["accuracy"] = {
        n: accuracy(models[n], recording, windows[n], acc_frames) for n in (target,)
    }
    results["machine"]["load_avg_at_end"] = list(os.getloadavg())
    results["targets"] = targets(results)
    (args.out / "pipeline.json").write_text(json.dumps(_public(results), indent=2))
    plot(results, args.out / "pipeline_stages.png")
    plot_latency(results, args.out / "pipeline_latency.png")
    print(report(results))
    return 0
