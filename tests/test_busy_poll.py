"""``pipeline.busy_poll`` spins only while input flows: once the sources fall silent the task
sleeps between checks (a daemon with a silent source costs nothing), and while a frame is in the
worker thread it checks once a millisecond (spinning would hold the GIL the worker needs)."""

from __future__ import annotations

import asyncio
import time
from types import SimpleNamespace
from typing import Any, cast

from vststream.daemon import BUSY_POLL_IDLE_S, BUSY_POLL_RATE_WINDOW_S, BUSY_POLL_WORKER_PAUSE_S, Daemon


class _CountingSlot:
    """A source slot whose frame counter counts how often it is read (and can keep moving)."""

    def __init__(self) -> None:
        self.reads = 0
        self.flowing = True

    @property
    def frames(self) -> int:
        self.reads += 1
        return self.reads if self.flowing else 0


def test_busy_poll_spins_while_frames_flow_and_rests_when_they_stop() -> None:
    slot = _CountingSlot()
    pipeline = cast(Any, SimpleNamespace(slots=[slot], in_worker=0))
    daemon = cast(Any, Daemon.__new__(Daemon))

    async def run() -> tuple[int, int, int]:
        task = asyncio.create_task(Daemon._busy_poll(daemon, pipeline))
        await asyncio.sleep(0.3)
        spinning = slot.reads
        pipeline.in_worker = 1  # a frame in the worker thread: the loop checks once a millisecond
        before = slot.reads
        await asyncio.sleep(0.3)
        in_worker = slot.reads - before
        pipeline.in_worker = 0
        slot.flowing = False
        await asyncio.sleep(BUSY_POLL_IDLE_S + 0.2)  # the idle threshold passes
        before = slot.reads
        t0 = time.monotonic()
        await asyncio.sleep(0.5)
        resting = slot.reads - before
        task.cancel()
        assert time.monotonic() - t0 >= 0.5
        return spinning, in_worker, resting

    spinning, in_worker, resting = asyncio.run(run())
    # spinning: a check per loop turn (tens of thousands a second here); resting: one every
    # BUSY_POLL_IDLE_S / 4 (10 in 0.5 s), whatever the machine's load
    assert spinning > 1000
    assert in_worker <= 0.3 / BUSY_POLL_WORKER_PAUSE_S + 100
    assert resting <= 0.5 / (BUSY_POLL_IDLE_S / 4) + 3


class _PacedSlot:
    """A source slot whose frame counter advances with the clock at ``rate_hz``, however often it
    is read; ``reads`` counts the reads (one per busy-poll check)."""

    def __init__(self, rate_hz: float) -> None:
        self.rate_hz = rate_hz
        self.reads = 0
        self._t0 = time.monotonic()
        self._base = 0

    def set_rate(self, rate_hz: float) -> None:
        self._base = self.frames_now()
        self._t0 = time.monotonic()
        self.rate_hz = rate_hz

    def frames_now(self) -> int:
        return self._base + int((time.monotonic() - self._t0) * self.rate_hz)

    @property
    def frames(self) -> int:
        self.reads += 1
        return self.frames_now()


def test_busy_poll_above_hz_spins_only_while_the_input_rate_is_high() -> None:
    slot = _PacedSlot(100.0)
    pipeline = cast(Any, SimpleNamespace(slots=[slot], in_worker=0))
    daemon = cast(Any, Daemon.__new__(Daemon))
    window = BUSY_POLL_RATE_WINDOW_S

    async def reads_over(seconds: float) -> int:
        before = slot.reads
        await asyncio.sleep(seconds)
        return slot.reads - before

    async def run() -> tuple[int, int, int, int]:
        task = asyncio.create_task(Daemon._busy_poll(daemon, pipeline, always=False, above_hz=500.0))
        await asyncio.sleep(window + 0.1)  # a window at 100 Hz has passed
        slow = await reads_over(0.5)
        slot.set_rate(1000.0)
        await asyncio.sleep(window + 0.1)  # one window at 1 kHz: a burst, maybe; not yet
        burst = await reads_over(0.15)
        await asyncio.sleep(window)  # a second one in a row
        fast = await reads_over(0.3)
        slot.set_rate(100.0)
        await asyncio.sleep(2 * window + 0.2)  # a whole window at 100 Hz again
        slow_again = await reads_over(0.5)
        task.cancel()
        return slow, burst, fast, slow_again

    slow, burst, fast, slow_again = asyncio.run(run())
    # below the threshold: one check every BUSY_POLL_IDLE_S / 4 (10 in 0.5 s); above it: a check
    # per loop turn (tens of thousands a second here)
    rest_max = 0.5 / (BUSY_POLL_IDLE_S / 4) + 3
    assert slow <= rest_max
    assert burst <= 0.15 / (BUSY_POLL_IDLE_S / 4) + 3
    assert fast > 1000
    assert slow_again <= rest_max
