"""The service loop of ``perception serve``: :class:`PerceptionService`."""

from __future__ import annotations

import asyncio
import contextlib
import functools
import json
import logging
import signal
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from wheelchair_perception.plumbing import bus
from wheelchair_perception.plumbing.children import stop_child
from wheelchair_perception.plumbing.logs import BadInputLog
from wheelchair_perception.plumbing.sdnotify import notify_ready, notify_stopping, watchdog_ping
from wheelchair_perception.schemas import keys
from wheelchair_perception.schemas.detections import Detection, DetectionSet, Metrics, StageStats
from wheelchair_perception.schemas.frames import RgbdFrame
from wheelchair_perception.schemas.wire import (
    StampError,
    WireError,
    check_stamp,
    decode,
    encode,
)

from ..tracking import Tracker
from .cluster import Cluster, peek_frame
from .config import ServeConfig
from .control import swap_and_control
from .handles import Role, WorkerHandle, worker_context
from .summary import RateSummary
from .workers import (
    JOB_FULL,
    JOB_RECOGNIZE,
    JOB_TRACK,
    TAG_READY,
    TAG_RECOGNIZED,
    TAG_RESULT,
    worker_main,
)

log = logging.getLogger(__name__)


@dataclass
class Pending:
    """A dispatched frame waiting to be published in order."""

    ticket: int
    seq: int
    stamp_ns: int
    result: DetectionSet | None = None
    done: bool = False


@dataclass
class Stats:
    """Counters and windows for the Metrics message."""

    frames_in: int = 0
    frames_out: int = 0
    stale: int = 0  # frames too old at dispatch, and results too old to publish
    stale_results: int = 0  # of which results
    refused_in: int = 0  # frames refused on arrival (never in the slot): still frames in
    errors: Counter[str] = field(default_factory=Counter)
    latency_ms: deque[float] = field(default_factory=lambda: deque(maxlen=600))
    stages: dict[str, deque[float]] = field(default_factory=dict)
    window_in: int = 0
    window_out: int = 0


def _stats(values: Any) -> StageStats:
    arr = np.asarray(list(values), dtype=np.float64)
    return StageStats(
        p50_ms=float(np.percentile(arr, 50)),
        p95_ms=float(np.percentile(arr, 95)),
        count=int(arr.size),
    )


# ----------------------------------------------------------------------------- the service


class PerceptionService:
    """The daemon: one bridge from Zenoh into the event loop, a pool, ordered publication."""

    def __init__(self, session: Any, config: ServeConfig) -> None:
        if config.model is None:
            raise ValueError("a model directory is required (--model)")
        self.session = session
        self.config = config
        self.robot = config.robot
        # A cluster member's tokens and Metrics carry its id: members never share a name.
        self.member_id = config.cluster.member_id if config.cluster.enabled else None
        self.component = (
            "perception" if self.member_id is None else keys.serve_component(self.member_id)
        )
        self.tracker = Tracker(config.tracker)
        self.stats = Stats()
        self.bad_input_log = BadInputLog(log, config.bad_input_log_s)
        self.workers: list[WorkerHandle] = []
        self.pending: deque[Pending] = deque()
        self._latest: dict[str, Detection] = {}
        self._ticket = 0
        self._last_seq = 0
        self._last_keyframe = 0.0
        self._ctx = worker_context()  # spawn (handles.py)
        self._stop = asyncio.Event()
        self._idle = asyncio.Event()
        self._t_start = time.monotonic()
        self._cpu_t = (time.process_time(), time.monotonic())
        self.fatal: str | None = None
        self.swap, self.control = swap_and_control(self)  # the folder watch, the reload key

    # -- workers -----------------------------------------------------------------------------

    def role_of(self, index: int) -> Role:
        """Worker 0 tracks and the others recognize (tracked mode); else all run everything."""
        if self.config.effective_mode == "full":
            return "full"
        return "track" if index == 0 else "recognize"

    def _spawn(self, index: int, model: str | None = None) -> WorkerHandle:
        model = model or str(self.config.model)  # a new model's candidate: its folder
        parent, child = self._ctx.Pipe(duplex=True)
        role = self.role_of(index)
        proc = self._ctx.Process(
            target=worker_main,
            name=f"perception-worker-{index}",
            # A daemonic process may not start children: the tracking worker starts its 3D
            # helper. Every worker ends when its pipe to this process closes, daemon or not.
            daemon=role != "track",
            args=(child, model, self.config.model_dump_json(), index, role),
        )
        proc.start()
        child.close()
        w = WorkerHandle(index=index, proc=proc, conn=parent, role=role)
        self._loop.add_reader(parent.fileno(), self._on_worker_readable, w)
        log.info("event=worker_start index=%d role=%s pid=%d", index, role, proc.pid)
        return w

    def _on_recognized(self, w: WorkerHandle, msg: bytes) -> None:
        """A recognizer's result: to the tracking worker (in the pipe's order), and stats."""
        w.ticket = None
        self._idle.set()
        try:
            body = json.loads(msg[1:])
            seq = int(body["seq"])
            timings = body.get("timings_ms", {})
        except (ValueError, KeyError, TypeError) as exc:
            self.stats.errors["worker_result"] += 1
            log.error("event=bad_recognition error=%r", str(exc))
            return
        # Recognizer stages in the metrics; "lag_frames" is in frames, not milliseconds.
        values = {f"recognize.{k.removeprefix('2d.')}": float(v) for k, v in timings.items()}
        values["recognize.lag_frames"] = float(self._last_seq - seq)
        for k, v in values.items():
            self.stats.stages.setdefault(k, deque(maxlen=600)).append(v)
        for t in self.workers:
            if t.role == "track" and t.ready:
                try:
                    t.conn.send_bytes(msg)
                except (BrokenPipeError, OSError):
                    self._worker_lost(t, "pipe")

    def _on_worker_readable(self, w: WorkerHandle) -> None:
        try:
            msg = w.conn.recv_bytes()
        except (EOFError, OSError):
            self._worker_lost(w, "exited")
            return
        tag, body = msg[:1], msg[1:]
        if self.swap is not None and self.swap.owns(w):  # a new model's worker: ready or not
            self.swap.on_candidate(w, tag == TAG_READY, body.decode(errors="replace"))
            return
        if tag == TAG_READY:
            w.ready = True
            self._declare_worker(w)
            log.info("event=worker_ready index=%d pid=%s", w.index, body.decode())
            self._idle.set()
            if all(x.ready for x in self.workers):
                notify_ready(f"serving with {len(self.workers)} workers")
            return
        if tag == TAG_RECOGNIZED:
            self._on_recognized(w, msg)
        else:
            self._on_result(w, tag, body)
        if self.swap is not None:
            self.swap.after_message(w)  # a replaced worker stops once it holds nothing

    def _declare_worker(self, w: WorkerHandle) -> None:
        w.token = self.session.liveliness().declare_token(
            keys.alive(self.robot, keys.serve_worker_component(w.index, self.member_id))
        )

    def _on_result(self, w: WorkerHandle, tag: bytes, body: bytes) -> None:
        ticket = w.take()
        self._idle.set()
        if tag == TAG_RESULT:
            try:
                result = decode(body, DetectionSet)
            except WireError as exc:
                self.stats.errors["worker_result"] += 1
                log.error("event=bad_worker_result error=%r", str(exc))
                result = None
            self._complete(ticket, result)
        else:
            info = json.loads(body or b"{}")
            kind = info.get("kind", "unknown")
            self.stats.errors[f"worker_{kind}"] += 1
            log.error(
                "event=worker_error index=%d kind=%s error=%r", w.index, kind, info.get("error")
            )
            if ticket is None and kind == "model":
                self._stop.set()  # the model can't load: no point respawning forever
                self.fatal = f"model failed to load: {info.get('error')}"
            self._complete(ticket, None)

    def _worker_lost(self, w: WorkerHandle, why: str) -> None:
        if self.swap is not None and self.swap.lost(w, why):
            return
        if w not in self.workers:
            return
        self._loop.remove_reader(w.conn.fileno())
        w.conn.close()
        if w.token is not None:
            w.token.undeclare()
        code = w.proc.exitcode
        self.stats.errors["worker_died"] += 1
        log.error(
            "event=worker_lost index=%d why=%s exitcode=%s ticket=%s", w.index, why, code, w.ticket
        )
        # Its frame is abandoned, never reprocessed: a late result would be stale.
        while w.held:  # every frame it held is abandoned (in order)
            self._complete(w.take(), None)
        i = self.workers.index(w)
        if not self._stop.is_set():
            self.workers[i] = self._spawn(w.index)
        else:
            self.workers.pop(i)
        self._idle.set()  # dispatch looks again: another worker may take over its frames

    # -- ordered publication -----------------------------------------------------------------

    def _complete(self, ticket: int | None, result: DetectionSet | None) -> None:
        if ticket is None:
            return
        for p in self.pending:
            if p.ticket == ticket:
                p.result, p.done = result, True
                break
        while self.pending and self.pending[0].done:
            p = self.pending.popleft()
            if p.result is not None:
                self._publish(p.result)

    def _publish(self, ds: DetectionSet) -> None:
        now = time.time_ns()
        age_ms = (now - ds.stamp_ns) / 1e6
        if self._cluster is None and age_ms > self.config.max_age_ms:
            # Dispatched fresh but done late (a loaded machine, frames held behind a dead
            # worker's): a detection that old would be acted on as if it were current. In a
            # cluster the sequencer publishes, and drops it there (it still orders the stream).
            self.stats.stale += 1
            self.stats.stale_results += 1
            log.debug("event=stale_result seq=%d age_ms=%.0f", ds.seq, age_ms)
            return
        tracked = self.tracker.update(list(ds.detections), ds.stamp_ns)
        ds = ds.model_copy(update={"detections": tracked, "published_ns": now})
        self._emit(ds)
        self._latest = self.tracker.latest_by_label()
        self.stats.frames_out += 1
        self.stats.window_out += 1
        self.stats.latency_ms.append((now - ds.stamp_ns) / 1e6)
        for k, v in ds.timings_ms.items():
            self.stats.stages.setdefault(k, deque(maxlen=600)).append(v)

    def _emit(self, ds: DetectionSet) -> None:
        """Put one ordered, tracked DetectionSet on the detections key."""
        if self._cluster is not None:
            self._cluster.send_result(ds)  # untracked, to the sequencer
            return
        self._det_pub.put(encode(ds))

    # -- Zenoh side (callbacks on Zenoh threads) ---------------------------------------------

    def bad_input(self, kind: str, detail: object, *fields: tuple[str, object]) -> None:
        """Count one bad input in ``Metrics.errors[kind]`` and log it, rate-limited.

        Event-loop thread only (Zenoh threads hand it over with ``call_soon_threadsafe``).
        """
        self.stats.errors[kind] += 1
        self.bad_input_log.report(kind, detail, **dict(fields))

    def _refuse_frame(self, kind: str, detail: object, *fields: tuple[str, object]) -> None:
        self.stats.refused_in += 1
        self.bad_input(kind, detail, *fields)

    def _on_frame_payload(self, payload: bytes, slot: Any) -> None:
        """A camera sample (Zenoh thread): into the latest-frame slot, unless refused.

        The head (``seq``, ``stamp_ns``) is read without decoding the images, so a frame
        stamped in the future, or one whose head cannot be read, is refused here and never
        takes a good frame's place in the latest-frame slot.
        """
        head = peek_frame(payload)
        if head is None:
            # Malformed. In a cluster every member sees it: the leader alone counts it.
            if self._cluster is None or self._cluster.leader:
                self._loop.call_soon_threadsafe(
                    self._refuse_frame, "wire", "RgbdFrame: payload: no readable seq and stamp_ns"
                )
            return
        seq, stamp_ns = head
        try:
            check_stamp(
                stamp_ns, future_tolerance_s=self.config.future_tolerance_s, schema="RgbdFrame"
            )
        except WireError as exc:
            self._loop.call_soon_threadsafe(
                functools.partial(self._refuse_frame, "future_stamp", exc, ("seq", seq))
            )
            return
        if self._cluster is not None and not self._cluster.accept_frame(payload, head):
            return  # another member's share
        slot.put_threadsafe(payload)

    def _on_query(self, query: Any) -> None:
        import zenoh

        latest = self._latest  # one atomic read of the snapshot
        try:
            for label, det in latest.items():
                key = keys.latest(self.robot, label)
                if zenoh.KeyExpr(key).intersects(query.key_expr):
                    query.reply(key, encode(det))
        except Exception:
            log.exception("event=query_failed selector=%s", query.selector)

    # -- main loop ---------------------------------------------------------------------------

    def _next_worker(self) -> tuple[WorkerHandle | None, bytes]:
        """Who processes the next published frame, and with which job (None: all busy)."""
        idle = [w for w in self.workers if w.ready and w.ticket is None]
        if self.config.effective_mode == "full":
            return (idle[0] if idle else None), JOB_FULL
        tracker = next((w for w in self.workers if w.role == "track"), None)
        if tracker is not None and tracker.ready:
            room = self.config.track_in_flight if self.config.locate_helpers else 1
            return (tracker if tracker.held < room else None), JOB_TRACK
        # The tracker is being replaced: recognizers run whole frames meanwhile.
        return (idle[0] if idle else None), JOB_FULL

    async def _dispatch(self, slot: Any) -> None:
        while not self._stop.is_set():
            w, job = self._next_worker()
            if w is None:
                self._idle.clear()
                await self._idle.wait()
                continue
            payload = await slot.get()
            self.stats.frames_in = slot.received + self.stats.refused_in
            try:
                frame = decode(payload, RgbdFrame)
                # Again on the decoded frame: the head read on arrival is the first of the
                # map's keys, a decoded map keeps the last.
                check_stamp(
                    frame.stamp_ns,
                    future_tolerance_s=self.config.future_tolerance_s,
                    schema="RgbdFrame",
                )
            except WireError as exc:
                kind = "future_stamp" if isinstance(exc, StampError) else "wire"
                self.bad_input(kind, exc)
                continue
            if frame.robot != self.robot:
                self.bad_input(
                    "wrong_robot", f"frame for robot {frame.robot!r}", ("seq", frame.seq)
                )
                continue
            age_ms = (time.time_ns() - frame.stamp_ns) / 1e6
            if age_ms > self.config.max_age_ms:
                self.stats.stale += 1
                log.debug("event=stale_frame seq=%d age_ms=%.0f", frame.seq, age_ms)
                continue
            w, job = self._next_worker()  # again: workers may have changed while we waited
            if w is None:
                self.stats.errors["no_worker"] += 1
                continue
            self._ticket += 1
            w.give(self._ticket)
            self.pending.append(Pending(self._ticket, frame.seq, frame.stamp_ns))
            self._last_seq = frame.seq
            try:
                w.conn.send_bytes(job)
                w.conn.send_bytes(payload)
            except (BrokenPipeError, OSError):
                self._worker_lost(w, "pipe")
            if job == JOB_TRACK:
                self._maybe_recognize(payload)

    def _maybe_recognize(self, payload: bytes) -> None:
        """tracked mode: the newest frame to a free recognizer (at most recognition_hz)."""
        now = time.monotonic()
        hz = self.config.recognition_hz
        if hz and now - self._last_keyframe < 1.0 / hz:
            return
        for r in self.workers:
            if r.role == "recognize" and r.ready and r.ticket is None:
                r.ticket = 0  # busy; 0 is no publication ticket
                r.mark_sent()
                self._last_keyframe = now
                try:
                    r.conn.send_bytes(JOB_RECOGNIZE)
                    r.conn.send_bytes(payload)
                except (BrokenPipeError, OSError):
                    self._worker_lost(r, "pipe")
                return

    async def _housekeeping(self, slot: Any) -> None:
        summary = RateSummary()  # one INFO line every 10 s: rate, drops, latency
        # Advanced (cached): a dashboard opened late shows the last Metrics at once.
        with bus.declare_advanced_publisher(
            self.session, keys.metrics(self.robot, self.component)
        ) as metrics_pub:
            while not self._stop.is_set():
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(self._stop.wait(), self.config.metrics_period_s)
                now = time.monotonic()
                for w in list(self.workers):
                    if not w.proc.is_alive():
                        self._worker_lost(w, "dead")
                    elif (
                        w.ticket is not None
                        and not w.killed
                        and w.silent_s(now) > self.config.result_timeout_s
                    ):
                        log.error(
                            "event=worker_timeout index=%d silent_s=%.1f wall_s=%.1f",
                            w.index,
                            w.silent_s(now),
                            now - w.sent_at,
                        )
                        w.killed = True  # once: a starved process takes a while to die
                        w.proc.kill()
                if self.swap is not None:
                    self.swap.poll()  # a new model in the folder: fresh workers load it
                ahead_ns = int(self.config.future_tolerance_s * 1e9)
                if self.tracker.expire(time.time_ns(), ahead_ns):
                    self._latest = self.tracker.latest_by_label()
                metrics_pub.put(encode(summary.observe(self.metrics(slot))))
                watchdog_ping()  # from the loop whose progress matters

    def metrics(self, slot: Any) -> Metrics:
        """The current Metrics message."""
        import psutil

        now = time.monotonic()
        cpu_t, wall_t = self._cpu_t
        proc = psutil.Process()
        cpu = proc.cpu_times()
        child_cpu = 0.0
        rss = proc.memory_info().rss
        # Every process under this one: the workers, their 3D helpers, the forkservers.
        for q in proc.children(recursive=True):
            with contextlib.suppress(psutil.Error):
                child_cpu += sum(q.cpu_times()[:2])
                rss += q.memory_info().rss
        total_cpu = cpu.user + cpu.system + child_cpu
        dt = max(now - wall_t, 1e-6)
        cpu_pct = max(0.0, (total_cpu - cpu_t) / dt * 100.0)
        self._cpu_t = (total_cpu, now)
        received = slot.received + self.stats.refused_in
        fps_in = (received - self.stats.window_in) / dt
        fps_out = self.stats.window_out / dt
        self.stats.window_in, self.stats.window_out = received, 0
        return Metrics(
            robot=self.robot,
            component=self.component,
            stamp_ns=time.time_ns(),
            uptime_s=now - self._t_start,
            fps_in=fps_in,
            fps_out=fps_out,
            frames_in=received,
            frames_out=self.stats.frames_out,
            dropped=slot.dropped,
            stale=self.stats.stale,
            queue_depth=slot.depth + len(self.pending),
            latency_ms=_stats(self.stats.latency_ms) if self.stats.latency_ms else None,
            stages={k: _stats(v) for k, v in self.stats.stages.items() if v},
            errors=dict(self.stats.errors),
            rss_mb=rss / 2**20,
            cpu_percent=cpu_pct,
        )

    async def run(self) -> int:
        """Serve until SIGINT/SIGTERM (or ``stop()``)."""
        from wheelchair_perception.plumbing.slots import LatestSlot

        self._loop = asyncio.get_running_loop()
        self.fatal = None
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError, RuntimeError):
                self._loop.add_signal_handler(sig, self.stop)
        self._cluster = Cluster(self, self.config.cluster) if self.config.cluster.enabled else None
        slot = (
            self._cluster.make_slot(self._loop)
            if self._cluster
            else LatestSlot(
                self._loop,
                self.config.slot_frames or (2 if self.config.effective_mode == "tracked" else 1),
            )
        )
        self._det_pub = bus.declare_advanced_publisher(self.session, keys.detections(self.robot))
        token = self.session.liveliness().declare_token(
            keys.alive(self.robot, keys.serve_component(self.member_id))
        )
        queryable = self.session.declare_queryable(keys.latest(self.robot), self._on_query)
        self.control.declare()  # the reload key (when enabled)
        self.workers = [self._spawn(i) for i in range(self.config.workers)]
        if self._cluster is not None:
            self._cluster.start()
        sub = bus.subscribe_threadsafe(  # frames stay plain: no cache of full frames
            self.session,
            keys.camera_rgbd(self.robot),
            lambda payload, _key: self._on_frame_payload(payload, slot),
        )
        log.info(
            "event=serve_start robot=%s workers=%d mode=%s model=%s",
            self.robot,
            self.config.workers,
            self.config.effective_mode,
            self.config.model,
        )
        tasks = [
            asyncio.create_task(self._dispatch(slot)),
            asyncio.create_task(self._housekeeping(slot)),
        ]
        try:
            await self._stop.wait()
        finally:
            if self._cluster is not None:
                self._cluster.close()  # leave first: the other members take over at once
            sub.undeclare()
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            await self._shutdown_workers()
            queryable.undeclare()
            self.control.undeclare()
            token.undeclare()
            self._det_pub.undeclare()
            log.info(
                "event=serve_stop frames_in=%d frames_out=%d dropped=%d stale=%d "
                "stale_results=%d errors=%s",
                slot.received + self.stats.refused_in,
                self.stats.frames_out,
                slot.dropped,
                self.stats.stale,
                self.stats.stale_results,
                json.dumps(dict(self.stats.errors), sort_keys=True, separators=(",", ":")),
            )
        if self.fatal:
            log.error("event=serve_fatal error=%r", self.fatal)
            return 1
        return 0

    def stop(self) -> None:
        """Ask the service to shut down."""
        notify_stopping()
        self._stop.set()
        self._idle.set()

    async def _shutdown_workers(self) -> None:
        if self.swap is not None:
            self.swap.close()  # a new model's workers, and replaced ones finishing
        for w in self.workers:
            self._loop.remove_reader(w.conn.fileno())
            with contextlib.suppress(OSError):
                w.conn.send_bytes(b"")
        deadline = time.monotonic() + 3.0
        for w in self.workers:
            while w.proc.is_alive() and time.monotonic() < deadline:
                await asyncio.sleep(0.05)  # (the loop keeps running while they finish)
            stop_child(w.proc, signals=(), timeout_s=0.0, kill_timeout_s=1.0)
            if w.token is not None:
                w.token.undeclare()
            w.conn.close()
        self.workers = []
