"""LatestSlot: the bounded latest-frame-wins hand-off from Zenoh threads to the event loop."""

from __future__ import annotations

import asyncio
import threading

import pytest
from wheelchair_perception.plumbing.slots import LatestSlot


def test_capacity_one_keeps_the_newest_and_counts_the_rest() -> None:
    async def run() -> tuple[list[int], int, int]:
        slot = LatestSlot(asyncio.get_running_loop())
        for i in range(5):
            slot.put_threadsafe(i)
        await asyncio.sleep(0)  # the five puts run in this loop turn
        got = [await slot.get()]
        return got, slot.dropped, slot.received

    assert asyncio.run(run()) == ([4], 4, 5)


def test_capacity_two_keeps_a_back_to_back_pair_in_order() -> None:
    async def run() -> tuple[list[int], int]:
        slot = LatestSlot(asyncio.get_running_loop(), capacity=2)
        for i in range(5):
            slot.put_threadsafe(i)
        await asyncio.sleep(0)
        assert slot.depth == 2
        return [await slot.get(), await slot.get()], slot.dropped

    assert asyncio.run(run()) == ([3, 4], 3)


def test_get_waits_for_a_put_from_another_thread() -> None:
    async def run() -> str:
        slot = LatestSlot(asyncio.get_running_loop())
        threading.Timer(0.05, slot.put_threadsafe, args=("frame",)).start()
        return str(await asyncio.wait_for(slot.get(), 5.0))

    assert asyncio.run(run()) == "frame"


def test_capacity_must_be_positive() -> None:
    async def run() -> None:
        LatestSlot(asyncio.get_running_loop(), capacity=0)

    with pytest.raises(ValueError, match="capacity"):
        asyncio.run(run())
