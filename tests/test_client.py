"""vststream.client against the real WebSocket publisher: typed records, binary, reconnect, refused token."""

from __future__ import annotations

import asyncio

import pytest

from tests.e2e.helpers import demo_skeleton, pose_frame, topology
from vststream.client import Client, ClientError
from vststream.daemon import marker_positions_of
from vststream.metrics import Registry
from vststream.publishers.websocket import WebSocketPublisher, WebSocketSettings

SKEL = demo_skeleton()


async def _pub(port: int = 0, token: str | None = None) -> WebSocketPublisher:
    pub = WebSocketPublisher(
        WebSocketSettings(host="127.0.0.1", port=port, token=token), metrics=Registry(),
        marker_positions={SKEL.name: marker_positions_of(SKEL)},
    )
    await pub.open()
    pub.set_topology([topology(SKEL)])
    return pub


async def _feed(pub: WebSocketPublisher, start: int, stop_event: asyncio.Event) -> None:
    i = start
    while not stop_event.is_set():
        pub.publish(pose_frame(SKEL, i, occlude=1))
        i += 1
        await asyncio.sleep(0.005)


@pytest.mark.parametrize("fmt", ["json", "binary"])
async def test_typed_frames(fmt: str) -> None:
    pub = await _pub()
    stop = asyncio.Event()
    feeder = asyncio.create_task(_feed(pub, 0, stop))
    try:
        async with Client(pub.url, format=fmt, fields=["segments", "markers", "unlabeled", "local"]) as c:
            # frames published before the server has read the subscribe message come in the defaults
            async for f in c:
                if next(iter(f.subjects[0].segments.values())).local_q is not None:
                    break
        assert c.hello is not None and c.hello.subjects[0].name == "Demo"
        info = c.hello.subjects[0]
        assert info.segments == SKEL.segment_names and info.parents[0] is None
        assert info.marker_positions[SKEL.marker_names[1]][0] == SKEL.segment_names[int(SKEL.marker_segment[1])]
        s = f.subjects[0]
        assert s.name == "Demo" and list(s.segments) == list(SKEL.segment_names)
        seg = s.segments[SKEL.segment_names[1]]
        assert seg.occluded and len(seg.p) == 3 and len(seg.q) == 4 and seg.local_q is not None
        assert s.markers[SKEL.marker_names[0]] is None and s.markers[SKEL.marker_names[1]] is not None
        assert f.unlabeled == ((1.0, 2.0, 3.0),)
        assert f.t_received_us >= f.t_publish_us > 0
    finally:
        stop.set()
        await feeder
        await pub.aclose()


async def test_reconnects_after_the_server_restarts() -> None:
    pub = await _pub()
    port = pub.port
    stop = asyncio.Event()
    feeder = asyncio.create_task(_feed(pub, 0, stop))
    frames: list[int] = []
    async with Client(pub.url) as c:
        async for f in c:
            frames.append(f.frame)
            if len(frames) == 5:
                stop.set()
                await feeder
                await pub.aclose()
                pub = await _pub(port)
                stop = asyncio.Event()
                feeder = asyncio.create_task(_feed(pub, 100_000, stop))
            if f.frame >= 100_000:
                break
    stop.set()
    await feeder
    await pub.aclose()
    assert c.connects == 2 and frames[-1] >= 100_000 and frames[:5] == sorted(frames[:5])


async def test_refused_token_raises() -> None:
    pub = await _pub(token="right")
    try:
        with pytest.raises(ClientError, match="401"):
            async with Client(pub.url, token="wrong"):
                pass
        async with Client(pub.url, token="right", reconnect=False) as c:
            assert c.connects == 1
    finally:
        await pub.aclose()
