"""The cluster's result ordering (:class:`Sequencer`, :func:`owner`) and frame slot."""

from __future__ import annotations

import asyncio
import logging
from collections import Counter, deque
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

from wheelchair_perception.plumbing.slots import LatestSlot
from wheelchair_perception.schemas.detections import DetectionSet

log = logging.getLogger(__name__)


def owner(members: tuple[str, ...], seq: int) -> str | None:
    """The member that processes frame ``seq``: ``members[seq % n]`` of the sorted live ids."""
    return members[seq % len(members)] if members else None


@dataclass
class Expected:
    """A frame the sequencer saw on the camera key and expects a result for."""

    owner: str
    stamp_ns: int
    takeover: bool = False


class Sequencer:
    """Orders the members' results by frame seq; pure (times are passed in, no I/O).

    Every member keeps one: the leader releases from it, the others keep it in step with what
    the leader published (``sync``) so that any of them can take over. A missing frame holds
    back newer results until its result arrives, its owner has delivered a newer frame of its
    own share (owners process their share in order, so it was dropped or refused there), or
    ``reorder_timeout_ms`` has passed since it started holding the stream back.
    """

    def __init__(self, reorder_timeout_ms: float = 1000.0, max_buffered: int = 512) -> None:
        self.timeout_ns = int(reorder_timeout_ms * 1e6)
        self.max_buffered = max_buffered
        self.released_seq: int | None = None
        self.released_stamp_ns = 0
        self.buffer: dict[int, DetectionSet] = {}
        self.expected: dict[int, Expected] = {}
        self.watermark: dict[str, int] = {}
        self.counts: Counter[str] = Counter()
        self._recent: deque[int] = deque(maxlen=256)
        self._blocked_since: int | None = None

    # -- inputs --------------------------------------------------------------------------------

    def expect(self, seq: int, stamp_ns: int, member: str | None) -> None:
        """A camera frame was seen; ``member`` is its owner under the current view."""
        if self.released_seq is None:
            self.released_seq, self.released_stamp_ns = seq - 1, stamp_ns - 1
        elif seq <= self.released_seq and stamp_ns > self.released_stamp_ns:
            self._restart(seq)
        if member is None or seq <= self.released_seq or seq in self.buffer:
            return
        self.expected[seq] = Expected(member, stamp_ns)
        while len(self.expected) > self.max_buffered:
            self.expected.pop(min(self.expected))
            self.counts["overflow"] += 1

    def add(self, member: str, ds: DetectionSet) -> bool:
        """A member's result; False when it comes too late or twice."""
        seq = ds.seq
        if self.released_seq is None:
            self.released_seq, self.released_stamp_ns = seq - 1, ds.stamp_ns - 1
        self.watermark[member] = max(self.watermark.get(member, -1), seq)
        if seq <= self.released_seq:
            self.counts["duplicate" if seq in self._recent else "late"] += 1
            return False
        if seq in self.buffer:
            self.counts["duplicate"] += 1
            return False
        self.buffer[seq] = ds
        while len(self.buffer) > self.max_buffered:
            self.buffer.pop(min(self.buffer))
            self.counts["overflow"] += 1
        return True

    def sync(self, seq: int, stamp_ns: int) -> None:
        """The leader published frame ``seq`` (followers call this)."""
        if self.released_seq is not None and seq <= self.released_seq:
            if stamp_ns <= self.released_stamp_ns:
                return
            self._restart(seq)
        self._advance(seq, stamp_ns)

    def reassign(
        self, departed: Iterable[str], members: tuple[str, ...], now_ns: int, max_age_ns: int
    ) -> list[tuple[int, str]]:
        """Members left: their expected frames go to the survivors (``owner`` of the new view).

        Frames older than ``max_age_ns`` would be refused at dispatch: they are given up now.
        Returns ``(seq, new owner)`` of each frame to take over, in seq order.
        """
        gone = set(departed)
        out: list[tuple[int, str]] = []
        for seq in sorted(self.expected):
            e = self.expected[seq]
            if e.owner not in gone:
                continue
            new = owner(members, seq)
            if new is None or now_ns - e.stamp_ns > max_age_ns:
                del self.expected[seq]
                self.counts["gap"] += 1
                continue
            e.owner, e.takeover = new, True
            out.append((seq, new))
        for m in gone:
            self.watermark.pop(m, None)
        self._blocked_since = None  # a fresh wait for the takeover results
        return out

    # -- output --------------------------------------------------------------------------------

    def release(self, now_ns: int) -> list[DetectionSet]:
        """The results that may leave now, in seq order (the leader calls this).

        Args:
            now_ns: a monotonic clock, ns (the reorder timeout never follows wall-clock steps).
        """
        out: list[DetectionSet] = []
        while self.buffer:
            seq = min(self.buffer)
            blockers = [u for u in self.expected if u < seq]
            live = []
            for u in blockers:
                e = self.expected[u]
                if not e.takeover and self.watermark.get(e.owner, -1) > u:
                    del self.expected[u]  # its owner moved past it: dropped or refused there
                    self.counts["passed"] += 1
                else:
                    live.append(u)
            if live:
                if self._blocked_since is None:
                    self._blocked_since = now_ns
                if now_ns - self._blocked_since < self.timeout_ns:
                    break
                for u in live:
                    del self.expected[u]
                self.counts["gap"] += len(live)
            ds = self.buffer.pop(seq)
            self._advance(seq, ds.stamp_ns)
            out.append(ds)
        return out

    def waiting(self) -> int:
        """Results held back now."""
        return len(self.buffer)

    # -- internals -----------------------------------------------------------------------------

    def _advance(self, seq: int, stamp_ns: int) -> None:
        self.released_seq, self.released_stamp_ns = seq, stamp_ns
        self._recent.append(seq)
        self._blocked_since = None
        for s in [s for s in self.buffer if s <= seq]:
            del self.buffer[s]
        for s in [s for s in self.expected if s <= seq]:
            del self.expected[s]

    def _restart(self, seq: int) -> None:
        # A newer frame with a lower seq: the capture restarted and counts from 0 again.
        log.info("event=cluster_capture_restart seq=%d after=%s", seq, self.released_seq)
        self.counts["restart"] += 1
        self.buffer.clear()
        self.expected.clear()
        self.watermark.clear()
        self._recent.clear()
        self.released_seq, self.released_stamp_ns = seq - 1, 0
        self._blocked_since = None


class TakeoverSlot(LatestSlot):
    """:class:`LatestSlot` (latest-frame-wins, capacity 1) plus a FIFO of takeover frames.

    Frames taken over from a departed member are served first: they are older than anything in
    the slot, and the sequencer holds newer results back until they are done.
    """

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        super().__init__(loop, capacity=1)
        self._takeover: deque[Any] = deque()

    def put_takeover(self, item: Any) -> None:
        """Queue a taken-over frame (event-loop thread)."""
        self._takeover.append(item)
        self._event.set()

    @property
    def depth(self) -> int:
        """Items waiting."""
        return len(self._items) + len(self._takeover)

    async def get(self) -> Any:
        """A taken-over frame, else the newest frame, waiting for one."""
        while not self._items and not self._takeover:
            self._event.clear()
            await self._event.wait()
        if self._takeover:
            return self._takeover.popleft()
        return self._items.popleft()
