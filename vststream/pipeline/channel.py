"""A bounded, latest-wins channel between two pipeline stages.

``put`` never waits: when the channel is full the oldest item is dropped and counted, so a
slow consumer always gets the newest frames (DESIGN.md convention 7). ``get`` waits for an item;
after ``close`` it drains what is left and then raises ``ChannelClosed``.
"""

from __future__ import annotations

import asyncio
from collections import deque
from typing import Generic, TypeVar

T = TypeVar("T")

#: Default capacity between two stages: one frame in flight plus one waiting.
DEFAULT_CAPACITY = 2


class ChannelClosed(Exception):
    """The channel is closed and empty."""


class LatestChannel(Generic[T]):
    def __init__(self, capacity: int = DEFAULT_CAPACITY, *, name: str = "") -> None:
        if capacity < 1:
            raise ValueError(f"channel capacity must be at least 1, got {capacity}")
        self.capacity = capacity
        self.name = name
        self._items: deque[T] = deque()
        self._waiter: asyncio.Future[None] | None = None
        self._closed = False
        #: Items accepted / dropped because a newer one arrived while full.
        self.put_count = 0
        self.dropped = 0

    def __len__(self) -> int:
        return len(self._items)

    @property
    def closed(self) -> bool:
        return self._closed

    def put(self, item: T) -> bool:
        """Add ``item``; returns False when an older item was dropped to make room."""
        if self._closed:
            raise ChannelClosed(f"put on closed channel {self.name!r}")
        kept = True
        if len(self._items) >= self.capacity:
            self._items.popleft()
            self.dropped += 1
            kept = False
        self._items.append(item)
        self.put_count += 1
        self._wake()
        return kept

    def close(self) -> None:
        self._closed = True
        self._wake()

    def _wake(self) -> None:
        w = self._waiter
        if w is not None and not w.done():
            w.set_result(None)

    def get_nowait(self) -> T | None:
        return self._items.popleft() if self._items else None

    async def get(self) -> T:
        while not self._items:
            if self._closed:
                raise ChannelClosed(self.name)
            self._waiter = asyncio.get_running_loop().create_future()
            try:
                await self._waiter
            finally:
                self._waiter = None
        return self._items.popleft()
