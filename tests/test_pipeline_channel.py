"""The latest-wins channel between pipeline stages."""

from __future__ import annotations

import asyncio

import pytest

from vststream.pipeline.channel import ChannelClosed, LatestChannel


def test_full_channel_drops_the_oldest_and_counts() -> None:
    ch: LatestChannel[int] = LatestChannel(2)
    assert ch.put(1) and ch.put(2)
    assert not ch.put(3)
    assert ch.dropped == 1 and len(ch) == 2
    assert ch.get_nowait() == 2 and ch.get_nowait() == 3 and ch.get_nowait() is None


async def test_get_waits_for_put_and_close_drains() -> None:
    ch: LatestChannel[int] = LatestChannel(1)
    getter = asyncio.create_task(ch.get())
    await asyncio.sleep(0)
    ch.put(5)
    assert await getter == 5
    ch.put(6)
    ch.close()
    assert await ch.get() == 6
    with pytest.raises(ChannelClosed):
        await ch.get()
    with pytest.raises(ChannelClosed):
        ch.put(7)


def test_capacity_must_be_positive() -> None:
    with pytest.raises(ValueError):
        LatestChannel(0)
