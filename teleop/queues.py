"""Bounded queues with a stated overflow policy.

`LatestQueue` is the link between stages that carry poses: it holds at most ``maxsize`` items
and, when full, drops the *oldest* item to make room (newest wins: a stale pose is worse than
none). Every drop is counted.
"""

from __future__ import annotations

import asyncio
from collections import deque
from typing import Generic, TypeVar

T = TypeVar("T")


class LatestQueue(Generic[T]):
    """A bounded single-consumer queue where the newest item always gets in."""

    def __init__(self, maxsize: int = 1) -> None:
        if maxsize < 1:
            raise ValueError(f"maxsize must be >= 1, got {maxsize}")
        self._items: deque[T] = deque()
        self._maxsize = maxsize
        self._ready = asyncio.Event()
        self.dropped = 0
        self.put_count = 0

    def put_nowait(self, item: T) -> None:
        """Add an item; when full, the oldest item is dropped and counted. Never blocks."""
        if len(self._items) >= self._maxsize:
            self._items.popleft()
            self.dropped += 1
        self._items.append(item)
        self.put_count += 1
        self._ready.set()

    async def get(self) -> T:
        """Wait for and take the oldest item still queued."""
        while not self._items:
            self._ready.clear()
            await self._ready.wait()
        return self._items.popleft()

    def qsize(self) -> int:
        return len(self._items)
