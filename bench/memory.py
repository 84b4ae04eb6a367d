"""``perception bench memory``: what each process of ``perception serve`` holds, by library.

Starts ``perception serve`` (the 10-class bench model by default) with a 30 Hz replay of the
room tour, lets it settle, then reads every process of the daemon's tree: RSS, PSS and USS
(``/proc/PID/smaps_rollup``) and, from ``/proc/PID/smaps``, PSS summed by what is mapped
(numpy, OpenCV, Open3D, scikit-learn/SciPy, Zenoh, Python, the model's files, anonymous
memory). ``--pid`` measures an already running daemon instead. Prints a table, writes
``DIR/memory.json``.
"""

from __future__ import annotations

import json
import logging
import signal
import time
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

#: Mapped-path fragments → library group (first match wins; order matters: open3d bundles
#: its own libs, cv2 its own).
GROUPS: tuple[tuple[str, str], ...] = (
    ("open3d", "open3d"),
    ("/cv2/", "cv2"),
    ("opencv", "cv2"),
    ("/sklearn/", "sklearn"),
    ("scikit_learn", "sklearn"),
    ("/scipy", "scipy"),
    ("/numpy", "numpy"),
    ("zenoh", "zenoh"),
    ("pydantic", "pydantic"),
    ("libpython", "python"),
    ("/bin/python", "python"),
    ("/lib/python3", "python"),
)


def group_of(path: str, model_dir: str | None = None) -> str:
    """The library group of one mapping's path (``anon`` for memory no file backs)."""
    if model_dir and path.startswith(model_dir):
        return "model files"
    if (
        not path
        or path.startswith("[")
        or path.startswith("/dev/zero")
        or path.startswith("/memfd")
    ):
        return "anon"  # heap, stacks, anonymous mmaps (numpy arrays, FLANN indices)
    for frag, name in GROUPS:
        if frag in path:
            return name
    return "other files"


def smaps_by_group(pid: int, model_dir: str | None = None) -> dict[str, dict[str, float]]:
    """PSS, RSS and USS (private) of process ``pid`` by library group, MiB, from smaps."""
    out: dict[str, dict[str, float]] = {}
    cur = "anon"
    with open(f"/proc/{pid}/smaps") as fh:
        for line in fh:
            head = line.split(None, 1)[0]
            if not head.endswith(":"):  # a mapping line: "addr perms offset dev inode [path]"
                parts = line.split(None, 5)
                cur = group_of(parts[5].strip() if len(parts) > 5 else "", model_dir)
                continue
            key = head[:-1]
            if key not in ("Rss", "Pss", "Private_Clean", "Private_Dirty"):
                continue
            kb = float(line.split()[1])
            g = out.setdefault(cur, {"rss_mb": 0.0, "pss_mb": 0.0, "uss_mb": 0.0})
            if key == "Rss":
                g["rss_mb"] += kb / 1024
            elif key == "Pss":
                g["pss_mb"] += kb / 1024
            else:
                g["uss_mb"] += kb / 1024
    return out


def _rollup(pid: int) -> dict[str, float]:
    vals: dict[str, float] = {}
    with open(f"/proc/{pid}/smaps_rollup") as fh:
        for line in fh:
            parts = line.split()
            if len(parts) >= 3 and parts[0].endswith(":"):
                vals[parts[0][:-1]] = float(parts[1]) / 1024
    return {
        "rss_mb": vals.get("Rss", 0.0),
        "pss_mb": vals.get("Pss", 0.0),
        "uss_mb": vals.get("Private_Clean", 0.0) + vals.get("Private_Dirty", 0.0),
    }


def _cmd(p: Any) -> str:
    try:
        return " ".join(p.cmdline())
    except Exception:  # gone, or not ours to read
        return ""


def _walk(root: Any) -> list[tuple[Any, str]]:
    """Every process under ``root`` with its role, from where it sits in the tree.

    A process forked from a forkserver inherits the server's command line, so roles come from
    the structure: what a forkserver forks is a worker (the parent's server) or a 3D helper (a
    worker's server); any other child with a forkserver command line is a forkserver; other
    children are workers (of the parent) or 3D helpers (of a worker), as with ``spawn``.
    """
    import psutil

    out: list[tuple[Any, str]] = [(root, "parent")]
    todo = [(root, "parent")]
    while todo:
        p, role = todo.pop(0)
        try:
            kids = p.children()
        except psutil.Error:
            continue
        for c in kids:
            cmd = _cmd(c)
            if role.startswith("forkserver"):
                kind = "worker" if role == "forkserver (parent)" else "3D helper"
            elif "resource_tracker" in cmd:
                kind = "resource tracker"
            elif "forkserver" in cmd:
                kind = "forkserver (parent)" if role == "parent" else "forkserver (worker)"
            else:
                kind = "worker" if role == "parent" else "3D helper"
            out.append((c, kind))
            todo.append((c, kind))
    return out


def measure_tree(pid: int, model_dir: str | None = None) -> dict[str, Any]:
    """Every process under ``pid`` (itself included): totals and by library group, MiB."""
    import psutil

    rows = []
    for p, role in _walk(psutil.Process(pid)):
        try:
            row = {"pid": p.pid, "role": role, **_rollup(p.pid)}
            row["by_group"] = smaps_by_group(p.pid, model_dir)
        except (OSError, psutil.Error):  # it ended while read
            continue
        rows.append(row)
    groups: dict[str, float] = {}
    for r in rows:
        for g, v in r["by_group"].items():
            groups[g] = groups.get(g, 0.0) + v["pss_mb"]
    return {
        "processes": rows,
        "rss_sum_mb": sum(r["rss_mb"] for r in rows),
        "pss_sum_mb": sum(r["pss_mb"] for r in rows),
        "uss_sum_mb": sum(r["uss_mb"] for r in rows),
        "pss_by_group_mb": dict(sorted(groups.items(), key=lambda kv: -kv[1])),
    }


def table(m: dict[str, Any]) -> str:
    """The measurement as text: one row per process, then PSS by library over all of them."""
    groups = list(m["pss_by_group_mb"])
    lines = [
        f"{'process':<22}{'pid':>8}{'RSS':>8}{'PSS':>8}{'USS':>8}  PSS by library (MiB)",
    ]
    for r in m["processes"]:
        by = ", ".join(
            f"{g} {r['by_group'][g]['pss_mb']:.0f}"
            for g in groups
            if g in r["by_group"] and r["by_group"][g]["pss_mb"] >= 1
        )
        lines.append(
            f"{r['role']:<22}{r['pid']:>8}{r['rss_mb']:>8.0f}{r['pss_mb']:>8.0f}"
            f"{r['uss_mb']:>8.0f}  {by}"
        )
    lines.append(
        f"{'all':<22}{'':>8}{m['rss_sum_mb']:>8.0f}{m['pss_sum_mb']:>8.0f}{m['uss_sum_mb']:>8.0f}"
    )
    lines.append(
        "PSS by library, all processes: "
        + ", ".join(f"{g} {v:.0f}" for g, v in m["pss_by_group_mb"].items())
    )
    return "\n".join(lines)


def _start_daemon(
    model: Path, recording: Path, workers: int, rate_hz: float, metrics: list[Any]
) -> tuple[Any, Any, Any]:
    """``perception serve`` and a replay into it; returns once every worker is alive.

    Returns (serve, capture, session): the session keeps receiving the daemon's Metrics into
    ``metrics`` (the figures say whether frames flowed while memory was read).
    """
    import subprocess

    import zenoh
    from wheelchair_perception.plumbing.bus import zenoh_config
    from wheelchair_perception.plumbing.children import perception_argv, stop_child
    from wheelchair_perception.schemas import keys

    from .demo import free_port

    hub = f"tcp/127.0.0.1:{free_port()}"
    serve_ep = f"tcp/127.0.0.1:{free_port()}"
    session = zenoh.open(zenoh_config(listen=[hub]))
    from wheelchair_perception.schemas.detections import Metrics
    from wheelchair_perception.schemas.wire import decode

    session.declare_subscriber(
        keys.metrics(),
        lambda s: metrics.append(decode(bytes(s.payload.to_bytes()), Metrics)),
    )
    common = ["--log-level", "WARNING"]
    serve = subprocess.Popen(
        perception_argv(
            "serve",
            "--model",
            str(model),
            "--workers",
            str(workers),
            "--connect",
            hub,
            "--listen",
            serve_ep,
            *common,
        )
    )
    ok = False
    try:
        deadline = time.monotonic() + 180
        want = {f"serve-worker-{i}" for i in range(workers)}
        while time.monotonic() < deadline and serve.poll() is None:
            names = {
                str(r.ok.key_expr).rsplit("/", 1)[-1]
                for r in session.liveliness().get(keys.alive(), timeout=0.5)
                if r.ok
            }
            if want <= names:
                break
        else:
            raise RuntimeError("perception serve did not become ready within 180 s")
        ok = True
    finally:
        if not ok:
            session.close()
            stop_child(serve, signals=(signal.SIGINT,), timeout_s=20)
    capture = subprocess.Popen(
        perception_argv(
            "capture",
            "replay",
            str(recording),
            "--rate",
            str(rate_hz),
            "--loop",
            "--preload",
            "--connect",
            serve_ep,
            *common,
        )
    )
    return serve, capture, session


def main(argv: list[str] | None = None) -> int:
    """Measure the daemon's memory; prints the table, writes DIR/memory.json."""
    from wheelchair_perception.plumbing.children import stop_child
    from wheelchair_perception.plumbing.cliopts import CommandParser, add_log_arg
    from wheelchair_perception.plumbing.logs import setup_logging

    ap = CommandParser(prog="perception bench memory", description=__doc__)
    ap.add_argument("--out", type=Path, required=True, help="output directory")
    ap.add_argument("--pid", type=int, help="measure this running daemon (else start one)")
    ap.add_argument("--model", type=Path, help="2D model (default: the 10-class bench model)")
    ap.add_argument("--classes", type=int, default=10, help="bench model's class count")
    ap.add_argument("--recording", type=Path, help="default: the bench room tour (cached)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--rate", type=float, default=30.0, help="replay rate, Hz")
    ap.add_argument("--settle", type=float, default=20.0, help="seconds of frames before reading")
    ap.add_argument("--samples", type=int, default=3, help="readings, 2 s apart (the last kept)")
    ap.add_argument("--label", default="", help="a name for this run in the JSON")
    add_log_arg(ap, daemon=False)
    args = ap.parse_args(argv)
    setup_logging(args.log_level)
    if args.pid is not None and not Path(f"/proc/{args.pid}").is_dir():
        ap.error(f"--pid {args.pid}: no such process")
    args.out.mkdir(parents=True, exist_ok=True)
    serve = capture = session = None
    metrics: list[Any] = []
    model = args.model
    if args.pid is None:
        from .models import bench_model
        from .pipeline import bench_recording

        model = model or bench_model(args.classes)
        recording = args.recording or bench_recording()
        serve, capture, session = _start_daemon(model, recording, args.workers, args.rate, metrics)
    pid = args.pid if args.pid is not None else serve.pid  # type: ignore[union-attr]
    try:
        if serve is not None:
            time.sleep(args.settle)
            if serve.poll() is not None:
                raise RuntimeError("perception serve exited while settling")
        runs = []
        for i in range(max(1, args.samples)):
            if i:
                time.sleep(2.0)
            runs.append(measure_tree(pid, str(model.resolve()) if model else None))
        seen = list(metrics)  # before the capture stops (its last Metrics say 0 fps)
    finally:
        if capture is not None:
            stop_child(capture, signals=(signal.SIGINT,), timeout_s=15)
        if serve is not None:
            stop_child(serve, signals=(signal.SIGINT,), timeout_s=20)
        if session is not None:
            session.close()
    m = runs[-1]
    m["label"] = args.label
    m["model"] = str(model) if model else None
    m["pss_sum_samples_mb"] = [r["pss_sum_mb"] for r in runs]
    m["rss_sum_samples_mb"] = [r["rss_sum_mb"] for r in runs]
    if seen:  # the daemon's own figures at the last reading: frames did flow
        last = seen[-1]
        m["daemon"] = {
            "fps_in": last.fps_in,
            "fps_out": last.fps_out,
            "frames_out": last.frames_out,
        }
    (args.out / "memory.json").write_text(json.dumps(m, indent=2))
    print(table(m))
    if "daemon" in m:
        d = m["daemon"]
        print(f"daemon: {d['fps_in']:.1f} fps in, {d['fps_out']:.1f} out, {d['frames_out']} frames")
    return 0
