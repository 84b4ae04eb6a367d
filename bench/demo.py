"""``perception demo``: a synthetic chair drives toward a door and a desk; watch what it sees."""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import defaultdict
from pathlib import Path
from typing import Any, TextIO

import numpy as np
from wheelchair_perception.plumbing.bus import close_session, decode_sample, zenoh_config
from wheelchair_perception.plumbing.children import perception_argv, stop_children
from wheelchair_perception.plumbing.cliopts import CommandParser, add_log_arg
from wheelchair_perception.plumbing.logs import setup_logging
from wheelchair_perception.schemas import keys
from wheelchair_perception.schemas.detections import Detection, DetectionSet, Metrics

log = logging.getLogger(__name__)

DEMO_LABELS = ("door", "desk", "bed", "cabinet", "box")
MODEL_RECIPE = {"views": "synthetic-v1", "labels": DEMO_LABELS, "descriptor": "sift"}


def cache_dir() -> Path:
    """Where trained demo models are kept (``$XDG_CACHE_HOME/wheelchair-perception``)."""
    base = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache"))
    return base / "wheelchair-perception"


def recipe_digest(recipe: dict[str, Any]) -> str:
    """The short hash of a model recipe that names its cached model and views."""
    return hashlib.sha256(json.dumps(recipe, sort_keys=True).encode()).hexdigest()[:12]


def train_views(views: Path, out: Path, descriptor: str) -> int:
    """``perception train VIEWS --out OUT --descriptor D``; its exit status."""
    from wheelchair_perception.service.cli2d import train_main

    return train_main([str(views), "--out", str(out), "--descriptor", descriptor])


def demo_model(progress: bool = True) -> Path:
    """The demo's 2D model, trained from the synthetic training views on first use."""
    digest = recipe_digest(MODEL_RECIPE)
    model_dir = cache_dir() / "models" / f"synthetic-{digest}"
    if (model_dir / "manifest.json").exists():
        return model_dir
    from wheelchair_perception.drivers.synthetic import write_training_views

    views = cache_dir() / "views" / f"synthetic-{digest}"
    if not views.exists():
        print(f"rendering training views into {views} …", flush=True)
        write_training_views(views, labels=DEMO_LABELS)
    print(f"training the 2D model (first use only) into {model_dir} …", flush=True)
    model_dir.parent.mkdir(parents=True, exist_ok=True)
    rc = train_views(views, model_dir, str(MODEL_RECIPE["descriptor"]))
    if rc != 0:
        raise SystemExit(f"training the demo model failed (exit {rc})")
    return model_dir


def demo_recording(frames: int = 300) -> Path:
    """The room tour rendered once (with Kinect noise) and cached as a TUM recording.

    Rendering costs about a core at 30 Hz; replaying the cached frames leaves both cores to
    the service, which is what the demo measures.
    """
    out = cache_dir() / "recordings" / f"room_tour-{frames}-seed0"
    if (out / "rgb.txt").exists():
        return out
    from tqdm import tqdm
    from wheelchair_perception.clients.tools.record import RecordingWriter
    from wheelchair_perception.drivers.synthetic import Renderer, build_scene, camera_path

    out.parent.mkdir(parents=True, exist_ok=True)
    renderer = Renderer(build_scene("room"), seed=0)
    writer = RecordingWriter(out)
    t0 = time.time_ns()
    poses = camera_path("room_tour", frames)
    for i, pose in enumerate(tqdm(poses, desc="rendering the room tour (first use only)")):
        writer.add_frame(renderer.render(pose, frame_index=i).frame(i, t0 + i * 33_333_333))
    return writer.close()


def free_port() -> int:
    """A free TCP port on loopback."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class ConsoleView:
    """Prints what the service publishes, and keeps the figures for the summary."""

    def __init__(self, every: int = 15) -> None:
        self.every = every
        self.lock = threading.Lock()
        self.sets = 0
        self.last_seq = -1
        self.out_of_order = 0
        self.latency_ms: list[float] = []
        self.by_label: dict[str, list[Detection]] = defaultdict(list)
        self.metrics: Metrics | None = None
        self.bad = 0

    def on_detections(self, sample: Any) -> None:
        ds = decode_sample(sample, DetectionSet)
        if ds is None:
            self.bad += 1
            return
        with self.lock:
            self.sets += 1
            if ds.seq <= self.last_seq:
                self.out_of_order += 1
            self.last_seq = ds.seq
            self.latency_ms.append((ds.published_ns - ds.stamp_ns) / 1e6)
            for d in ds.detections:
                self.by_label[d.label].append(d)
            if self.sets % self.every == 1:
                self._print(ds)

    def on_metrics(self, sample: Any) -> None:
        m = decode_sample(sample, Metrics)
        if m is None:
            self.bad += 1
        else:
            self.metrics = m

    def _print(self, ds: DetectionSet) -> None:
        from wheelchair_perception.clients.tools.common import summarize

        print(f"[{time.strftime('%H:%M:%S')}] {summarize(ds)}", flush=True)


def _ground_truth_sizes() -> dict[str, tuple[float, float, float]]:
    from wheelchair_perception.drivers.synthetic import build_scene

    scene = build_scene("room")
    out: dict[str, tuple[float, float, float]] = {}
    for obj in scene.objects:
        length, width, height = (float(v) for v in obj.box.size_lwh)
        out[obj.label] = (length, width, height)
    return out


def summary(view: ConsoleView, duration_s: float) -> str:
    """The end-of-demo report: rates, drops, latency, and sizes beside the ground truth."""
    m = view.metrics
    lat = np.asarray(view.latency_ms) if view.latency_ms else np.asarray([np.nan])
    lines = [
        "",
        "=== demo summary ===",
        f"detection sets received: {view.sets} in {duration_s:.1f} s "
        f"({view.sets / max(duration_s, 1e-9):.1f} per s), out of order: {view.out_of_order}",
        f"capture-to-detection latency: p50 {np.nanpercentile(lat, 50):.0f} ms, "
        f"p95 {np.nanpercentile(lat, 95):.0f} ms",
    ]
    if m is not None:
        lines.append(
            f"service: frames in {m.frames_in}, out {m.frames_out}, dropped {m.dropped}, "
            f"stale {m.stale}, errors {m.errors or 0}, RSS {m.rss_mb:.0f} MB"
        )
    try:
        gt = _ground_truth_sizes()
    except Exception as exc:  # the summary must not fail on the comparison
        log.warning("event=gt_unavailable error=%r", str(exc))
        gt = {}
    lines.append("")
    lines.append(
        f"{'label':<8} {'frames':>6}  {'median size l×w×h (m)':<24} {'truth':<18} "
        f"{'median dist':>11}"
    )
    for label in sorted(set(view.by_label) | set(gt)):
        dets = view.by_label.get(label, [])
        boxed = [d for d in dets if d.size_m is not None]
        if boxed:
            med = np.median(np.asarray([d.size_m for d in boxed]), axis=0)
            dist = np.median([d.distance_m for d in boxed if d.distance_m is not None] or [np.nan])
            size = "{:.2f} × {:.2f} × {:.2f}".format(*med)
            dist_s = f"{dist:.2f} m"
        else:
            size, dist_s = "—", "—"
        truth = "{:.2f} × {:.2f} × {:.2f}".format(*gt[label]) if label in gt else "—"
        lines.append(f"{label:<8} {len(dets):>6}  {size:<24} {truth:<18} {dist_s:>11}")
    extra = [d for d in view.by_label.get("door", []) if d.door is not None]
    if extra:
        w = np.median([d.door.opening_width_m for d in extra if d.door is not None])
        closed = sum(1 for d in extra if d.door is not None and d.door.closed) / len(extra)
        lines.append(f"door opening (median): {w:.2f} m, reported closed in {closed:.0%} of frames")
    desks = [d for d in view.by_label.get("desk", []) if d.desk is not None]
    if desks:
        kh = np.median([d.desk.knee_height_m for d in desks if d.desk is not None])
        kw = np.median([d.desk.knee_width_m for d in desks if d.desk is not None])
        dock = sum(1 for d in desks if d.desk is not None and d.desk.dockable) / len(desks)
        lines.append(
            f"desk knee clearance (median): {kw:.2f} m wide × {kh:.2f} m high, "
            f"dockable in {dock:.0%} of frames"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Run capture + service + console view for ``--duration`` seconds (Ctrl-C stops)."""
    ap = CommandParser(
        prog="perception demo",
        description=__doc__,
        epilog="Output: the live detections, then a summary, on stdout; with --json the live "
        'lines go to stderr and stdout holds one JSON document {"sets", "duration_s", '
        '"out_of_order", "latency_ms_p50", "latency_ms_p95", "metrics", "labels"}.',
    )
    ap.add_argument("--duration", type=float, default=30.0, help="seconds")
    ap.add_argument("--rate", type=float, default=30.0, help="capture rate, Hz")
    ap.add_argument("--workers", type=int, default=2, help="service worker processes")
    ap.add_argument("--model", type=Path, help="2D model (default: trained on first use)")
    ap.add_argument(
        "--json",
        action="store_true",
        help="machine-readable: the summary figures as one JSON document on stdout",
    )
    add_log_arg(ap, daemon=False)
    args = ap.parse_args(argv)
    setup_logging(args.log_level)
    if not args.json:
        return _run(args, sys.stdout)
    out = sys.stdout
    with contextlib.redirect_stdout(sys.stderr):  # stdout: the JSON document only
        return _run(args, out)


def _run(args: argparse.Namespace, out: TextIO) -> int:
    """The demo; ``out`` receives the summary (text, or JSON with ``--json``)."""
    import zenoh

    model = args.model or demo_model()
    recording = demo_recording()
    port = free_port()
    hub = f"tcp/127.0.0.1:{port}"
    # Frames go capture → serve directly (serve listens on its own endpoint): this process
    # receives only what a subscriber receives, and routes no frames.
    serve_ep = f"tcp/127.0.0.1:{free_port()}"
    common = ["--log-level", "WARNING"]
    procs = [
        subprocess.Popen(
            perception_argv(
                "serve",
                "--model",
                str(model),
                "--workers",
                str(args.workers),
                "--connect",
                hub,
                "--listen",
                serve_ep,
                *common,
            )
        ),
    ]
    zenoh.init_log_from_env_or("error")
    session = zenoh.open(zenoh_config(listen=[hub]))
    view = ConsoleView()
    subs = [
        session.declare_subscriber(keys.detections(), view.on_detections),
        session.declare_subscriber(keys.metrics(), view.on_metrics),
    ]
    # Wait for the service's liveliness before starting the camera, so the first frames count.
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        tokens = [
            str(r.ok.key_expr)
            for r in session.liveliness().get(keys.alive(), timeout=0.5)
            if r.ok is not None
        ]
        if any(t.rsplit("/", 1)[-1].startswith("serve-worker-") for t in tokens):
            break
        if procs[0].poll() is not None:
            print("perception serve exited early", file=sys.stderr)
            return 1
        time.sleep(0.3)
    # --preload: the recording is decoded once (about 4 s), so the capture then costs what a
    # camera driver costs instead of 12 ms of PNG decoding a frame.
    capture = perception_argv(
        "capture", "replay", str(recording), "--rate", str(args.rate), "--loop"
    )
    procs.append(subprocess.Popen([*capture, "--preload", "--connect", serve_ep, *common]))
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and view.sets == 0 and procs[-1].poll() is None:
        time.sleep(0.2)  # the clock starts with the first DetectionSet
    print(
        f"demo running for {args.duration:.0f} s (Ctrl-C to stop); the service publishes on "
        f"{keys.detections()}. Watch it live: `perception dashboard --connect {hub}` then "
        "open http://localhost:8080",
        flush=True,
    )
    t0 = time.monotonic()
    try:
        while time.monotonic() - t0 < args.duration:
            if any(p.poll() is not None for p in procs):
                print("a demo process exited early", file=sys.stderr)
                break
            time.sleep(0.2)
    except KeyboardInterrupt:
        pass
    elapsed = time.monotonic() - t0
    # The capture first: serve then sees no new frames while it shuts down.
    stop_children(reversed(procs), signals=(signal.SIGINT,), timeout_s=10, kill_timeout_s=0)
    close_session(session, subs)
    if not args.json:
        print(summary(view, elapsed), file=out)
    else:
        print(
            json.dumps(
                {
                    "sets": view.sets,
                    "duration_s": elapsed,
                    "out_of_order": view.out_of_order,
                    "latency_ms_p50": float(np.percentile(view.latency_ms, 50))
                    if view.latency_ms
                    else None,
                    "latency_ms_p95": float(np.percentile(view.latency_ms, 95))
                    if view.latency_ms
                    else None,
                    "metrics": view.metrics.model_dump(mode="json") if view.metrics else None,
                    "labels": {k: len(v) for k, v in view.by_label.items()},
                },
                indent=2,
            ),
            file=out,
        )
    return 0
