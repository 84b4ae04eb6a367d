"""Enrolment from the page: record a pass of live frames, enrol it, show the views, confirm.

The dashboard cannot import the service (the layers' contract: clients import schemas and the
plumbing), and enrolment holds a core for seconds: it runs ``perception enroll`` in a child
process on a recording of the pass, and reads its stages and JSON summary. Each job is a
thread of its own; the HTTP threads only read its state, so the page stays responsive.
"""

from __future__ import annotations

import json
import logging
import math
import queue
import re
import shutil
import subprocess
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from wheelchair_perception.clients.tools.record import RecordingError, RecordingWriter
from wheelchair_perception.plumbing.children import perception_argv, stop_child, unbuffered_env
from wheelchair_perception.schemas import keys
from wheelchair_perception.schemas.frames import RgbdFrame

from . import enroll_files as files
from .config import DashboardConfig
from .enroll_reload import request_reload
from .state import DashboardState

log = logging.getLogger(__name__)

LABEL_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")
"""A class name the page may give: it becomes a key chunk (``latest/<label>``) and an argv
item, so no '/', no key-expression wildcards, no leading '-'."""

MAX_LOG_LINES = 40
"""Lines of the enroll command's stderr kept per job (stages, warnings, the error)."""

MAX_QUEUED_FRAMES = 48
"""Recorded frames waiting for the disk at most (640x480 raw: about 70 MB)."""

BUSY = ("recording", "enrolling", "confirming")
"""Job states during which no other job may start."""


class EnrollRequestError(Exception):
    """A request the enroller refuses; ``status`` is the HTTP status to answer with."""

    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status


@dataclass
class Job:
    """One enrolment, from recording to the model in place."""

    id: int
    label: str
    box: tuple[float, float, float, float] | None
    seconds: float
    work: Path
    base_stamp: tuple[int, int, int] | None
    state: str = "recording"
    frames: int = 0
    stages: list[tuple[str, str]] = field(default_factory=list)
    summary: dict[str, Any] | None = None
    warnings: list[str] = field(default_factory=list)
    error: str | None = None
    thumbs: list[bytes] = field(default_factory=list)
    reload: dict[str, Any] | None = None
    model_id: str | None = None
    colors: list[Path] = field(default_factory=list)

    def view(self) -> dict[str, Any]:
        """JSON-ready state for the page."""
        return {
            "id": self.id,
            "label": self.label,
            "box": list(self.box) if self.box is not None else None,
            "seconds": self.seconds,
            "state": self.state,
            "frames": self.frames,
            "stage": self.stages[-1][0] if self.stages else None,
            "stages": [{"stage": s, "detail": d} for s, d in self.stages],
            "summary": self.summary,
            "warnings": list(self.warnings),
            "error": self.error,
            "thumbs": len(self.thumbs),
            "reload": self.reload,
            "model_id": self.model_id,
        }


def parse_request(body: dict[str, Any], max_seconds: float) -> tuple[str, Any, float]:
    """(label, box or None, seconds) from the page's start request.

    Raises:
        EnrollRequestError: 400, naming the bad field.
    """
    label = body.get("label")
    if not isinstance(label, str) or not LABEL_RE.fullmatch(label.strip()):
        raise EnrollRequestError(
            400,
            f"label {label!r}: use 1-64 letters, digits, '_', '.' or '-' (not first), e.g. my_desk",
        )
    seconds = body.get("seconds", 10)
    if isinstance(seconds, bool) or not isinstance(seconds, (int, float)):
        raise EnrollRequestError(400, f"seconds {seconds!r}: expected a number")
    if not 0 < seconds <= max_seconds:
        raise EnrollRequestError(400, f"seconds {seconds:g}: must be in (0, {max_seconds:g}]")
    box = body.get("box")
    if box is not None:
        ok = isinstance(box, list) and len(box) == 4
        ok = ok and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in box)
        if not ok or not all(math.isfinite(v) for v in box):
            raise EnrollRequestError(400, f"box {box!r}: expected four numbers [u1, v1, u2, v2]")
        u1, v1, u2, v2 = (float(v) for v in box)
        box = (min(u1, u2), min(v1, v2), max(u1, u2), max(v1, v2))
    return label.strip(), box, float(seconds)


class Enroller:
    """Enrolment jobs of one dashboard (one at a time).

    Args:
        config: the dashboard's settings (``enroll_*``, ``token``).
        state: where the live frames arrive (the newest is taken at ``enroll_rate_hz``).
        session: the Zenoh session for the reload query (None: folder watch only).
        clock: monotonic clock, seconds.
    """

    def __init__(
        self,
        config: DashboardConfig,
        state: DashboardState,
        session: Any = None,
        *,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.config = config
        self.state = state
        self.session = session
        self._clock = clock
        self._lock = threading.Lock()
        self._job: Job | None = None
        self._next_id = 1
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._proc: subprocess.Popen[bytes] | None = None
        if config.enroll_model is not None:
            files.remove_stale_work(config.enroll_model)

    # ------------------------------------------------------------------ requests (HTTP threads)

    def why_not(self) -> str | None:
        """Why enrolment is off, or None when it is on."""
        if self.config.enroll_model is None:
            return (
                "enrolment is off: start the dashboard with --enroll-model DIR (the serve's "
                "model folder on this machine)"
            )
        if self.config.token is None:
            return (
                "enrolment changes the service's model, so it needs the dashboard's access "
                "token: start the dashboard with --token-file FILE (or "
                "WHEELCHAIR_DASHBOARD_TOKEN) and open the page as http://HOST:PORT/#token=TOKEN"
            )
        return None

    def status(self) -> dict[str, Any]:
        """What the page shows: whether enrolment is on, the model folder, the current job."""
        dest = self.config.enroll_model
        with self._lock:
            job = self._job.view() if self._job is not None else None
        return {
            "available": self.why_not() is None,
            "why_not": self.why_not(),
            "model_dir": str(dest) if dest is not None else None,
            "model_classes": files.manifest_classes(dest) if dest is not None else [],
            "max_seconds": self.config.enroll_max_seconds,
            "job": job,
        }

    def thumb(self, job_id: int, index: int) -> bytes | None:
        """A kept view's thumbnail (JPEG), or None."""
        with self._lock:
            job = self._job
            if job is None or job.id != job_id or not 0 <= index < len(job.thumbs):
                return None
            return job.thumbs[index]

    def start(self, body: dict[str, Any]) -> dict[str, Any]:
        """Start recording a pass; the new job's state.

        Raises:
            EnrollRequestError: enrolment is off (403), the request is bad (400), or a job is
                running (409).
        """
        why = self.why_not()
        if why is not None:
            raise EnrollRequestError(403, why)
        label, box, seconds = parse_request(body, self.config.enroll_max_seconds)
        size = files.frame_size(self.state.latest_frame())
        if box is not None and size is not None:
            u1, v1, u2, v2 = box
            if u1 < 0 or v1 < 0 or u2 > size[0] or v2 > size[1]:
                raise EnrollRequestError(
                    400,
                    f"box {u1:g},{v1:g},{u2:g},{v2:g} lies outside the {size[0]}x{size[1]} image",
                )
        dest = self.config.enroll_model
        assert dest is not None  # why_not
        try:
            files.check_destination(dest)
        except files.ModelFolderError as exc:
            raise EnrollRequestError(409, str(exc)) from None
        with self._lock:
            if self._job is not None and self._job.state in BUSY:
                raise EnrollRequestError(409, f"an enrolment is {self._job.state}: wait for it")
            self._drop_job()
            job = Job(
                self._next_id,
                label,
                box,
                seconds,
                files.work_dir(dest, self._next_id),
                files.folder_stamp(dest),
            )
            self._next_id += 1
            self._job = job
        log.info(
            "event=enroll_start job=%d label=%s box=%s seconds=%g", job.id, label, box, seconds
        )
        self._spawn(self._run, job)
        return job.view()

    def confirm(self, job_id: int) -> dict[str, Any]:
        """Put the job's model in the model folder (and ask the service to reload).

        Raises:
            EnrollRequestError: 403 off, 404 no such job, 409 the job is not ready.
        """
        why = self.why_not()
        if why is not None:
            raise EnrollRequestError(403, why)
        with self._lock:
            job = self._job
            if job is None or job.id != job_id:
                raise EnrollRequestError(404, f"no enrolment {job_id}: start one")
            if job.state != "ready":
                raise EnrollRequestError(
                    409, f"enrolment {job_id} is {job.state}, not ready to confirm"
                )
            job.state = "confirming"
        self._spawn(self._confirm, job)
        return job.view()

    def discard(self, job_id: int) -> dict[str, Any]:
        """Forget a job that is not running (its files go).

        Raises:
            EnrollRequestError: 404 no such job, 409 it is running.
        """
        with self._lock:
            job = self._job
            if job is None or job.id != job_id:
                raise EnrollRequestError(404, f"no enrolment {job_id}")
            if job.state in BUSY:
                raise EnrollRequestError(409, f"enrolment {job_id} is {job.state}: wait for it")
            self._drop_job()
        return {"discarded": job_id}

    def close(self) -> None:
        """Stop a running job (its child process too) and remove the work files."""
        self._stop.set()
        proc = self._proc
        if proc is not None:
            stop_child(proc, timeout_s=5.0)
        for t in self._threads:
            t.join(timeout=10)
        with self._lock:
            self._drop_job()

    # ------------------------------------------------------------------ the job (its thread)

    def _spawn(self, target: Callable[[Job], None], job: Job) -> None:
        t = threading.Thread(target=target, args=(job,), name=f"enroll-{job.id}", daemon=True)
        self._threads = [x for x in self._threads if x.is_alive()] + [t]
        t.start()

    def _drop_job(self) -> None:
        """Forget the current job (lock held) and remove its work folder."""
        if self._job is not None:
            shutil.rmtree(self._job.work, ignore_errors=True)
            self._job = None

    def _set(self, job: Job, **fields: Any) -> None:
        with self._lock:
            for k, v in fields.items():
                setattr(job, k, v)

    def _stage(self, job: Job, stage: str, detail: str) -> None:
        with self._lock:
            if job.stages and job.stages[-1][0] == stage and stage == "record":
                job.stages[-1] = (stage, detail)  # the frame count, updated in place
            elif len(job.stages) < MAX_LOG_LINES:
                job.stages.append((stage, detail))

    def _fail(self, job: Job, message: str) -> None:
        log.warning("event=enroll_failed job=%d label=%s error=%r", job.id, job.label, message)
        self._set(job, state="failed", error=message)

    def _run(self, job: Job) -> None:
        try:
            rec = self._record(job)
            if rec is None:
                return
            self._set(job, state="enrolling")
            self._enrol(job, rec)
        except Exception as exc:  # a job never takes the dashboard down
            log.exception("event=enroll_error job=%d", job.id)
            self._fail(job, f"internal error: {exc!r}")

    def _record(self, job: Job) -> Path | None:
        """Write the live frames of ``job.seconds`` into a recording; its path, or None.

        Frames are taken at ``enroll_rate_hz`` and written by a thread of their own through a
        bounded queue: on a loaded machine the PNG encoding lags behind, but the pass keeps
        its frames evenly spaced in time (what the tracker needs); a frame that finds the
        queue full is skipped and counted.
        """
        cfg = self.config
        key = keys.camera_rgbd(cfg.robot)
        self._stage(job, "record", f"{job.seconds:g} s from {key}")
        writer = RecordingWriter(job.work / "pass")
        frames: queue.Queue[RgbdFrame | None] = queue.Queue(maxsize=MAX_QUEUED_FRAMES)
        failed: list[RecordingError] = []
        t = threading.Thread(
            target=self._write_frames, args=(job, writer, frames, failed), daemon=True
        )
        t.start()
        taken, skipped = self._take_frames(job, frames)
        frames.put(None)
        t.join()
        if skipped:
            self._stage(job, "record", f"{writer.frames} frames ({skipped} skipped: disk slow)")
        if failed or self._stop.is_set():
            writer.abort()
            why = f"cannot record the pass: {failed[0]}" if failed else "the dashboard is stopping"
            self._fail(job, why)
            return None
        if writer.frames == 0:
            writer.abort()
            self._fail(job, f"no frame on {key} in {job.seconds:g} s: is the capture running?")
            return None
        log.info("event=enroll_recorded job=%d frames=%d skipped=%d", job.id, taken, skipped)
        return writer.close()

    def _take_frames(self, job: Job, out: queue.Queue[RgbdFrame | None]) -> tuple[int, int]:
        """Put the newest live frame into ``out`` at the rate, for the pass; (taken, skipped)."""
        # A quarter period of slack: frames arriving at the rate itself, with jitter, all count.
        period = 0.75 / self.config.enroll_rate_hz
        t_end = self._clock() + job.seconds
        rev, last = self.state.frame_rev, -math.inf
        taken = skipped = 0
        while self._clock() < t_end and not self._stop.is_set():
            now, new_rev = self._clock(), self.state.frame_rev
            frame = self.state.latest_frame() if new_rev != rev else None
            if frame is None or now - last < period:
                self._stop.wait(0.01)
                continue
            rev, last = new_rev, now
            try:
                out.put_nowait(frame)
                taken += 1
            except queue.Full:
                skipped += 1
        return taken, skipped

    def _write_frames(
        self,
        job: Job,
        writer: RecordingWriter,
        frames: queue.Queue[RgbdFrame | None],
        failed: list[RecordingError],
    ) -> None:
        """The recording's writer thread: frames until None (after a failure, only drained)."""
        while (frame := frames.get()) is not None:
            if failed or self._stop.is_set():
                continue
            try:
                if writer.add_frame(frame):
                    job.colors.append(job.work / "pass" / f"rgb/{frame.stamp_ns / 1e9:.6f}.png")
                    self._set(job, frames=writer.frames)
                    self._stage(job, "record", f"{writer.frames} frames")
            except RecordingError as exc:
                failed.append(exc)

    def _argv(self, job: Job, rec: Path) -> list[str]:
        dest = self.config.enroll_model
        args = ["enroll", "--from", str(rec), "--out", str(job.work / "model"), "--json"]
        if dest is not None and files.is_model(dest):
            args += ["--model", str(dest)]
        if job.box is not None:
            args += ["--box", ",".join(f"{v:.1f}" for v in job.box)]
        # The label after "--": never read as an option, whatever it is.
        return perception_argv(*args, "--log-level", "WARNING", "--", job.label)

    def _enrol(self, job: Job, rec: Path) -> None:
        """Run ``perception enroll`` on the recording; the job is ``ready`` or ``failed``."""
        self._stage(job, "enroll", "starting perception enroll")
        proc = subprocess.Popen(
            self._argv(job, rec),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            stdin=subprocess.DEVNULL,
            env=unbuffered_env(),
        )
        self._proc = proc
        out: list[bytes] = []
        reader = threading.Thread(target=lambda: out.append(proc.stdout.read()), daemon=True)  # type: ignore[union-attr]
        reader.start()
        timed_out = threading.Event()

        def too_long() -> None:
            timed_out.set()
            stop_child(proc)

        timer = threading.Timer(self.config.enroll_timeout_s, too_long)
        timer.start()
        errors: list[str] = []
        try:
            assert proc.stderr is not None
            for raw in proc.stderr:
                self._child_line(job, raw.decode("utf-8", "replace").rstrip(), errors)
            code = proc.wait()
        finally:
            timer.cancel()
            reader.join(timeout=10)
            self._proc = None
        if code != 0:
            why = errors[-1] if errors else f"perception enroll exited with {code}"
            if timed_out.is_set():
                why = f"perception enroll did not finish within {self.config.enroll_timeout_s:g} s"
            elif self._stop.is_set():
                why = "the dashboard is stopping"
            self._fail(job, why)
            return
        try:
            summary = json.loads(b"".join(out).decode().strip().splitlines()[-1])
        except (ValueError, IndexError):
            self._fail(job, "perception enroll printed no summary")
            return
        thumbs = []
        for view in summary.get("kept", []):
            i = view.get("frame")
            if isinstance(i, int) and 0 <= i < len(job.colors):
                t = files.thumbnail(job.colors[i], view)
                if t is not None:
                    thumbs.append(t)
        self._set(job, summary=summary, thumbs=thumbs, state="ready")
        self._stage(job, "ready", f"{summary.get('views')} views kept: confirm to use them")
        log.info("event=enroll_ready job=%d label=%s views=%s", job.id, job.label, len(thumbs))

    def _child_line(self, job: Job, line: str, errors: list[str]) -> None:
        """One stderr line of the enroll command: a stage, a warning or an error."""
        m = re.match(r"\[(\w+)\] (.*)", line)
        if m:
            self._stage(job, m.group(1), m.group(2))
            return
        for kind in ("warning", "error"):
            prefix = f"perception enroll: {kind}: "
            if line.startswith(prefix):
                if kind == "warning":
                    with self._lock:
                        if len(job.warnings) < MAX_LOG_LINES:
                            job.warnings.append(line[len(prefix) :])
                else:
                    errors.append(line[len(prefix) :])
                return
        if line.strip():
            log.info("event=enroll_output job=%d line=%r", job.id, line[:300])

    def _confirm(self, job: Job) -> None:
        """Swap the staged model into the model folder, then ask the service to reload."""
        dest = self.config.enroll_model
        assert dest is not None
        try:
            if files.folder_stamp(dest) != job.base_stamp:
                raise files.ModelFolderError(
                    f"{dest} changed since this enrolment started (another model was written "
                    "there): enrol again so that its classes are kept"
                )
            files.swap_in(job.work / "model", dest, job.work)
        except files.ModelFolderError as exc:
            self._fail(job, str(exc))
            return
        mid = files.model_id(dest)
        self._set(job, model_id=mid)
        self._stage(job, "written", f"{dest} ({mid})")
        log.info(
            "event=enroll_confirmed job=%d label=%s dir=%s model=%s", job.id, job.label, dest, mid
        )
        if self.config.enroll_reload and self.session is not None:
            self._stage(job, "reload", "asking the service to switch")
            reply = request_reload(
                self.session, self.config.robot, self.config.enroll_reload_timeout_s
            )
            self._set(job, reload=reply)
            self._stage(job, "reload", reply["text"])
        shutil.rmtree(job.work, ignore_errors=True)  # the thumbnails are in memory
        self._set(job, state="done")
