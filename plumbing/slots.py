"""Latest-frame-wins asyncio slots, fed from Zenoh threads (no Zenoh import: worker processes)."""

from __future__ import annotations

import asyncio
import collections
from typing import Any


class LatestSlot:
    """An asyncio slot holding only the newest items: a put over a full slot drops the oldest.

    Fed from Zenoh threads with ``put_threadsafe``; the event loop awaits ``get``. This is the
    latest-frame-wins buffer: it never queues without bound. ``capacity`` 1 keeps one frame;
    2 also keeps a frame that arrives in the same loop iteration as the previous one (samples
    delivered back to back), which would otherwise replace it before the dispatcher runs.
    """

    def __init__(self, loop: asyncio.AbstractEventLoop, capacity: int = 1) -> None:
        if capacity < 1:
            raise ValueError(f"capacity={capacity}: expected >= 1")
        self._loop = loop
        self._items: collections.deque[Any] = collections.deque()
        self._capacity = capacity
        self._event = asyncio.Event()
        self.dropped = 0
        self.received = 0

    def put_threadsafe(self, item: Any) -> None:
        """Called from any thread (a Zenoh callback): never blocks."""
        self._loop.call_soon_threadsafe(self._put, item)

    def _put(self, item: Any) -> None:
        self.received += 1
        if len(self._items) >= self._capacity:
            self._items.popleft()
            self.dropped += 1
        self._items.append(item)
        self._event.set()

    @property
    def depth(self) -> int:
        """Items waiting."""
        return len(self._items)

    async def get(self) -> Any:
        """The oldest waiting item (the newest when capacity is 1), waiting for one."""
        while not self._items:
            self._event.clear()
            await self._event.wait()
        return self._items.popleft()
