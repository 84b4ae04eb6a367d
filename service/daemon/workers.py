"""The worker processes of ``perception serve``: job loops, 3D helpers, the parent's handles."""

from __future__ import annotations

import contextlib
import json
import logging
import os
import signal
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from wheelchair_perception.plumbing.children import stop_child
from wheelchair_perception.schemas.detections import Detection
from wheelchair_perception.schemas.frames import RgbdFrame
from wheelchair_perception.schemas.wire import (
    decode,
    encode,
)

from .config import ServeConfig
from .handles import Role, name_process, worker_context

log = logging.getLogger(__name__)


TAG_READY, TAG_RESULT, TAG_ERROR = b"O", b"R", b"E"
#: A recognition result (recognizer → parent → tracker); never the first byte of a frame
#: payload, which is a msgpack map (0x80–0x8f, 0xde, 0xdf).
TAG_RECOGNIZED = b"K"
#: Jobs: the parent sends one of these, then the frame payload as the next message.
JOB_FULL, JOB_TRACK, JOB_RECOGNIZE = b"F", b"T", b"R"


# ----------------------------------------------------------------------------- worker process


def uses_open3d(config: ServeConfig) -> bool:
    """Whether this configuration's 3D stage runs the Open3D backend (for any label).

    Only then does a worker import Open3D: the default image-space backend does not need it,
    and the import alone costs every process about 85 MB of private memory (bench memory).
    """
    from ..vision3d.locate import LocateConfig

    ext = LocateConfig(**config.pipeline.locate).extraction
    return ext.method == "open3d" or any(
        o.get("method") == "open3d" for o in ext.class_overrides.values()
    )


def _limit_threads(config: ServeConfig) -> None:
    # Two worker processes on two cores: each library gets one thread per process, or BLAS
    # busy-waits and TBB oversubscribes (GUIDE: 148 → 197 ms a frame with BLAS at 2 threads).
    import cv2
    from threadpoolctl import threadpool_limits

    cv2.setNumThreads(1)
    threadpool_limits(1)
    if not uses_open3d(config):
        return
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
    name_process("perception-3d")
    from wheelchair_perception.schemas.frames import CameraIntrinsics, CameraMount

    from ..pipeline import Pipeline
    from ..vision3d.locate import FrameArrays

    config = ServeConfig.model_validate_json(config_json)
    _limit_threads(config)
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
        self._ctx = worker_context()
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
        if self._proc is not None:  # asked by the empty message; killed if it does not go
            stop_child(self._proc, signals=(), timeout_s=1.0, kill_timeout_s=0.0)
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
    name_process(f"perception-w{index}")
    from ..pipeline import Pipeline, TrackedPipeline
    from ..vision2d.quadtrack import QuadTracker

    config = ServeConfig.model_validate_json(config_json)
    _limit_threads(config)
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
    structures: Any = None
    todo: list[int] = field(default_factory=list)


def _track_loop(
    conn: Any, config: ServeConfig, index: int, tracked: Any, helpers: list[LocateHelper]
) -> None:
    """The tracking worker with helpers: frames tracked in order, 3D stages in parallel.

    A frame is tracked as soon as it arrives; its objects go to the least busy ready helpers
    (or are located here when none is ready); results leave in frame order when all of a
    frame's objects are back. A helper that fails or dies hands its objects back to this
    process, which locates them itself.
    """
    _TrackLoop(conn, config, index, tracked, helpers).run()


class _TrackLoop:
    """The state of :func:`_track_loop`: frames in flight and each helper's share of them.

    Each share remembers the pipe it was sent on: a helper found dead (its pipe closed, or
    a new process started in its place by ``ready()``) never answers a share sent to the
    process before, so those objects are located here (:meth:`reclaim`).
    """

    def __init__(
        self, conn: Any, config: ServeConfig, index: int, tracked: Any, helpers: list[LocateHelper]
    ) -> None:
        self.conn, self.config, self.index = conn, config, index
        self.tracked, self.helpers = tracked, helpers
        self.pipeline = tracked.pipeline
        self.jobs: deque[_TrackJob] = deque()
        self.parts: dict[int, deque[tuple[_TrackJob, list[int], Any]]] = {
            id(h): deque() for h in helpers
        }

    def local(self, job: _TrackJob, idxs: list[int]) -> None:
        """Locate objects ``idxs`` of ``job`` in this process (an error marks the job)."""
        try:
            if job.prepared is None:
                t = time.perf_counter()
                job.prepared = self.pipeline.prepare_3d(job.frame)
                job.timings["3d.prepare"] = (time.perf_counter() - t) * 1e3
            for i in idxs:
                job.results[i] = self.pipeline.locate_one(job.prepared, job.dets2d[i])
        except Exception as exc:  # a bug on one frame must not kill the worker
            log.exception("event=frame_failed worker=%d", self.index)
            job.error = _error_body(exc)

    def start(self, frame: RgbdFrame) -> None:
        """Track ``frame`` and hand its objects to the least busy ready helpers.

        The frame's job joins ``jobs`` last, once its shares are out (nothing is sent for
        it before): if tracking fails, :meth:`on_parent` answers the frame with an error.
        """
        parts = self.parts
        live = [h for h in self.helpers if h.ready()]
        self.reclaim()  # ready() restarts a dead helper: its old shares come back here
        t0 = time.perf_counter()
        dets2d = self.tracked.track(frame)
        timings = {"2d.track": (time.perf_counter() - t0) * 1e3, "3d.prepare": 0.0}
        carried, todo = self.tracked.plan_3d(frame, dets2d, timings)
        t3 = time.perf_counter()
        job = _TrackJob(frame, dets2d, timings, t0, [None] * len(dets2d), t3, todo=todo)
        for i, det in carried.items():
            job.results[i] = (det, {})
        mine: list[int] = []
        assign: dict[int, list[int]] = {}
        for i in todo:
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
                parts[id(h)].append((job, idxs, h.conn))
                job.waiting += 1
            else:
                mine += idxs
        self.local(job, mine)
        self.structures(job)
        self.jobs.append(job)

    def structures(self, job: _TrackJob) -> None:
        """The frame's doorways, desks and beds, here, while the helpers locate its objects."""
        if job.error is not None or not self.pipeline.geometry_on(job.frame):
            return
        try:
            if job.prepared is None:
                t = time.perf_counter()
                job.prepared = self.pipeline.prepare_3d(job.frame)
                job.timings["3d.prepare"] = (time.perf_counter() - t) * 1e3
            job.structures = self.pipeline.detect_structures(job.prepared)
        except Exception:  # the frame's tracked objects still go out
            log.exception("event=structures_failed worker=%d", self.index)

    def on_parent(self) -> bool:
        """A message from the parent; False when the worker is to stop."""
        conn = self.conn
        try:
            msg = conn.recv_bytes()
            if not msg:
                return False
            if msg[:1] == TAG_RECOGNIZED:
                _apply_recognition(self.tracked, msg, self.index)
                return True
            payload = conn.recv_bytes()
        except (EOFError, OSError):
            return False
        try:
            self.start(_job_frame(payload, self.config))
        except Exception as exc:  # a bug on one frame must not kill the worker
            log.exception("event=frame_failed worker=%d", self.index)
            bad = _TrackJob(None, [], {}, 0.0, [])  # type: ignore[arg-type]
            bad.error = _error_body(exc)
            self.jobs.append(bad)
        return True

    def on_helper(self, h: LocateHelper) -> None:
        """Helper ``h``'s rows of its oldest share (located here if it failed or died)."""
        job, idxs, _ = self.parts[id(h)].popleft()
        rows = h.receive()
        job.waiting -= 1
        if rows is None or len(rows) != len(idxs):
            self.local(job, idxs)
        else:
            for i, r in zip(idxs, rows, strict=True):
                job.results[i] = r
        self.reclaim()  # it died: everything else it had

    def reclaim(self) -> None:
        """Locate here the shares sent to helper processes that are gone, oldest frame first.

        The result of each frame is sent as soon as its objects are all back: the frame the
        parent is timing goes out first, not after every share taken back.
        """
        gone = []
        for h in self.helpers:
            q = self.parts[id(h)]
            while q and q[0][2] is not h.conn:  # shares are in send order: the old pipe's first
                gone.append(q.popleft())
        if not gone:
            return
        order = {id(j): n for n, j in enumerate(self.jobs)}
        gone.sort(key=lambda part: order.get(id(part[0]), -1))
        log.warning(
            "event=helper_shares_reclaimed worker=%d shares=%d objects=%d",
            self.index,
            len(gone),
            sum(len(idxs) for _, idxs, _ in gone),
        )
        for job, idxs, _ in gone:
            job.waiting -= 1
            self.local(job, idxs)
            self.flush()

    def flush(self) -> None:
        """Send the results of the oldest frames whose objects are all back, in order."""
        jobs, conn = self.jobs, self.conn
        while jobs and jobs[0].waiting == 0:
            job = jobs.popleft()
            if job.error is not None:
                conn.send_bytes(TAG_ERROR + job.error)
                continue
            for i in job.todo:  # the boxes the next frames may carry
                self.tracked.located(job.frame, job.dets2d[i], job.results[i][0])
            result = self.pipeline.assemble(
                job.frame, job.results, job.timings, job.t0, job.t3, job.structures
            )
            if result.timings_ms["total"] > 150:
                log.warning(
                    "event=slow_frame seq=%d held=%d timings=%s",
                    result.seq,
                    len(jobs) + 1,
                    json.dumps(result.timings_ms),
                )
            conn.send_bytes(TAG_RESULT + encode(result))

    def run(self) -> None:
        """Wait on the parent and the busy helpers until the parent goes."""
        from multiprocessing.connection import wait

        conn = self.conn
        while True:
            busy = [(h.conn, h) for h in self.helpers if self.parts[id(h)] and h.conn is not None]
            for c in wait([conn, *(hc for hc, _ in busy)]):
                if id(c) == id(conn):  # (not `is`: mypy would narrow conn to wait()'s type)
                    if not self.on_parent():
                        return
                    continue
                # Handling an earlier pipe may have closed or restarted this helper (its
                # shares are then reclaimed): an old pipe is not read.
                h = next(h for hc, h in busy if hc is c)
                if h.conn is c:
                    self.on_helper(h)
            self.flush()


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
                            # The inliers: the 3D stage's seeds (at most MAX_SEEDS sent).
                            "seeds_px": np.round(_seeds_of(d), 1).tolist(),
                            "known_size_m": d.known_size_m,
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


#: Seeds sent per detection from the recognizer: enough for the 3D selection, bounded message.
MAX_SEEDS = 200


def _seeds_of(det: Any) -> np.ndarray:
    """A detection's seeds, at most MAX_SEEDS of them evenly taken."""
    from ..vision3d.locate import seeds_of

    found = seeds_of(det)
    seeds = np.asarray(np.zeros((0, 2)) if found is None else found, np.float64).reshape(-1, 2)
    if seeds.shape[0] > MAX_SEEDS:
        seeds = seeds[np.linspace(0, seeds.shape[0] - 1, MAX_SEEDS).astype(np.int64)]
    return seeds


def _error_body(exc: BaseException) -> bytes:
    """A worker's TAG_ERROR body: the exception's kind and text."""
    return json.dumps({"kind": type(exc).__name__, "error": str(exc)}).encode()


def _job_frame(payload: bytes, config: ServeConfig) -> RgbdFrame:
    """A job's frame, decoded (and the load tests' simulated work done).

    Compressed images (a LAN capture's rvl / jpeg) are decoded here, once: everything after
    reads raw pixels (the 3D helpers get the depth bytes), and a corrupt one is this job's
    WireError, counted by the parent.
    """
    frame = decode(payload, RgbdFrame).decoded()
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
