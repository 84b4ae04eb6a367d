"""DashboardState: the newest message of every stream, bounded histories, bad-message counts."""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TypeVar

from wheelchair_perception.plumbing.bus import MissCounter
from wheelchair_perception.plumbing.logs import BadInputLog
from wheelchair_perception.schemas.base import WireModel
from wheelchair_perception.schemas.control import ControllerStatus, VelocityCommand
from wheelchair_perception.schemas.detections import DetectionSet, Metrics
from wheelchair_perception.schemas.frames import RgbdFrame
from wheelchair_perception.schemas.wire import StampError, WireError, check_stamp, decode

from . import views
from .config import DashboardConfig

log = logging.getLogger(__name__)

M = TypeVar("M", bound=WireModel)

RECENT_ERRORS = 8
"""Bad messages remembered with their text (the counts cover all of them)."""

MAX_ERROR_TEXT = 240


class RateMeter:
    """Events per second over a sliding window, falling to 0 when the events stop.

    Args:
        window_s: window length, seconds.
        maxlen: events remembered at most (bounds memory at any rate).
    """

    def __init__(self, window_s: float = 2.0, maxlen: int = 256) -> None:
        self.window_s = window_s
        self._t: deque[float] = deque(maxlen=maxlen)

    def tick(self, t: float) -> None:
        """Record one event at monotonic time ``t``, seconds."""
        self._t.append(t)

    def rate_hz(self, now: float) -> float:
        """The event rate at monotonic time ``now``, Hz."""
        while self._t and self._t[0] < now - self.window_s:
            self._t.popleft()
        n = len(self._t)
        if n < 2:
            return 0.0
        span = self._t[-1] - self._t[0]
        mean_gap = span / (n - 1)
        silence = now - self._t[-1]
        if silence > mean_gap:
            # The stream slowed or stopped: count the current silence as a gap in progress.
            span += silence - mean_gap
        return (n - 1) / span if span > 0 else 0.0


@dataclass
class ComponentState:
    """What the dashboard knows about one component (a process of the system)."""

    name: str
    touched: float
    alive: bool | None = None
    alive_since: float | None = None
    metrics: Metrics | None = None
    metrics_t: float | None = None
    stage_names: list[str] = field(default_factory=list)
    # (t, fps_in, fps_out, lat_p50, lat_p95, queue_depth, cpu_percent, rss_mb, stages_p50)
    history: deque[tuple[Any, ...]] = field(default_factory=deque)


@dataclass(frozen=True)
class EncodedImage:
    """A frame image as served: bytes plus the frame it came from."""

    data: bytes
    seq: int
    rev: int
    stamp_ns: int
    encoded_at: float
    content_type: str = "image/jpeg"


class DashboardState:
    """Thread-safe state fed from Zenoh callbacks and read by HTTP threads.

    Every ``on_*`` method takes a raw payload, decodes it (counting a bad one instead of
    raising) and keeps only what the page needs: the newest frame, detection set, controller
    status and velocity command, and per component the newest metrics plus a fixed-size history.
    Nothing grows with uptime. Images are encoded lazily, when a page asks, at most once per
    new frame and at most ``update_hz`` times a second whatever the number of pages.

    Freshness (every ``age_s``, the health of components) is judged by this process's
    monotonic clock at receipt, never by the senders' stamps: a sender whose clock is wrong
    cannot make correct messages look old. A message stamped more than
    ``config.future_tolerance_s`` ahead of this host's wall clock is refused and counted as
    bad input (kind ``<source>.future_stamp``).

    Args:
        config: the dashboard's settings.
        clock: monotonic clock, seconds (tests pass their own).
        wall_ns: wall clock, UNIX epoch ns, that stamps are checked against (tests pass their
            own).
    """

    def __init__(
        self,
        config: DashboardConfig | None = None,
        *,
        clock: Callable[[], float] = time.monotonic,
        wall_ns: Callable[[], int] = time.time_ns,
    ) -> None:
        self.config = config or DashboardConfig()
        self._clock = clock
        self._wall_ns = wall_ns
        self.bad_input = BadInputLog(log, interval_s=self.config.bad_input_log_interval_s)
        self.misses = MissCounter(log)  # samples the advanced subscriptions missed
        self._t0 = clock()
        self._lock = threading.Lock()
        self._frame: RgbdFrame | None = None
        self._frame_rev = 0
        self._frame_t: float | None = None
        self._frame_rate = RateMeter()
        self._dets: DetectionSet | None = None
        self._dets_t: float | None = None
        self._dets_rate = RateMeter()
        self._dets_count = 0
        self._dets_e2e_ms: float | None = None
        self._status: ControllerStatus | None = None
        self._status_t: float | None = None
        self._vel: VelocityCommand | None = None
        self._vel_t: float | None = None
        self._components: dict[str, ComponentState] = {}
        self._components_dropped = 0
        self._history_rev = 0
        self._errors: Counter[str] = Counter()
        self._recent_errors: deque[tuple[float, str, str]] = deque(maxlen=RECENT_ERRORS)
        self._received: Counter[str] = Counter()
        self._encode_locks = {"color": threading.Lock(), "depth": threading.Lock()}
        self._encoded: dict[str, EncodedImage] = {}
        self.encodes: Counter[str] = Counter()
        self._encode_ms: dict[str, float] = {}
        self._snapshot_cache: tuple[float, bytes] | None = None
        self._history_cache: tuple[int, bytes] | None = None
        self.clients = 0

    # ---------------------------------------------------------------- ingestion (any thread)

    def count_error(self, source: str, message: str) -> None:
        """Count one bad message (or failed step) of kind ``source``, keeping its text.

        The page shows the counts by kind and the last few texts; the log gets one line per
        kind per ``bad_input_log_interval_s`` (`BadInputLog`), so a flood never floods the
        journal.
        """
        text = message[:MAX_ERROR_TEXT]
        with self._lock:
            self._errors[source] += 1
            self._recent_errors.append((self._clock(), source, text))
        self.bad_input.report(source, text)

    def _decode(self, payload: bytes, cls: type[M], source: str) -> M | None:
        try:
            msg = decode(payload, cls)
            stamp = getattr(msg, "stamp_ns", None)
            if stamp is not None:
                check_stamp(
                    stamp,
                    now_ns=self._wall_ns(),
                    future_tolerance_s=self.config.future_tolerance_s,
                    schema=cls.__name__,
                )
            return msg
        except StampError as exc:
            self.count_error(f"{source}.future_stamp", str(exc))
            return None
        except WireError as exc:
            self.count_error(source, str(exc))
            return None

    def on_frame(self, payload: bytes) -> None:
        """An RgbdFrame payload: keep it if valid, replacing the previous one (latest only)."""
        frame = self._decode(payload, RgbdFrame, "camera_rgbd")
        now = self._clock()
        with self._lock:
            self._received["camera_rgbd"] += 1
            if frame is None:
                return
            self._frame = frame
            self._frame_rev += 1
            self._frame_t = now
            self._frame_rate.tick(now)

    def on_detections(self, payload: bytes) -> None:
        """A DetectionSet payload."""
        dets = self._decode(payload, DetectionSet, "detections")
        now, wall_ns = self._clock(), self._wall_ns()
        with self._lock:
            self._received["detections"] += 1
            if dets is None:
                return
            self._dets = dets
            self._dets_t = now
            self._dets_rate.tick(now)
            self._dets_count += 1
            # Capture to arrival here; across hosts it includes their clock offset.
            self._dets_e2e_ms = (wall_ns - dets.stamp_ns) / 1e6 if dets.stamp_ns else None

    def on_controller_status(self, payload: bytes) -> None:
        """A ControllerStatus payload."""
        status = self._decode(payload, ControllerStatus, "controller_status")
        with self._lock:
            self._received["controller_status"] += 1
            if status is not None:
                self._status, self._status_t = status, self._clock()

    def on_velocity(self, payload: bytes) -> None:
        """A VelocityCommand payload."""
        vel = self._decode(payload, VelocityCommand, "cmd_vel")
        with self._lock:
            self._received["cmd_vel"] += 1
            if vel is not None:
                self._vel, self._vel_t = vel, self._clock()

    def on_metrics(self, payload: bytes) -> None:
        """A Metrics payload of any component: newest kept, one history point appended."""
        m = self._decode(payload, Metrics, "metrics")
        now = self._clock()
        with self._lock:
            self._received["metrics"] += 1
            if m is None:
                return
            comp = self._component(m.component, now)
            if comp is None:
                return
            comp.metrics, comp.metrics_t = m, now
            for name in m.stages:
                if name not in comp.stage_names and len(comp.stage_names) < self.config.max_stages:
                    comp.stage_names.append(name)
            stages = tuple(m.stages[s].p50_ms if s in m.stages else None for s in comp.stage_names)
            lat = m.latency_ms
            comp.history.append(
                (
                    now,
                    m.fps_in,
                    m.fps_out,
                    None if lat is None else lat.p50_ms,
                    None if lat is None else lat.p95_ms,
                    m.queue_depth,
                    m.cpu_percent,
                    m.rss_mb,
                    stages,
                )
            )
            self._history_rev += 1

    def on_liveliness(self, token: str, alive: bool) -> None:
        """A liveliness token appeared (``alive``) or went away; ``token`` is its name."""
        name = self.config.aliases.get(token, token)
        now = self._clock()
        with self._lock:
            self._received["liveliness"] += 1
            comp = self._component(name, now)
            if comp is None:
                return
            if comp.alive is not alive:
                comp.alive_since = now
            comp.alive = alive
        log.info("event=liveliness component=%s alive=%s", name, alive)

    def _component(self, name: str, now: float) -> ComponentState | None:
        comp = self._components.get(name)
        if comp is None:
            if len(self._components) >= self.config.max_components:
                # Make room by forgetting the longest-silent component that is not alive.
                gone = [c for c in self._components.values() if c.alive is not True]
                if not gone:
                    self._components_dropped += 1
                    return None
                oldest = min(gone, key=lambda c: c.touched)
                del self._components[oldest.name]
                self._history_rev += 1
            comp = ComponentState(
                name=name, touched=now, history=deque(maxlen=self.config.history_len)
            )
            self._components[name] = comp
        comp.touched = now
        return comp

    def page_opened(self) -> int:
        """Count one more page on the event stream; returns how many are open."""
        with self._lock:
            self.clients += 1
            return self.clients

    def page_closed(self) -> int:
        """Count one page fewer; returns how many are open."""
        with self._lock:
            self.clients -= 1
            return self.clients

    # ------------------------------------------------------------------- reads (any thread)

    @property
    def frame_rev(self) -> int:
        """How many valid frames arrived so far."""
        with self._lock:
            return self._frame_rev

    @property
    def history_rev(self) -> int:
        """Changes whenever a metrics history changes."""
        with self._lock:
            return self._history_rev

    def latest_frame(self) -> RgbdFrame | None:
        """The newest valid frame, or None."""
        with self._lock:
            return self._frame

    def component_names(self) -> list[str]:
        """Names of the tracked components."""
        with self._lock:
            return list(self._components)

    def history_lengths(self) -> dict[str, int]:
        """Points held per component history (bounded by ``history_len``)."""
        with self._lock:
            return {n: len(c.history) for n, c in self._components.items()}

    def image(self, kind: str) -> EncodedImage | None:
        """The newest frame's ``"color"`` or ``"depth"`` image as JPEG, encoded on demand.

        A cached image is returned when no new frame arrived, or when the last encoding is
        younger than one update interval: encoding never follows the camera's frame rate.

        Raises:
            KeyError: unknown ``kind``.
        """
        lock = self._encode_locks[kind]
        with lock:
            with self._lock:
                frame, rev = self._frame, self._frame_rev
            if frame is None:
                return None
            cached = self._encoded.get(kind)
            now = self._clock()
            if cached is not None and (
                cached.rev == rev or now - cached.encoded_at < self.config.frame_interval_s * 0.9
            ):
                return cached
            t0 = time.perf_counter()
            try:
                if kind == "color":
                    data = views.encode_color_jpeg(frame, self.config.jpeg_quality)
                else:
                    data = views.encode_depth_jpeg(
                        frame, self.config.depth_max_m, self.config.jpeg_quality
                    )
            except Exception as exc:  # cv2.error is not a ValueError
                self.count_error("encode", f"{kind}: {exc}")
                return cached
            ms = (time.perf_counter() - t0) * 1e3
            prev = self._encode_ms.get(kind)
            self._encode_ms[kind] = ms if prev is None else 0.9 * prev + 0.1 * ms
            self.encodes[kind] += 1
            img = EncodedImage(data, frame.seq, rev, frame.stamp_ns, now)
            self._encoded[kind] = img
            return img

    def snapshot(self) -> dict[str, Any]:
        """Everything the page shows except the histories, as JSON-ready data."""
        now = self._clock()
        wall = self._wall_ns() / 1e9
        cfg = self.config
        with self._lock:
            frame, frame_t, frame_rev = self._frame, self._frame_t, self._frame_rev
            dets, dets_t = self._dets, self._dets_t
            comps = [(c, c.metrics, c.metrics_t, c.alive) for c in self._components.values()]
            status, status_t, vel, vel_t = self._status, self._status_t, self._vel, self._vel_t
            errors = dict(self._errors)
            recent = list(self._recent_errors)
            received = dict(self._received)
            frame_hz = self._frame_rate.rate_hz(now)
            dets_hz = self._dets_rate.rate_hz(now)
            dets_count, e2e = self._dets_count, self._dets_e2e_ms
            history_rev, dropped = self._history_rev, self._components_dropped

        mount = None if frame is None else frame.mount
        c2b = views.camera_to_base(mount)
        out: dict[str, Any] = {
            "now": round(now, 3),
            "wall": round(wall, 3),
            "robot": cfg.robot,
            "history_rev": history_rev,
            "depth_max_m": cfg.depth_max_m,
        }
        out["frame"] = {
            "rev": frame_rev,
            "seq": None if frame is None else frame.seq,
            "stamp_ns": None if frame is None else frame.stamp_ns,
            "age_s": _age(now, frame_t),
            "rx_hz": round(frame_hz, 2),
            "width": None if frame is None else frame.intrinsics.width,
            "height": None if frame is None else frame.intrinsics.height,
        }
        out["camera"] = views.camera_view(None if frame is None else frame.intrinsics, mount)
        rows = [] if dets is None else [views.detection_row(d, c2b) for d in dets.detections]
        pipeline_ms = None
        if dets is not None and dets.published_ns and dets.stamp_ns:
            pipeline_ms = views.num((dets.published_ns - dets.stamp_ns) / 1e6, 1)
        out["detections"] = {
            "seq": None if dets is None else dets.seq,
            "age_s": _age(now, dets_t),
            "rx_hz": round(dets_hz, 2),
            "count": dets_count,
            "pipeline_ms": pipeline_ms,
            "e2e_ms": views.num(e2e, 1),
            "timings_ms": {}
            if dets is None
            else {k: views.num(v, 2) for k, v in list(dets.timings_ms.items())[:32]},
            "items": rows,
        }
        out["components"] = [
            self._component_view(c, m, mt, alive, now) for c, m, mt, alive in comps
        ]
        out["components"].sort(key=lambda c: c["name"])
        out["controller"] = _controller_view(status, status_t, vel, vel_t, now)
        recent_view = [
            {"source": s, "message": msg, "age_s": round(now - t, 1)} for t, s, msg in recent
        ]
        out["errors"] = {
            "total": sum(errors.values()),
            "by_source": errors,
            "recent": recent_view[::-1],
            "components_dropped": dropped,
        }
        out["samples_missed"] = {"total": self.misses.total, "by_key": self.misses.by_key()}
        out["received"] = received
        out["server"] = {
            "uptime_s": round(now - self._t0, 1),
            "rss_mb": _rss_mb(),
            "clients": self.clients,
            "encodes": dict(self.encodes),
            "encode_ms": {k: round(v, 2) for k, v in self._encode_ms.items()},
        }
        return out

    def _component_view(
        self, c: ComponentState, m: Metrics | None, mt: float | None, alive: bool | None, now: float
    ) -> dict[str, Any]:
        age = _age(now, mt)
        level, reason = views.health(
            alive, age, fresh_s=self.config.metrics_fresh_s, dead_s=self.config.metrics_dead_s
        )
        view: dict[str, Any] = {
            "name": c.name,
            "alive": alive,
            "alive_for_s": _age(now, c.alive_since),
            "metrics_age_s": age,
            "health": level,
            "reason": reason,
        }
        if m is not None:
            view.update(
                fps_in=views.num(m.fps_in, 2),
                fps_out=views.num(m.fps_out, 2),
                dropped=m.dropped,
                stale=m.stale,
                queue_depth=m.queue_depth,
                latency_p50_ms=None if m.latency_ms is None else views.num(m.latency_ms.p50_ms, 1),
                latency_p95_ms=None if m.latency_ms is None else views.num(m.latency_ms.p95_ms, 1),
                rss_mb=views.num(m.rss_mb, 1),
                cpu_percent=views.num(m.cpu_percent, 1),
                uptime_s=views.num(m.uptime_s, 0),
                errors=sum(m.errors.values()),
            )
        return view

    def snapshot_json(self) -> bytes:
        """`snapshot` as compact JSON, shared by all pages within half an update interval."""
        now = self._clock()
        cached = self._snapshot_cache
        if cached is not None and now - cached[0] < self.config.frame_interval_s / 2:
            return cached[1]
        data = json.dumps(self.snapshot(), separators=(",", ":"), allow_nan=False).encode()
        self._snapshot_cache = (now, data)
        return data

    def history(self) -> dict[str, Any]:
        """Per component: the metric histories as column arrays, with time in monotonic s."""
        with self._lock:
            comps = [
                (c.name, list(c.stage_names), list(c.history)) for c in self._components.values()
            ]
            rev = self._history_rev
        out: dict[str, Any] = {}
        for name, stage_names, points in comps:
            if not points:
                continue
            cols = list(zip(*[p[:8] for p in points], strict=True))
            stages = {
                s: [views.num(p[8][i], 2) if i < len(p[8]) else None for p in points]
                for i, s in enumerate(stage_names)
            }
            out[name] = {
                "t": [round(t, 2) for t in cols[0]],
                "fps_in": [views.num(v, 2) for v in cols[1]],
                "fps_out": [views.num(v, 2) for v in cols[2]],
                "latency_p50_ms": [views.num(v, 1) for v in cols[3]],
                "latency_p95_ms": [views.num(v, 1) for v in cols[4]],
                "queue_depth": list(cols[5]),
                "cpu_percent": [views.num(v, 1) for v in cols[6]],
                "rss_mb": [views.num(v, 1) for v in cols[7]],
                "stages_p50_ms": stages,
            }
        return {"now": round(self._clock(), 3), "rev": rev, "components": out}

    def history_json(self) -> bytes:
        """`history` as compact JSON, rebuilt only when a history changed."""
        rev = self.history_rev
        cached = self._history_cache
        if cached is not None and cached[0] == rev:
            return cached[1]
        data = json.dumps(self.history(), separators=(",", ":"), allow_nan=False).encode()
        self._history_cache = (rev, data)
        return data


def _age(now: float, t: float | None) -> float | None:
    return None if t is None else round(now - t, 3)


def _controller_view(
    status: ControllerStatus | None,
    status_t: float | None,
    vel: VelocityCommand | None,
    vel_t: float | None,
    now: float,
) -> dict[str, Any]:
    out: dict[str, Any] = {"status": None, "velocity": None}
    if status is not None:
        out["status"] = {
            "mode": status.mode.value,
            "message": status.message,
            "refused": status.refused,
            "target_id": status.target_id,
            "target_label": status.target_label,
            "safety": views.num(status.safety),
            "comfort": views.num(status.comfort),
            "obedience": views.num(status.obedience),
            "user_weight": views.num(status.user_weight),
            "stale_inputs": list(status.stale_inputs),
            "samples_missed": status.samples_missed,
            "age_s": _age(now, status_t),
        }
    if vel is not None:
        out["velocity"] = {
            "v_mps": views.num(vel.v_mps),
            "omega_radps": views.num(vel.omega_radps),
            "mode": vel.mode.value,
            "user_weight": views.num(vel.user_weight),
            "age_s": _age(now, vel_t),
        }
    return out


_PAGE = os.sysconf("SC_PAGE_SIZE") if hasattr(os, "sysconf") else 4096


def _rss_mb() -> float | None:
    """This process's resident memory, MiB (Linux /proc; None elsewhere)."""
    try:
        with open("/proc/self/statm") as f:
            return round(int(f.read().split()[1]) * _PAGE / 2**20, 1)
    except (OSError, ValueError, IndexError):
        return None
