"""The tracking worker's loop when its 3D helpers die, and the parent's worker timeout clock.

No processes: the loop runs on real pipes with stand-in helpers and pipeline, so each case
(a helper restarted before its death was read, both helpers dying while a frame arrives) is
set up exactly instead of hoped for under load.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import threading
from typing import Any

import numpy as np
import pytest
from wheelchair_perception.schemas.detections import DetectionSet
from wheelchair_perception.schemas.frames import CameraIntrinsics, RgbdFrame
from wheelchair_perception.schemas.wire import decode, encode
from wheelchair_perception.service.daemon import handles
from wheelchair_perception.service.daemon.config import ServeConfig
from wheelchair_perception.service.daemon.handles import WorkerHandle, thread_delays
from wheelchair_perception.service.daemon.workers import JOB_TRACK, TAG_RESULT, _TrackLoop

#: Every wait on a pipe here: the loop answers in microseconds; this only bounds a failure.
PIPE_S = 10.0


class FakeHelper:
    """A LocateHelper stand-in: a pipe whose far end the test holds.

    ``dead`` set: the next ``ready()`` finds the process gone and starts a new one in its place
    (a new pipe, not ready yet), as ``LocateHelper._ensure`` does when ``is_alive()`` is False.
    """

    def __init__(self) -> None:
        self.conn: Any
        self.conn, self.far = mp.Pipe()
        self.dead = False
        self.restarted = False

    def ready(self) -> bool:
        if self.dead:
            self.conn.close()
            self.conn, self.far = mp.Pipe()
            self.dead, self.restarted = False, True
            return False
        return not self.restarted  # the new process is still importing

    def send(self, frame: RgbdFrame, dets2d: list[Any]) -> bool:
        self.conn.send_bytes(json.dumps([d["label"] for d in dets2d]).encode())
        return True

    def receive(self) -> list[Any] | None:
        try:
            return [(r, {}) for r in json.loads(self.conn.recv_bytes())]
        except (EOFError, OSError):
            self.conn.close()
            self.conn = None
            return None

    def answer(self) -> None:
        """The helper's side: read one request, answer each object as located there."""
        assert self.far.poll(PIPE_S), "no request reached the helper"
        labels = json.loads(self.far.recv_bytes())
        self.far.send_bytes(json.dumps([f"helper.{label}" for label in labels]).encode())


class FakePipeline:
    """Located objects are strings naming where: ``local.<label>`` or ``helper.<label>``."""

    geometry = False  # no structure detectors: only the objects' 3D stage is under test

    def geometry_on(self, frame: RgbdFrame) -> bool:
        return False

    def prepare_3d(self, frame: RgbdFrame) -> str:
        return "prepared"

    def locate_one(self, prepared: str, det: dict[str, Any]) -> tuple[str, dict[str, float]]:
        return f"local.{det['label']}", {}

    def assemble(
        self,
        frame: RgbdFrame,
        results: list[tuple[str, dict[str, float]]],
        timings: dict[str, float],
        t0: float,
        t3: float,
        structures: Any = None,
    ) -> DetectionSet:
        # Where each object was located goes out in timings_ms (a DetectionSet has no room
        # for strings elsewhere); None: an object nobody located.
        located = {str(r[0] if r else r): 1.0 for r in results}
        return DetectionSet(
            seq=frame.seq, stamp_ns=frame.stamp_ns, timings_ms={"total": 1.0, **located}
        )


class FakeTracked:
    """Every frame has two tracked objects, ``a`` and ``b``; those of ``carry`` have their
    boxes carried (``carried.<label>``), the others are located (and reported to
    :meth:`located`, in ``told``)."""

    pipeline = FakePipeline()

    def __init__(self, carry: frozenset[str] = frozenset()) -> None:
        self.carry = carry
        self.told: list[tuple[int, str]] = []

    def track(self, frame: RgbdFrame) -> list[dict[str, Any]]:
        return [{"label": label, "corners_px": [[0, 0]] * 4} for label in ("a", "b")]

    def plan_3d(
        self, frame: RgbdFrame, dets2d: list[dict[str, Any]], timings: dict[str, float]
    ) -> tuple[dict[int, str], list[int]]:
        carried = {
            i: f"carried.{d['label']}" for i, d in enumerate(dets2d) if d["label"] in self.carry
        }
        return carried, [i for i in range(len(dets2d)) if i not in carried]

    def located(self, frame: RgbdFrame, det2d: dict[str, Any], detection: Any) -> None:
        self.told.append((frame.seq, str(detection)))


def _frame(seq: int) -> bytes:
    intr = CameraIntrinsics(fx=4.0, fy=4.0, cx=2.0, cy=2.0, width=4, height=4)
    frame = RgbdFrame.from_arrays(
        np.zeros((4, 4, 3), np.uint8), np.zeros((4, 4), np.uint16), intr, seq=seq, stamp_ns=seq
    )
    return encode(frame)


class Worker:
    """A _TrackLoop on real pipes: the test is its parent and its helpers' far ends."""

    def __init__(self, tracked: FakeTracked | None = None) -> None:
        self.parent, worker_end = mp.Pipe()
        self.helpers = [FakeHelper(), FakeHelper()]
        self.tracked = tracked or FakeTracked()
        self.loop = _TrackLoop(worker_end, ServeConfig(), 0, self.tracked, self.helpers)  # type: ignore[arg-type]
        self.error: BaseException | None = None
        self.thread: threading.Thread | None = None

    def frame(self, seq: int) -> None:
        self.parent.send_bytes(JOB_TRACK)
        self.parent.send_bytes(_frame(seq))

    def run(self) -> None:
        def target() -> None:
            try:
                self.loop.run()
            except BaseException as exc:  # the worker process would die of it
                self.error = exc

        self.thread = threading.Thread(target=target, daemon=True)
        self.thread.start()

    def result(self) -> tuple[int, set[str]]:
        """The next frame's answer: its seq, and where each of its objects was located."""
        assert self.parent.poll(PIPE_S), f"no answer from the worker (error: {self.error!r})"
        msg = self.parent.recv_bytes()
        assert msg[:1] == TAG_RESULT, msg[:200]
        ds = decode(msg[1:], DetectionSet)
        return ds.seq, set(ds.timings_ms) - {"total"}

    def stop(self) -> None:
        self.parent.send_bytes(b"")
        assert self.thread is not None
        self.thread.join(PIPE_S)
        assert not self.thread.is_alive()
        assert self.error is None, repr(self.error)


def test_shares_of_a_restarted_helper_are_located_by_the_worker() -> None:
    """Helper A found dead by ready() (a new process started) before its pipe's EOF was read:
    its share of frame 1 will never be answered, so the worker locates it."""
    w = Worker()
    a, b = w.helpers
    w.frame(1)
    assert w.loop.on_parent()  # frame 1: object a to helper A, b to helper B
    b.answer()
    a.dead = True
    w.frame(2)  # A is replaced when frame 2 comes: both its objects go to B
    w.run()
    b.answer()
    assert w.result() == (1, {"local.a", "helper.b"})
    assert w.result() == (2, {"helper.a", "helper.b"})
    w.stop()


def test_a_carried_box_goes_to_no_helper_and_the_located_ones_are_told_in_frame_order() -> None:
    """An object whose box is carried into the frame is not located again; the results of
    those located are handed back (the keyframes later frames carry from) as frames leave."""
    w = Worker(FakeTracked(carry=frozenset({"a"})))
    a, b = w.helpers
    for seq in (1, 2):
        w.frame(seq)
        assert w.loop.on_parent()
    asked = []
    for h in (a, b):  # least busy first: frame 1's share to one helper, frame 2's to the other
        while h.far.poll(0.0):
            labels = json.loads(h.far.recv_bytes())
            asked.append(labels)
            h.far.send_bytes(json.dumps([f"helper.{x}" for x in labels]).encode())
    assert asked == [["b"], ["b"]], "a carried box is sent to no helper"
    w.run()
    assert w.result() == (1, {"carried.a", "helper.b"})
    assert w.result() == (2, {"carried.a", "helper.b"})
    w.stop()
    assert w.tracked.told == [(1, "helper.b"), (2, "helper.b")]


def test_both_helpers_killed_while_a_frame_arrives() -> None:
    """Both helpers die (EOF on their pipes) and a frame comes in the same wait: handling the
    frame restarts them, and their old pipes, still in the ready list, are not read."""
    w = Worker()
    w.frame(1)
    assert w.loop.on_parent()
    for h in w.helpers:
        h.far.close()  # SIGKILL
        h.dead = True
    w.frame(2)
    w.run()
    assert w.result() == (1, {"local.a", "local.b"})
    assert w.result() == (2, {"local.a", "local.b"})
    w.stop()


def test_a_helper_dying_returns_all_its_shares_in_frame_order() -> None:
    """A helper with shares of three frames dies: each frame is answered, in order."""
    w = Worker()
    a, b = w.helpers
    for seq in (1, 2, 3):
        w.frame(seq)
        assert w.loop.on_parent()
    for _ in range(3):
        b.answer()
    a.far.close()
    w.run()
    for seq in (1, 2, 3):
        assert w.result() == (seq, {"local.a", "helper.b"})
    w.stop()


def _handle(monkeypatch: pytest.MonkeyPatch, readings: list[dict[int, int]]) -> WorkerHandle:
    """A handle whose thread_delays readings (tid → ns) come from ``readings`` in turn."""
    it = iter(readings)
    monkeypatch.setattr(handles, "thread_delays", lambda pid: next(it))

    class Proc:
        pid = 1234

    w = WorkerHandle(index=0, proc=Proc(), conn=None)
    w.give(1)  # the first reading: the frame's clock starts
    return w


def test_a_child_that_ends_keeps_its_wait(monkeypatch: pytest.MonkeyPatch) -> None:
    """A 3D helper that had waited 100 s for a CPU in its life is killed: the worker's frame
    is still credited with the CPU wait since it was sent (the total dropped by 100 s, and the
    worker was timed on wall time and replaced)."""
    s = 10**9
    w = _handle(
        monkeypatch,
        [
            {1: 5 * s, 2: 100 * s},  # sent: worker thread 1, helper 2
            {1: 6 * s, 2: 103 * s},  # 1 s and 3 s waited
            {1: 8 * s, 3: 1 * s},  # helper 2 killed, its replacement 3 has waited 1 s
        ],
    )
    assert w.waited_s() == pytest.approx(1 + 3)
    assert w.waited_s() == pytest.approx(3 + 3 + 1)


def test_the_clock_restarts_with_the_next_frame(monkeypatch: pytest.MonkeyPatch) -> None:
    s = 10**9
    w = _handle(monkeypatch, [{1: 5 * s}, {1: 9 * s}, {1: 9 * s}, {1: 10 * s}])
    assert w.waited_s() == pytest.approx(4)
    w.give(2)
    assert w.take() == 1  # frame 2 becomes the oldest: its clock starts (reading 3)
    assert w.waited_s() == pytest.approx(1)


def test_thread_delays_reads_this_process() -> None:
    delays = thread_delays(os.getpid())
    assert threading.get_native_id() in delays
    assert all(v >= 0 for v in delays.values())
    assert thread_delays(None) == {}
