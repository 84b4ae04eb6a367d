"""Shared pieces of the command-line tools: argument parsing and one-line summaries."""

from __future__ import annotations

import argparse
import contextlib
import threading
from typing import Any

from wheelchair_perception.plumbing.cliopts import command_parser
from wheelchair_perception.schemas import keys
from wheelchair_perception.schemas.base import WireModel
from wheelchair_perception.schemas.control import ControllerStatus, UserCommand, VelocityCommand
from wheelchair_perception.schemas.detections import Detection, DetectionSet, Metrics
from wheelchair_perception.schemas.frames import RgbdFrame


def tool_parser(
    prog: str, description: str | None, *, daemon: bool = False, epilog: str | None = None
) -> argparse.ArgumentParser:
    """A parser with ``--robot``, the Zenoh options and ``--log-level``.

    Args:
        prog: ``perception <command>``.
        description: the command's description.
        daemon: a long-running process (``--log-level`` INFO) rather than a tool (WARNING).
        epilog: text after the options (the output shapes).
    """
    ap = command_parser(prog, description, daemon=daemon, zenoh=True, epilog=epilog)
    ap.add_argument("--robot", default=keys.DEFAULT_ROBOT, help="robot id")
    return ap


def _det(d: Detection) -> str:
    parts = [f"{d.label}#{d.id}", f"score={d.score:.2f}"]
    if d.source != "appearance":
        parts.append(f"source={d.source}")
    if d.size_m is not None:
        parts.append("size={:.2f}x{:.2f}x{:.2f}m".format(*d.size_m))
    if d.distance_m is not None:
        parts.append(f"dist={d.distance_m:.2f}m")
    if d.yaw_deg is not None:
        parts.append(f"yaw={d.yaw_deg:+.0f}°")
    if d.door is not None:
        if d.door.closed:
            verdict = "closed"
        elif d.door.passable:
            verdict = "passable"
        elif d.door.reason and d.door.reason != "too_narrow":
            verdict = f"not passable ({d.door.reason})"
        else:
            verdict = f"too narrow (needs {d.door.required_width_m:.2f}m)"
        state = "" if d.door.state == "unknown" else f" {d.door.state}"
        parts.append(f"door{state}={d.door.opening_width_m:.2f}m {verdict}")
    if d.desk is not None:
        verdict = "dockable" if d.desk.dockable else "not dockable"
        parts.append(
            f"knee={d.desk.knee_width_m:.2f}x{d.desk.knee_height_m:.2f}m "
            f"(needs {d.desk.required_width_m:.2f}x{d.desk.required_height_m:.2f}m) {verdict}"
        )
    if d.bed is not None:
        parts.append(f"bed free side={d.bed.free_side}")
    if d.reason:
        parts.append(f"no3d={d.reason}")
    return " ".join(parts)


def summarize(msg: WireModel) -> str:
    """One human line for any message."""
    if isinstance(msg, DetectionSet):
        lat = (msg.published_ns - msg.stamp_ns) / 1e6 if msg.published_ns else float("nan")
        body = "; ".join(_det(d) for d in msg.detections) or "(nothing)"
        return f"DetectionSet seq={msg.seq} latency={lat:.0f}ms {body}"
    if isinstance(msg, Detection):
        return f"Detection {_det(msg)}"
    if isinstance(msg, RgbdFrame):
        h, w = msg.depth_shape
        return f"RgbdFrame seq={msg.seq} {w}x{h} robot={msg.robot}"
    if isinstance(msg, Metrics):
        p95 = f" p95={msg.latency_ms.p95_ms:.0f}ms" if msg.latency_ms else ""
        return (
            f"Metrics {msg.component} in={msg.fps_in:.1f}fps out={msg.fps_out:.1f}fps "
            f"dropped={msg.dropped} stale={msg.stale}{p95} rss={msg.rss_mb:.0f}MB "
            f"errors={msg.errors}"
        )
    if isinstance(msg, VelocityCommand | UserCommand):
        return f"{type(msg).__name__} v={msg.v_mps:+.2f}m/s ω={msg.omega_radps:+.2f}rad/s"
    if isinstance(msg, ControllerStatus):
        return f"ControllerStatus mode={msg.mode.value} {msg.message}"
    return f"{type(msg).__name__} {msg.model_dump_json()[:200]}"


def wait_until_stopped(stop: threading.Event, duration_s: float | None) -> None:
    """Block until ``stop`` is set, Ctrl-C, or ``duration_s`` has passed."""
    with contextlib.suppress(KeyboardInterrupt):
        stop.wait(duration_s)


def payload_of(sample: Any) -> bytes:
    """Bytes of a sample's payload."""
    return bytes(sample.payload.to_bytes())
