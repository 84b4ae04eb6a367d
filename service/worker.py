"""``perception serve``: the asyncio daemon — Zenoh in, a worker-process pool, detections out."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import functools
import json
import logging
import multiprocessing as mp
import os
import signal
import sys
import time
from collections import Counter, deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator
from wheelchair_perception.plumbing.sdnotify import notify_ready, notify_stopping, watchdog_ping
from wheelchair_perception.schemas import keys
from wheelchair_perception.schemas.detections import Detection, DetectionSet, Metrics, StageStats
from wheelchair_perception.schemas.frames import RgbdFrame
from wheelchair_perception.schemas.wire import (
    DEFAULT_FUTURE_TOLERANCE_S,
    StampError,
    WireError,
    check_stamp,
    decode,
    encode,
)

from .cluster import Cluster, ClusterConfig, peek_frame
from .pipeline import PipelineConfig
from .tracking import Tracker, TrackerConfig
from .vision2d.quadtrack import QuadTrackerConfig

log = logging.getLogger(__name__)

TAG_READY, TAG_RESULT, TAG_ERROR = b"O", b"R", b"E"
#: A recognition result (recognizer → parent → tracker); never the first byte of a frame
#: payload, which is a msgpack map (0x80–0x8f, 0xde, 0xdf).
TAG_RECOGNIZED = b"K"
#: Jobs: the parent sends one of these, then the frame payload as the next message.
JOB_FULL, JOB_TRACK, JOB_RECOGNIZE = b"F", b"T", b"R"
Role = Literal["full", "track", "recognize"]


class ServeConfig(BaseModel):
    """Configuration of the daemon (a JSON file via ``--config``, overridden by flags)."""

    model_config = ConfigDict(extra="forbid")

    robot: str = Field(default=keys.DEFAULT_ROBOT, description="Robot id in the key space.")
    model: Path | None = Field(default=None, description="2D model directory.")
    workers: int = Field(default=2, ge=1, le=32, description="Worker processes.")
    threads_per_worker: int = Field(
        default=2, ge=1, le=8, description="Threads inside a worker (2D ∥ 3D, objects ∥)."
    )
    max_age_ms: float = Field(
        default=500.0,
        gt=0,
        description="Frames older than this at dispatch are not processed, and results older "
        "than this when their turn to be published comes are not published (both counted in "
        "Metrics.stale), ms.",
    )
    future_tolerance_s: float = Field(
        default=DEFAULT_FUTURE_TOLERANCE_S,
        ge=0,
        description="Frames stamped more than this ahead of this host's clock are refused when "
        "they arrive (errors future_stamp), s: one frame from a wrong clock must not be "
        "published as the newest (the controller would then find every later set old).",
    )
    bad_input_log_s: float = Field(
        default=10.0,
        gt=0,
        description="Bad input is logged at most once per kind per this many seconds, with "
        "counts (a flood must not make journald rate-limit the unit and drown real errors).",
    )
    result_timeout_s: float = Field(
        default=10.0,
        gt=0,
        description="A worker silent this long on a frame is replaced, s. Time it spent waiting "
        "for a CPU does not count: a niced recognizer beside busy processes is slow, not hung "
        "(killed on wall time, it was restarted every 20 s and never finished a recognition).",
    )
    metrics_period_s: float = Field(default=1.0, gt=0, description="Metrics period, s.")
    simulate_work_ms: float = Field(
        default=0.0, ge=0, description="Extra work per frame, ms (load tests only)."
    )
    mode: Literal["auto", "tracked", "full"] = Field(
        default="auto",
        description=(
            "tracked: one worker carries recognized objects from frame to frame (optical flow) "
            "and runs the 3D stage on every frame; the others recognize the newest frame "
            "whenever they are free. full: every worker runs the whole pipeline on a frame. "
            "auto: tracked with 2 workers or more, else full."
        ),
    )
    recognition_hz: float = Field(
        default=0.0, ge=0, description="tracked mode: recognitions per second at most (0: free)."
    )
    recognizer_nice: int = Field(
        default=19,
        ge=0,
        le=19,
        description="tracked mode: niceness of recognizer processes (19: they get the CPU the "
        "per-frame path leaves; measured 0 drops at 30 Hz against 27 at niceness 5 without "
        "helpers).",
    )
    quadtrack: QuadTrackerConfig = Field(default_factory=QuadTrackerConfig)
    slot_frames: int | None = Field(
        default=None,
        ge=1,
        le=8,
        description="Frames waiting for a worker at most (latest-frame-wins beyond). Default: "
        "2 in tracked mode, which keeps a frame that arrives back to back with the previous one "
        "(delivered in the same event-loop turn, it would replace it before dispatch runs); 1 "
        "in full mode, where workers are slower than the camera anyway.",
    )
    locate_helpers: int = Field(
        default=2,
        ge=0,
        le=8,
        description="tracked mode: helper processes of the tracking worker that run the 3D "
        "stage of its objects, so that tracking frame N+1 overlaps the 3D stage of frame N and "
        "objects overlap each other (the 3D stage holds the GIL: threads do not overlap it). "
        "0: the tracking worker runs the 3D stage itself.",
    )
    track_in_flight: int = Field(
        default=6,
        ge=1,
        le=12,
        description="tracked mode: frames the tracking worker may hold at once (with helpers): "
        "a stall of the 3D stage then delays the next frames instead of dropping them (60 s "
        "at 30 Hz with 10 classes, measured: 1 drop with 3, 0 or 1 with 4, 0 with 6).",
    )
    pipeline: PipelineConfig = Field(default_factory=PipelineConfig)
    tracker: TrackerConfig = Field(default_factory=TrackerConfig)
    cluster: ClusterConfig = Field(
        default_factory=ClusterConfig,
        description="Scale-out: share the camera's frames with other members (service/cluster.py).",
    )

    @property
    def effective_mode(self) -> Literal["tracked", "full"]:
        """The mode that runs (``auto`` resolved)."""
        if self.mode == "auto":
            return "tracked" if self.workers >= 2 else "full"
        return self.mode

    @model_validator(mode="after")
    def _tracked_needs_two(self) -> ServeConfig:
        if self.mode == "tracked" and self.workers < 2:
            raise ValueError(
                "mode 'tracked' needs workers >= 2 (one tracks, the others recognize); "
                "use mode 'full' for a single worker"
            )
        return self

    @classmethod
    def load(cls, path: Path | None) -> ServeConfig:
        """Read a JSON config file (or the defaults)."""
        if path is None:
            return cls()
        try:
            return cls.model_validate(json.loads(Path(path).read_text()))
        except (OSError, json.JSONDecodeError) as exc:
            raise SystemExit(f"perception serve: cannot read config {path}: {exc}") from None
        except ValidationError as exc:
            raise SystemExit(f"perception serve: invalid config {path}: {exc}") from None


# ----------------------------------------------------------------------------- worker process


def _limit_threads() -> None:
    # Two worker processes on two cores: each library gets one thread per process, or BLAS
    # busy-waits and TBB oversubscribes (GUIDE: 148 → 197 ms a frame with BLAS at 2 threads).
    import cv2
    from threadpoolctl import threadpool_limits

    cv2.setNumThreads(1)
    threadpool_limits(1)
    try:
        import open3d as o3d

        o3d.utility.set_max_threads(1)
    except Exception:  # Open3D is optional for the image-space path
        pass


def _renice(increment: int) -> None:
    """Raise the niceness of every thread of this process by ``increment`` (capped at 19).

    Linux nices threads one by one (``os.nice`` changes the calling thread only), and the
    imports may have started threads of their own; threads started later inherit it.
    """
    target = min(19, os.getpriority(os.PRIO_PROCESS, 0) + increment)
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:  # no procfs: the calling thread at least
        tids = [0]
    for tid in tids:
        with contextlib.suppress(OSError):
            os.setpriority(os.PRIO_PROCESS, tid, max(target, os.getpriority(os.PRIO_PROCESS, tid)))


def locate_helper_main(conn: Any, config_json: str) -> None:
    """The tracking worker's helper process: the 3D stage of the objects it is handed.

    Messages: a JSON head (intrinsics, mount, 2D results) then the raw depth bytes; the answer
    is a JSON list of [Detection, timings]. An empty head, or the pipe closing (the worker
    died), ends it.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    from wheelchair_perception.schemas.frames import CameraIntrinsics, CameraMount

    from .pipeline import Pipeline
    from .vision3d.locate import FrameArrays

    config = ServeConfig.model_validate_json(config_json)
    _limit_threads()
    pipeline = Pipeline(None, config.pipeline)
    conn.send_bytes(TAG_READY)
    while True:
        try:
            head = conn.recv_bytes()
            if not head:
                return
            depth = conn.recv_bytes()
        except (EOFError, OSError):
            return
        try:
            h = json.loads(head)
            intr = CameraIntrinsics.model_validate(h["intrinsics"])
            mount = CameraMount.model_validate(h["mount"]) if h["mount"] else None
            arr = np.frombuffer(depth, dtype="<u2").reshape(intr.height, intr.width)
            prepared = pipeline.prepare_3d(FrameArrays(arr, intr, mount))  # type: ignore[arg-type]
            out = [
                [det.model_dump(mode="json"), t]
                for det, t in (pipeline.locate_one(prepared, d) for d in h["detections"])
            ]
            conn.send_bytes(json.dumps(out).encode())
        except Exception:  # answer anyway: the worker then does them itself
            log.exception("event=locate_helper_failed")
            conn.send_bytes(b"null")


class LocateHelper:
    """The tracking worker's side of one helper process.

    The helper is started with the worker, and again after it died (at most every 5 s); until
    it has said it is ready (its imports take seconds), and while it is not there, the worker
    locates every object itself.
    """

    def __init__(self, config_json: str) -> None:
        self._config_json = config_json
        self._ctx = mp.get_context("spawn")
        self._proc: Any = None
        self._conn: Any = None
        self._next_start = 0.0
        self._waiting = False
        self._ready = False
        self._ensure()

    def _ensure(self) -> bool:
        if self._proc is not None and self._proc.is_alive():
            if not self._ready and self._conn.poll():
                self._ready = self._conn.recv_bytes() == TAG_READY
            return self._ready
        if time.monotonic() < self._next_start:
            return False
        self._next_start = time.monotonic() + 5.0
        self.close()
        parent, child = self._ctx.Pipe(duplex=True)
        self._proc = self._ctx.Process(
            target=locate_helper_main, args=(child, self._config_json), daemon=True
        )
        self._proc.start()
        child.close()
        self._conn = parent
        self._ready = False
        return False

    def wait_ready(self, timeout_s: float) -> bool:
        """Block until the helper said it is ready (False: not within ``timeout_s``)."""
        deadline = time.monotonic() + timeout_s
        while not self._ensure():
            if time.monotonic() > deadline or self._conn is None:
                return False
            self._conn.poll(0.05)
        return True

    @property
    def conn(self) -> Any:
        """The pipe to wait on (None while there is no helper)."""
        return self._conn

    def ready(self) -> bool:
        """True when the helper can take work now (starts or restarts it when due)."""
        return self._ensure()

    def send(self, frame: RgbdFrame, dets2d: list[Any]) -> bool:
        """Hand it the 3D stage of some objects of a frame; False: do them yourself."""
        if not self._ensure():
            return False
        head = {
            "intrinsics": frame.intrinsics.model_dump(mode="json"),
            "mount": frame.mount.model_dump(mode="json") if frame.mount else None,
            "detections": [
                {**d, "corners_px": np.asarray(d["corners_px"], float).tolist()} for d in dets2d
            ],
        }
        try:
            self._conn.send_bytes(json.dumps(head).encode())
            self._conn.send_bytes(frame.depth)
        except (BrokenPipeError, OSError):
            self.close()
            return False
        return True

    def receive(self) -> list[tuple[Detection, dict[str, float]]] | None:
        """Its answer to the oldest request (None: it failed or died; do them yourself)."""
        try:
            rows = json.loads(self._conn.recv_bytes())
        except (EOFError, OSError, ValueError, AttributeError):
            self.close()
            return None
        if rows is None:
            return None
        return [(Detection.model_validate(d), {k: float(v) for k, v in t.items()}) for d, t in rows]

    def close(self) -> None:
        """Stop the helper (it also stops by itself when this process dies)."""
        if self._conn is not None:
            with contextlib.suppress(OSError):
                self._conn.send_bytes(b"")
            self._conn.close()
            self._conn = None
        if self._proc is not None and self._proc.pid is not None:
            self._proc.join(timeout=1.0)
            if self._proc.is_alive():
                self._proc.kill()
        self._proc = None
        self._ready = False


def worker_main(
    conn: Any, model_dir: str, config_json: str, index: int, role: Role = "full"
) -> None:
    """Child process: load the pipeline, then process frames sent as wire payloads.

    Each frame comes as two messages, a job letter then the payload: ``JOB_FULL`` answers
    with the frame's DetectionSet (the whole pipeline), ``JOB_TRACK`` with the tracked fast
    path's, ``JOB_RECOGNIZE`` with the 2D recognition result (``TAG_RECOGNIZED``). Recognition
    results for the tracker come as one ``TAG_RECOGNIZED`` message. An empty message stops.
    Roles: ``track`` holds no 2D model (tracking and 3D only); ``recognize`` is niced so the
    per-frame path goes first, and runs full frames while the tracker is being replaced.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent shuts us down
    from .pipeline import Pipeline, TrackedPipeline
    from .vision2d.quadtrack import QuadTracker

    config = ServeConfig.model_validate_json(config_json)
    _limit_threads()
    try:
        # The tracking worker never recognizes: it does not need (nor hold) the 2D model.
        pipeline = (
            Pipeline(None, config.pipeline)
            if role == "track"
            else Pipeline.from_model(model_dir, config.pipeline)
        )
    except Exception as exc:
        conn.send_bytes(TAG_ERROR + json.dumps({"kind": "model", "error": str(exc)}).encode())
        return
    if role == "recognize" and config.recognizer_nice:
        # The per-frame path goes first, once the model is loaded: niced before, the imports
        # and the model load got ~1 % of a core beside two busy processes and the worker was
        # not ready after 90 s (the service never declared itself ready).
        _renice(config.recognizer_nice)
    tracked = TrackedPipeline(pipeline, QuadTracker(config.quadtrack))
    executor = (
        ThreadPoolExecutor(config.threads_per_worker) if config.threads_per_worker > 1 else None
    )
    n_helpers = config.locate_helpers if role == "track" else 0
    helpers = [LocateHelper(config_json) for _ in range(n_helpers)]
    for h in helpers:  # ready means the whole per-frame path is warm (imports take seconds)
        h.wait_ready(60.0)
    conn.send_bytes(TAG_READY + str(os.getpid()).encode())
    try:
        if helpers:
            _track_loop(conn, config, index, tracked, helpers)
        else:
            _serve_jobs(conn, config, index, pipeline, tracked, executor)
    finally:
        for h in helpers:
            h.close()


@dataclass
class _TrackJob:
    """A frame in the tracking worker: tracked, its objects' 3D stage under way."""

    frame: RgbdFrame
    dets2d: list[Any]
    timings: dict[str, float]
    t0: float
    results: list[Any]
    t3: float = 0.0
    waiting: int = 0
    prepared: Any = None
    error: bytes | None = None


def _track_loop(
    conn: Any, config: ServeConfig, index: int, tracked: Any, helpers: list[LocateHelper]
) -> None:
    """The tracking worker with helpers: frames tracked in order, 3D stages in parallel.

    A frame is tracked as soon as it arrives; its objects go to the least busy ready helpers
    (or are located here when none is ready); results leave in frame order when all of a
    frame's objects are back. A helper that fails or dies hands its objects back to this
    process, which locates them itself.
    """
    from multiprocessing.connection import wait

    pipeline = tracked.pipeline
    jobs: deque[_TrackJob] = deque()
    parts: dict[int, deque[tuple[_TrackJob, list[int]]]] = {id(h): deque() for h in helpers}

    def local(job: _TrackJob, idxs: list[int]) -> None:
        if job.prepared is None:
            t = time.perf_counter()
            job.prepared = pipeline.prepare_3d(job.frame)
            job.timings["3d.prepare"] = (time.perf_counter() - t) * 1e3
        for i in idxs:
            job.results[i] = pipeline.locate_one(job.prepared, job.dets2d[i])

    def start(frame: RgbdFrame) -> None:
        t0 = time.perf_counter()
        dets2d = tracked.track(frame)
        t3 = time.perf_counter()
        timings = {"2d.track": (t3 - t0) * 1e3, "3d.prepare": 0.0}
        job = _TrackJob(frame, dets2d, timings, t0, [None] * len(dets2d), t3)
        jobs.append(job)
        mine: list[int] = []
        assign: dict[int, list[int]] = {}
        live = [h for h in helpers if h.ready()]
        for i in range(len(dets2d)):
            if not live:
                mine.append(i)
                continue
            h = min(live, key=lambda h: len(parts[id(h)]) + len(assign.get(id(h), [])))
            assign.setdefault(id(h), []).append(i)
        for h in live:
            idxs = assign.get(id(h))
            if not idxs:
                continue
            if h.send(frame, [dets2d[i] for i in idxs]):
                parts[id(h)].append((job, idxs))
                job.waiting += 1
            else:
                mine += idxs
        local(job, mine)

    while True:
        busy = [h for h in helpers if parts[id(h)] and h.conn is not None]
        for c in wait([conn, *(h.conn for h in busy)]):
            if id(c) == id(conn):  # (not `is`: mypy would narrow conn to wait()'s type)
                try:
                    msg = conn.recv_bytes()
                    if not msg:
                        return
                    if msg[:1] == TAG_RECOGNIZED:
                        _apply_recognition(tracked, msg, index)
                        continue
                    payload = conn.recv_bytes()
                except (EOFError, OSError):
                    return
                try:
                    start(_job_frame(payload, config))
                except Exception as exc:  # a bug on one frame must not kill the worker
                    log.exception("event=frame_failed worker=%d", index)
                    bad = _TrackJob(None, [], {}, 0.0, [])  # type: ignore[arg-type]
                    bad.error = _error_body(exc)
                    jobs.append(bad)
                continue
            h = next(x for x in busy if x.conn is c)
            job, idxs = parts[id(h)].popleft()
            rows = h.receive()
            job.waiting -= 1
            try:
                if rows is None or len(rows) != len(idxs):
                    local(job, idxs)
                    if h.conn is None:  # it died: take back everything it still had
                        for other, more in parts[id(h)]:
                            local(other, more)
                            other.waiting -= 1
                        parts[id(h)].clear()
                else:
                    for i, r in zip(idxs, rows, strict=True):
                        job.results[i] = r
            except Exception as exc:
                log.exception("event=frame_failed worker=%d", index)
                job.error = _error_body(exc)
        while jobs and jobs[0].waiting == 0:
            job = jobs.popleft()
            if job.error is not None:
                conn.send_bytes(TAG_ERROR + job.error)
                continue
            result = pipeline.assemble(job.frame, job.results, job.timings, job.t0, job.t3)
            if result.timings_ms["total"] > 150:
                log.warning(
                    "event=slow_frame seq=%d held=%d timings=%s",
                    result.seq,
                    len(jobs) + 1,
                    json.dumps(result.timings_ms),
                )
            conn.send_bytes(TAG_RESULT + encode(result))


def _serve_jobs(
    conn: Any, config: ServeConfig, index: int, pipeline: Any, tracked: Any, executor: Any
) -> None:
    while True:
        try:
            msg = conn.recv_bytes()
        except (EOFError, OSError):
            return
        if not msg:
            return
        if msg[:1] == TAG_RECOGNIZED:
            _apply_recognition(tracked, msg, index)
            continue
        try:
            job, msg = msg, conn.recv_bytes()
            frame = _job_frame(msg, config)
            if job == JOB_RECOGNIZE:
                timings: dict[str, float] = {}
                t = time.perf_counter()
                dets = pipeline.detect_2d(frame, timings)
                timings["2d.total"] = (time.perf_counter() - t) * 1e3
                body = {
                    "seq": frame.seq,
                    "detections": [
                        {
                            "label": d.label,
                            "score": float(d.score),
                            "corners_px": np.asarray(d.corners_px, float).tolist(),
                            "inliers": int(d.inliers),
                        }
                        for d in dets
                    ],
                    "timings_ms": timings,
                }
                conn.send_bytes(TAG_RECOGNIZED + json.dumps(body).encode())
                continue
            if job == JOB_TRACK:
                result = tracked.process(frame, executor)
            else:
                result = pipeline.process(frame, executor)
            conn.send_bytes(TAG_RESULT + encode(result))
        except Exception as exc:  # a bug on one frame must not kill the worker
            log.exception("event=frame_failed worker=%d", index)
            conn.send_bytes(TAG_ERROR + _error_body(exc))


def _error_body(exc: BaseException) -> bytes:
    """A worker's TAG_ERROR body: the exception's kind and text."""
    return json.dumps({"kind": type(exc).__name__, "error": str(exc)}).encode()


def _job_frame(payload: bytes, config: ServeConfig) -> RgbdFrame:
    """A job's frame, decoded (and the load tests' simulated work done)."""
    frame = decode(payload, RgbdFrame)
    if config.simulate_work_ms:
        time.sleep(config.simulate_work_ms / 1e3)
    return frame


def _apply_recognition(tracked: Any, msg: bytes, index: int) -> None:
    """Merge a forwarded recognition result (a bad one is logged, never fatal)."""
    try:
        rec = json.loads(msg[1:])
        tracked.recognized(int(rec["seq"]), rec["detections"])
    except Exception:
        log.exception("event=bad_recognition worker=%d", index)


def run_delay_s(pid: int | None) -> float:
    """Time process ``pid`` and its children spent runnable but waiting for a CPU, s.

    Summed over every thread (Linux ``schedstat``; a thread or child that ended takes its
    share with it). 0 where it cannot be read, so timeouts fall back to wall time. The
    children are the tracking worker's 3D helpers, which do its work while it waits.
    """
    if pid is None:
        return 0.0
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return 0.0
    total = 0
    children: list[str] = []
    for tid in tids:
        try:
            with open(f"/proc/{pid}/task/{tid}/schedstat") as f:
                total += int(f.read().split()[1])
            with open(f"/proc/{pid}/task/{tid}/children") as f:
                children += f.read().split()
        except (OSError, ValueError, IndexError):  # a thread that just ended
            continue
    for child in children:
        with contextlib.suppress(OSError, ValueError, IndexError):
            for tid in os.listdir(f"/proc/{child}/task"):
                with open(f"/proc/{child}/task/{tid}/schedstat") as f:
                    total += int(f.read().split()[1])
    return total / 1e9


@dataclass
class WorkerHandle:
    """The parent's view of one worker process."""

    index: int
    proc: Any
    conn: Any
    role: Role = "full"
    ready: bool = False
    ticket: int | None = None  # the oldest frame it holds (None: idle)
    sent_at: float = 0.0
    delay_at_send: float = 0.0  # its threads' CPU wait at sent_at (run_delay_s), s
    killed: bool = False
    token: Any = None
    more: deque[int] = field(default_factory=deque)  # later frames it holds (tracking worker)

    def take(self) -> int | None:
        """The oldest frame's ticket, answered now; the next one becomes the oldest."""
        ticket = self.ticket
        self.ticket = self.more.popleft() if self.more else None
        if self.ticket is not None:
            self.mark_sent()
        return ticket

    def give(self, ticket: int) -> None:
        """One more frame sent to it."""
        if self.ticket is None:
            self.ticket = ticket
            self.mark_sent()
        else:
            self.more.append(ticket)

    def mark_sent(self) -> None:
        """Its oldest frame's clock starts now."""
        self.sent_at = time.monotonic()
        self.delay_at_send = run_delay_s(self.proc.pid)

    def silent_s(self, now: float) -> float:
        """How long it has been on its oldest frame, less the time it waited for a CPU, s."""
        waited = max(0.0, run_delay_s(self.proc.pid) - self.delay_at_send)
        return now - self.sent_at - waited

    @property
    def held(self) -> int:
        """Frames it holds."""
        return (self.ticket is not None) + len(self.more)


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
        from wheelchair_perception.plumbing.bus import (
            BadInputLog,  # (not at import: worker processes need no Zenoh)
        )

        if config.model is None:
            raise ValueError("a model directory is required (--model)")
        self.session = session
        self.config = config
        self.robot = config.robot
        self.tracker = Tracker(config.tracker)
        self.stats = Stats()
        self.bad_input_log = BadInputLog(log, config.bad_input_log_s)
        self.workers: list[WorkerHandle] = []
        self.pending: deque[Pending] = deque()
        self._latest: dict[str, Detection] = {}
        self._ticket = 0
        self._last_seq = 0
        self._last_keyframe = 0.0
        self._ctx = mp.get_context("spawn")
        self._stop = asyncio.Event()
        self._idle = asyncio.Event()
        self._t_start = time.monotonic()
        self._cpu_t = (time.process_time(), time.monotonic())
        self.fatal: str | None = None

    # -- workers -----------------------------------------------------------------------------

    def role_of(self, index: int) -> Role:
        """Worker 0 tracks and the others recognize (tracked mode); else all run everything."""
        if self.config.effective_mode == "full":
            return "full"
        return "track" if index == 0 else "recognize"

    def _spawn(self, index: int) -> WorkerHandle:
        parent, child = self._ctx.Pipe(duplex=True)
        role = self.role_of(index)
        proc = self._ctx.Process(
            target=worker_main,
            name=f"perception-worker-{index}",
            # A daemonic process may not start children: the tracking worker starts its 3D
            # helper. Every worker ends when its pipe to this process closes, daemon or not.
            daemon=role != "track",
            args=(child, str(self.config.model), self.config.model_dump_json(), index, role),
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
        if tag == TAG_READY:
            w.ready = True
            w.token = self.session.liveliness().declare_token(
                keys.alive(self.robot, f"serve-worker-{w.index}")
            )
            log.info("event=worker_ready index=%d pid=%s", w.index, body.decode())
            self._idle.set()
            if all(x.ready for x in self.workers):
                notify_ready(f"serving with {len(self.workers)} workers")
            return
        if tag == TAG_RECOGNIZED:
            self._on_recognized(w, msg)
            return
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
        metrics_pub = self.session.declare_publisher(keys.metrics(self.robot))
        try:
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
                ahead_ns = int(self.config.future_tolerance_s * 1e9)
                if self.tracker.expire(time.time_ns(), ahead_ns):
                    self._latest = self.tracker.latest_by_label()
                metrics_pub.put(encode(self.metrics(slot)))
                watchdog_ping()  # from the loop whose progress matters
        finally:
            metrics_pub.undeclare()

    def metrics(self, slot: Any) -> Metrics:
        """The current Metrics message."""
        import psutil

        now = time.monotonic()
        cpu_t, wall_t = self._cpu_t
        proc = psutil.Process()
        cpu = proc.cpu_times()
        child_cpu = 0.0
        rss = proc.memory_info().rss
        for w in self.workers:
            try:
                p = psutil.Process(w.proc.pid)
                # The worker and its own helpers (the tracking worker's 3D helpers).
                for q in [p, *p.children()]:
                    child_cpu += sum(q.cpu_times()[:2])
                    rss += q.memory_info().rss
            except (psutil.Error, TypeError):
                pass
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
            component="perception",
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
        from wheelchair_perception.plumbing.bus import LatestSlot, subscribe_threadsafe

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
        self._det_pub = self.session.declare_publisher(keys.detections(self.robot))
        token = self.session.liveliness().declare_token(keys.alive(self.robot, "serve"))
        queryable = self.session.declare_queryable(keys.latest(self.robot), self._on_query)
        self.workers = [self._spawn(i) for i in range(self.config.workers)]
        if self._cluster is not None:
            self._cluster.start()
        sub = subscribe_threadsafe(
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
        for w in self.workers:
            self._loop.remove_reader(w.conn.fileno())
            with contextlib.suppress(OSError):
                w.conn.send_bytes(b"")
        deadline = time.monotonic() + 3.0
        for w in self.workers:
            while w.proc.is_alive() and time.monotonic() < deadline:
                await asyncio.sleep(0.05)
            if w.proc.is_alive():
                w.proc.kill()
            w.proc.join(timeout=1.0)
            if w.token is not None:
                w.token.undeclare()
            w.conn.close()
        self.workers = []


def build_parser() -> argparse.ArgumentParser:
    """Options of ``perception serve``."""
    from wheelchair_perception.plumbing.bus import add_log_arg, add_zenoh_args

    ap = argparse.ArgumentParser(prog="perception serve", description=__doc__)
    ap.add_argument("--model", type=Path, help="2D model directory (perception train --out)")
    ap.add_argument("--config", type=Path, help="JSON file of ServeConfig fields")
    ap.add_argument("--robot", help=f"robot id (default {keys.DEFAULT_ROBOT})")
    ap.add_argument("--workers", type=int, help="worker processes (default 2)")
    ap.add_argument("--max-age-ms", type=float, help="skip frames older than this (500)")
    ap.add_argument(
        "--future-tolerance-s",
        type=float,
        help="refuse frames stamped more than this ahead of this host's clock "
        f"(default {DEFAULT_FUTURE_TOLERANCE_S:g})",
    )
    ap.add_argument(
        "--pipeline-mode",
        choices=("auto", "tracked", "full"),
        help="tracked: recognize when free, track every frame; full: every frame; "
        "auto (default): tracked with 2+ workers",
    )
    ap.add_argument(
        "--cluster",
        action="store_true",
        default=None,
        help="share the camera with the other live members (scale-out; mode full)",
    )
    ap.add_argument("--member-id", help="cluster member id (default <hostname>-<pid>)")
    add_zenoh_args(ap)
    add_log_arg(ap)
    return ap


def config_from_args(args: argparse.Namespace) -> ServeConfig:
    """The file config with the command-line flags applied."""
    config = ServeConfig.load(args.config)
    update = {
        k: v
        for k, v in {
            "model": args.model,
            "robot": args.robot,
            "workers": args.workers,
            "max_age_ms": args.max_age_ms,
            "future_tolerance_s": args.future_tolerance_s,
            "mode": args.pipeline_mode,
        }.items()
        if v is not None
    }
    cluster = {"enabled": args.cluster, "member_id": args.member_id}
    if any(v is not None for v in cluster.values()):
        update["cluster"] = {
            **config.cluster.model_dump(),
            **{k: v for k, v in cluster.items() if v is not None},
        }
        if args.cluster and "mode" in ServeConfig.model_fields:
            update.setdefault("mode", "full")  # scale-out runs the whole pipeline on each frame
    return ServeConfig.model_validate({**config.model_dump(), **update})


def main(argv: list[str] | None = None) -> int:
    """``perception serve --model MODEL [--config FILE]``."""
    from wheelchair_perception.plumbing.bus import open_session, setup_logging

    args = build_parser().parse_args(argv)
    setup_logging(args.log_level)
    try:
        config = config_from_args(args)
    except ValidationError as exc:
        print(f"perception serve: invalid option: {exc}", file=sys.stderr)
        return 2
    if config.model is None or not Path(config.model).is_dir():
        print(
            f"perception serve: model directory {config.model} not found "
            "(train one with `perception train DATASET --out MODEL`)",
            file=sys.stderr,
        )
        return 2
    session = open_session(args)
    try:
        return asyncio.run(PerceptionService(session, config).run())
    finally:
        session.close()
