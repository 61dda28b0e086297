"""The newest-wins queue between stages."""

import asyncio

import pytest

from teleop.queues import LatestQueue


def test_full_queue_drops_oldest_and_counts() -> None:
    """When full, the oldest item is dropped, the newest kept, and the drop counted."""

    async def scenario() -> list[int]:
        q: LatestQueue[int] = LatestQueue(maxsize=2)
        for i in range(5):
            q.put_nowait(i)
        assert q.dropped == 3
        return [await q.get(), await q.get()]

    assert asyncio.run(scenario()) == [3, 4]


def test_get_waits_for_a_put() -> None:
    """A consumer waiting on an empty queue wakes with the next item."""

    async def scenario() -> int:
        q: LatestQueue[int] = LatestQueue()
        loop = asyncio.get_running_loop()
        loop.call_later(0.01, q.put_nowait, 7)
        return await asyncio.wait_for(q.get(), 1.0)

    assert asyncio.run(scenario()) == 7


def test_rejects_zero_size() -> None:
    """A queue that can hold nothing is a configuration error."""
    with pytest.raises(ValueError, match="maxsize"):
        LatestQueue(0)
