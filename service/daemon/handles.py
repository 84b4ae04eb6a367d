"""The parent's view of a worker process: the frames it holds, and how long it has been silent.

A worker silent ``result_timeout_s`` on a frame is replaced, but time its threads spent
runnable and waiting for a CPU does not count (a loaded machine makes it slow, not hung). That
wait is read per thread from Linux ``schedstat``, for the worker and its descendants (the
tracking worker's 3D helpers, which do its work while it waits, and the forkserver that starts
them).
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Literal

Role = Literal["full", "track", "recognize"]

#: What a forkserver imports before it forks workers (``PERCEPTION_WORKER_START=forkserver``):
#: what every worker and 3D helper imports before its role's own modules. Not scikit-learn or
#: SciPy (only the recognizer uses them) nor Open3D (only its backend).
WORKER_PRELOAD = (
    "numpy",
    "cv2",
    "pydantic",
    "threadpoolctl",
    "wheelchair_perception.service.daemon.workers",
    "wheelchair_perception.service.pipeline",
    "wheelchair_perception.service.vision2d.quadtrack",
    "wheelchair_perception.service.vision3d.locate",
)


def name_process(name: str) -> None:
    """Name this process for ``ps``/``top`` (``/proc/self/comm``, at most 15 bytes).

    Spawned workers all show the same ``spawn_main`` command line (forked ones the
    forkserver's); the name tells them apart (``perception-w0``, ``perception-3d``).
    Nothing happens without procfs.
    """
    with contextlib.suppress(OSError), open("/proc/self/comm", "w") as fh:
        fh.write(name[:15])


def worker_context() -> Any:
    """The multiprocessing context workers and 3D helpers start from: ``spawn`` by default.

    ``PERCEPTION_WORKER_START=forkserver`` starts them from a forkserver that has imported
    :data:`WORKER_PRELOAD` (never ``fork``: the parent holds Zenoh's threads and an asyncio
    loop). Measured with ``perception bench memory`` (10 classes, docs/PERFORMANCE.md): each
    forked process shares 7–13 MB more than a spawned one, but each forkserver (the parent's,
    and the tracking worker's for its helpers) holds about 29 MB PSS of its own, so the daemon
    as a whole used 6–20 MB more PSS and 58–74 MB more RSS; spawn stays the default.
    """
    method = os.environ.get("PERCEPTION_WORKER_START", "spawn")
    if method not in ("forkserver", "spawn"):  # a comparison knob (bench memory)
        raise ValueError(f"PERCEPTION_WORKER_START={method!r}: expected forkserver or spawn")
    ctx = mp.get_context(method)
    if method == "forkserver":
        ctx.set_forkserver_preload(list(WORKER_PRELOAD))
    return ctx


def _thread_delays(pid: int | str, out: dict[int, int], children: list[str] | None) -> None:
    """Add each thread of ``pid`` to ``out`` (thread id → CPU wait, ns); its children too."""
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except OSError:  # the process ended
        return
    for tid in tids:
        try:
            with open(f"/proc/{pid}/task/{tid}/schedstat") as f:
                out[int(tid)] = int(f.read().split()[1])
            if children is not None:
                with open(f"/proc/{pid}/task/{tid}/children") as f:
                    children += f.read().split()
        except (OSError, ValueError, IndexError):  # a thread that just ended
            continue


def thread_delays(pid: int | None) -> dict[int, int]:
    """CPU wait of every thread of process ``pid`` and of its descendants, ns, by thread id.

    Empty where it cannot be read (no procfs, the process ended): timeouts then fall back to
    wall time.
    """
    out: dict[int, int] = {}
    if pid is None:
        return out
    # Its descendants, not only its children: a worker's 3D helpers are its forkserver's.
    todo: list[str] = []
    _thread_delays(pid, out, todo)
    for _ in range(64):  # bounded: a worker's tree is two levels deep
        if not todo:
            break
        found: list[str] = []
        for child in todo:
            with contextlib.suppress(ValueError):
                _thread_delays(child, out, found)
        todo = found
    return out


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
    killed: bool = False
    token: Any = None
    more: deque[int] = field(default_factory=deque)  # later frames it holds (tracking worker)
    # Each thread's CPU wait (thread id → ns) when the oldest frame's clock started, and as
    # last read since: a thread that ended (a killed 3D helper) keeps the wait it had.
    delay_at_send: dict[int, int] = field(default_factory=dict)
    delay_seen: dict[int, int] = field(default_factory=dict)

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
        self.delay_at_send = thread_delays(self.proc.pid)
        self.delay_seen = dict(self.delay_at_send)

    def waited_s(self) -> float:
        """Time its threads (and its children's) waited for a CPU since :meth:`mark_sent`, s.

        Per thread: the total over the threads alive drops by everything a thread ever waited
        when it ends, so a 3D helper killed after minutes on a loaded machine took minutes
        off the total and its worker was timed on wall time (and replaced). A thread that
        ends between two readings (one a second, from the service's housekeeping) takes at
        most that second's wait with it; a thread started since counts from zero.
        """
        self.delay_seen.update(thread_delays(self.proc.pid))
        base = self.delay_at_send
        ns = sum(max(0, v - base.get(tid, 0)) for tid, v in self.delay_seen.items())
        return ns / 1e9

    def silent_s(self, now: float) -> float:
        """How long it has been on its oldest frame, less the time it waited for a CPU, s."""
        return now - self.sent_at - self.waited_s()

    @property
    def held(self) -> int:
        """Frames it holds."""
        return (self.ticket is not None) + len(self.more)
