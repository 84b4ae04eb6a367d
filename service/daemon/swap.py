"""A new model in a running service: loaded by fresh workers, switched to when they are ready.

The service watches its model folder (``manifest.json``'s inode, size and mtime, polled with
the metrics, ``ServeConfig.watch_model``). ``perception enroll`` and ``perception train``
replace a model folder by renaming a complete one into place, so a changed stamp is a complete
model. Then, for every worker that holds the 2D model (the recognizers in tracked mode, every
worker in full mode), a candidate process is started on the same folder beside it. A candidate
takes its worker's place when it reports ready; the old one gets no new frame, finishes those it
holds (their results are published in order, by ticket, as always) and is stopped. Frames keep
flowing to the old workers until then, so the swap neither drops nor reorders frames. A
candidate that fails to load (or dies first) is counted in ``Metrics.errors["model_reload"]``,
logged with the error, and every candidate of that swap is stopped: the old model keeps
running, and the next change of the folder is tried again.

The same swap is asked for on the control key ``…/perception/control/reload``
(``service/daemon/control.py``): :meth:`ModelSwap.request` starts it on the service's own
folder or another one under the allowed root, and calls each requester back with a
:class:`ReloadReply` after the switch or the failure. A candidate that is not ready within
``ServeConfig.reload_timeout_s`` fails the swap like one that could not load. After a switch to
another folder, that folder is the one watched and the one a replacement worker loads.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from wheelchair_perception.schemas.control import ReloadReply

from .handles import WorkerHandle

if TYPE_CHECKING:
    from .loop import PerceptionService

log = logging.getLogger(__name__)

#: A retired worker is killed when it has not exited this long after being told to, s.
RETIRE_GRACE_S = 5.0

#: Called once with the outcome of a requested swap (from the event loop).
ReplyFn = Callable[[ReloadReply], None]


def model_stamp(model_dir: Path) -> tuple[int, int, int] | None:
    """(inode, size, mtime_ns) of the model's manifest; None when it cannot be read."""
    try:
        st = os.stat(model_dir / "manifest.json")
    except OSError:
        return None
    return st.st_ino, st.st_size, st.st_mtime_ns


def model_id(model_dir: Path) -> str | None:
    """``<folder name>@<first 12 hex digits of manifest.json's SHA-256>``; None if unreadable.

    Names the model that serves in a :class:`ReloadReply`: the folder alone does not change when
    ``enroll`` renames a new model into its place.
    """
    try:
        digest = hashlib.sha256((model_dir / "manifest.json").read_bytes()).hexdigest()
    except OSError:
        return None
    return f"{model_dir.name}@{digest[:12]}"


class ModelSwap:
    """The model swap of one service (see the module)."""

    def __init__(self, service: PerceptionService, model_dir: Path, *, watch: bool = True) -> None:
        self.service = service
        self.model_dir = model_dir
        self.watch = watch
        self.stamp = model_stamp(model_dir)
        self.model_id = model_id(model_dir)
        #: The folder the candidates load, and when they were started (monotonic s).
        self.target: Path | None = None
        self.started = 0.0
        #: Requesters of the swap in flight, answered when it ends.
        self.waiters: list[ReplyFn] = []
        #: Candidate → the worker it replaces.
        self.candidates: dict[int, tuple[WorkerHandle, WorkerHandle]] = {}
        #: Replaced workers finishing their frames: since when, and when told to stop.
        self.retiring: dict[int, tuple[WorkerHandle, float, float | None]] = {}
        self.swaps = 0

    # -- the service's hooks -----------------------------------------------------------------

    def poll(self) -> None:
        """From housekeeping: start a swap when the folder changed; reap retired workers."""
        self._reap()
        if self.candidates:
            limit = self.service.config.reload_timeout_s
            if time.monotonic() - self.started > limit:
                self._fail(None, f"the new workers were not ready within {limit:g} s")
            return
        if not self.watch:
            return
        stamp = model_stamp(self.model_dir)
        if stamp is None or stamp == self.stamp:
            return
        self.stamp = stamp
        log.info("event=model_changed dir=%s", self.model_dir)
        self._start(self.model_dir)

    def request(self, model_dir: Path, reply: ReplyFn, requested_by: str = "") -> None:
        """A swap asked for on the control key: ``reply`` is called once, when it ends.

        Args:
            model_dir: the model folder to load, already checked by the caller (control.py).
            reply: called with the outcome (on the event loop).
            requested_by: who asked, for the log.
        """
        if self.candidates:
            if self.target is not None and model_dir.resolve() == self.target.resolve():
                self.waiters.append(reply)  # the swap in flight is the one asked for
                return
            reply(self._reply(False, f"a swap to {self.target} is in progress; ask again later"))
            return
        log.info("event=reload_requested dir=%s by=%r", model_dir, requested_by)
        self.waiters.append(reply)
        if model_dir.resolve() == self.model_dir.resolve():
            self.stamp = model_stamp(self.model_dir)  # the watch need not start it again
        self._start(model_dir)

    def _start(self, model_dir: Path) -> None:
        s = self.service
        olds = [w for w in s.workers if w.role in ("recognize", "full")]
        log.info("event=model_swap_start dir=%s workers=%d", model_dir, len(olds))
        self.target, self.started = model_dir, time.monotonic()
        for old in olds:
            cand = s._spawn(old.index, str(model_dir))
            self.candidates[id(cand)] = (cand, old)
            if s.config.reload_nice and cand.proc.pid is not None:
                # Its main thread, before its imports start others (they inherit it).
                with contextlib.suppress(OSError):
                    os.setpriority(os.PRIO_PROCESS, cand.proc.pid, s.config.reload_nice)
        if not self.candidates:
            self._fail(None, "no worker holds the 2D model")

    def owns(self, w: WorkerHandle) -> bool:
        """Whether ``w`` is a candidate (its messages are the swap's, not the service's)."""
        return id(w) in self.candidates

    def on_candidate(self, w: WorkerHandle, ready: bool, error: str) -> None:
        """A candidate's first message: ready (it takes its worker's place) or an error."""
        cand, old = self.candidates.pop(id(w))
        s = self.service
        if not ready:
            with contextlib.suppress(ValueError, AttributeError):
                error = str(json.loads(error).get("error", error))  # the worker's TAG_ERROR body
            self._fail(cand, error)
            return
        cand.ready = True
        s._declare_worker(cand)
        if old in s.workers:
            s.workers[s.workers.index(old)] = cand
            self.retiring[id(old)] = (old, time.monotonic(), None)
        else:  # the old one died meanwhile and was replaced: the candidate is not needed
            self._stop(cand)
            self.candidates.pop(id(cand), None)
        log.info("event=model_worker_swapped index=%d pid=%s", cand.index, cand.proc.pid)
        self._reap()
        if not self.candidates:
            self._switched()
        s._idle.set()

    def after_message(self, w: WorkerHandle) -> None:
        """After a retiring worker's result: stop it once it holds nothing."""
        if id(w) in self.retiring:
            self._reap()

    def lost(self, w: WorkerHandle, why: str) -> bool:
        """A candidate or retiring worker's pipe closed; True when it was one of them."""
        if id(w) in self.candidates:
            self.candidates.pop(id(w))
            self._fail(w, f"the new worker exited before it was ready ({why})")
            return True
        if id(w) in self.retiring:
            self.retiring.pop(id(w))
            self._close(w)
            while w.held:  # what it still held is abandoned (in order), as for any lost worker
                self.service._complete(w.take(), None)
            return True
        return False

    def close(self) -> None:
        """At shutdown: every candidate and retiring worker is stopped."""
        spares = [c for c, _ in self.candidates.values()]
        spares += [w for w, _, _ in self.retiring.values()]
        if self.candidates:
            self._answer(self._reply(False, "the service is stopping"))
        self.candidates.clear()
        self.retiring.clear()
        for w in spares:
            self._stop(w)
            with contextlib.suppress(Exception):
                w.proc.join(RETIRE_GRACE_S)

    # -- inside ------------------------------------------------------------------------------

    def _switched(self) -> None:
        """Every candidate serves: the target is the model now (and the folder watched)."""
        s = self.service
        target = self.target or self.model_dir
        self.swaps += 1
        if target.resolve() != self.model_dir.resolve():
            # Replacement workers load the new folder, and the watch follows it.
            self.model_dir = target
            self.stamp = model_stamp(target)
            s.config = s.config.model_copy(update={"model": target})
        self.model_id = model_id(target)
        log.info(
            "event=model_swapped dir=%s model_id=%s swaps=%d", target, self.model_id, self.swaps
        )
        self.target = None
        self._answer(
            ReloadReply(ok=True, model_id=self.model_id, error=None, switched_ns=time.time_ns())
        )

    def _reply(self, ok: bool, error: str | None) -> ReloadReply:
        return ReloadReply(ok=ok, model_id=self.model_id, error=error, switched_ns=None)

    def _answer(self, reply: ReloadReply) -> None:
        waiters, self.waiters = self.waiters, []
        for fn in waiters:
            try:
                fn(reply)
            except Exception:  # one requester's failed reply must not stop the others'
                log.exception("event=reload_reply_failed")

    def _fail(self, cand: WorkerHandle | None, error: str) -> None:
        s = self.service
        s.stats.errors["model_reload"] += 1
        log.error("event=model_reload_failed dir=%s error=%r", self.target, error)
        if cand is not None:
            self._stop(cand)
        for other, _ in list(self.candidates.values()):
            self._stop(other)
        self.candidates.clear()
        self.target = None
        # Bounded: the reply travels in a message of at most 2048 characters.
        self._answer(self._reply(False, f"the new model failed to load: {error}"[:2000]))

    def _reap(self) -> None:
        now = time.monotonic()
        timeout = self.service.config.result_timeout_s
        for key, (w, since, told) in list(self.retiring.items()):
            if told is None:
                if w.ticket is None and w.held == 0:
                    with contextlib.suppress(OSError):
                        w.conn.send_bytes(b"")  # the worker's stop message
                    self.retiring[key] = (w, since, now)
                elif now - since > timeout:  # hung on its last frames: they are abandoned
                    log.error("event=retired_worker_timeout index=%d", w.index)
                    w.proc.kill()
                    self.lost(w, "timeout")
            elif not w.proc.is_alive() or now - told > RETIRE_GRACE_S:
                if w.proc.is_alive():
                    w.proc.kill()
                self.retiring.pop(key)
                self._close(w)

    def _stop(self, w: WorkerHandle) -> None:
        self._close(w)
        with contextlib.suppress(OSError, ValueError):
            w.proc.kill()

    def _close(self, w: WorkerHandle) -> None:
        s = self.service
        with contextlib.suppress(ValueError, OSError):
            s._loop.remove_reader(w.conn.fileno())
        with contextlib.suppress(OSError):
            w.conn.close()
        if w.token is not None:
            w.token.undeclare()
            w.token = None
