"""A bounded, drop-oldest frame channel shared by the push-style sources (UDP, serial, CAN)."""

from __future__ import annotations

import asyncio
from collections import deque

from vststream.frames import MarkerFrame

#: Default bound of a source's receive queue: frames waiting for the consumer. When it is full the
#: oldest frame is dropped (counted in ``SourceCounters.dropped``): latest frame wins.
DEFAULT_QUEUE_FRAMES = 64


class FrameChannel:
    """Producer side ``put`` (never blocks, drops the oldest when full), consumer side ``await get``.

    ``close()`` wakes the consumer, which then gets ``None`` once the queue is drained.
    """

    def __init__(self, maxlen: int = DEFAULT_QUEUE_FRAMES) -> None:
        if maxlen < 1:
            raise ValueError("queue bound must be at least 1")
        self.maxlen = maxlen
        self._q: deque[MarkerFrame] = deque()
        self._event = asyncio.Event()
        self._closed = False

    def __len__(self) -> int:
        return len(self._q)

    def put(self, frame: MarkerFrame) -> bool:
        """Queue a frame; ``True`` when an older frame had to be dropped to make room."""
        dropped = False
        if len(self._q) >= self.maxlen:
            self._q.popleft()
            dropped = True
        self._q.append(frame)
        self._event.set()
        return dropped

    def close(self) -> None:
        self._closed = True
        self._event.set()

    async def get(self) -> MarkerFrame | None:
        while not self._q:
            if self._closed:
                return None
            self._event.clear()
            await self._event.wait()
        return self._q.popleft()
