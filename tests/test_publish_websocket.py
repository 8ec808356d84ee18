"""The WebSocket publisher in-process on 127.0.0.1 port 0, read by real websockets clients."""

from __future__ import annotations

import asyncio
import http.client
import itertools

import orjson
import pytest
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed, InvalidStatus

from tests.e2e.helpers import demo_skeleton, pose_frame, topology
from vststream.daemon import marker_positions_of
from vststream.metrics import Registry
from vststream.publishers.websocket import WebSocketPublisher, WebSocketSettings
from vststream.wire import pose_binary

SKEL = demo_skeleton()


async def _publisher(**kw: object) -> WebSocketPublisher:
    health = kw.pop("health", None)
    pub = WebSocketPublisher(
        WebSocketSettings(host="127.0.0.1", port=0, **kw),  # type: ignore[arg-type]
        metrics=Registry(),
        health=health,  # type: ignore[arg-type]
        marker_positions={SKEL.name: marker_positions_of(SKEL)},
    )
    await pub.open()
    pub.set_topology([topology(SKEL)])
    return pub


async def _wait_clients(pub: WebSocketPublisher, n: int) -> None:
    for _ in range(200):
        if pub.client_count == n:
            return
        await asyncio.sleep(0.01)
    raise AssertionError(f"expected {n} clients, have {pub.client_count}")


async def _recv(ws: object) -> dict[str, object]:
    msg = await asyncio.wait_for(ws.recv(), 5)  # type: ignore[attr-defined]
    return orjson.loads(msg)  # type: ignore[no-any-return]


async def test_hello_then_frames_and_subscribe() -> None:
    pub = await _publisher()
    try:
        async with connect(pub.url, compression=None) as ws:
            hello = await _recv(ws)
            assert hello["type"] == "hello" and hello["version"] == 1
            subj = hello["subjects"][0]  # type: ignore[index]
            assert subj["name"] == "Demo"
            assert [s["name"] for s in subj["segments"]] == list(SKEL.segment_names)
            assert subj["segments"][0]["parent"] is None
            assert len(subj["markers"]) == SKEL.n_markers and len(subj["sticks"]) == len(SKEL.sticks)
            mp = subj["marker_positions"][SKEL.marker_names[0]]
            assert mp["segment"] == SKEL.segment_names[int(SKEL.marker_segment[0])]
            await _wait_clients(pub, 1)
            pub.publish(pose_frame(SKEL, 1))
            f = await _recv(ws)
            assert f["type"] == "frame" and f["frame"] == 1 and "unlabeled" in f
            await ws.send('{"type":"subscribe","fields":["segments"],"format":"binary"}')
            await asyncio.sleep(0.1)
            pub.publish(pose_frame(SKEL, 2))
            data = await asyncio.wait_for(ws.recv(), 5)
            assert isinstance(data, bytes)
            bf = pose_binary.decode_frame(data)
            assert bf.frame == 2 and bf.subjects[0].markers is None and bf.subjects[0].p is not None
            await ws.send('{"type":"subscribe","rate":{"divisor":3}}')
            await asyncio.sleep(0.1)
            got = []
            for i in range(3, 12):
                pub.publish(pose_frame(SKEL, i))
                await asyncio.sleep(0.02)
            while True:
                try:
                    got.append(await asyncio.wait_for(ws.recv(), 0.3))
                except TimeoutError:
                    break
            frames = [orjson.loads(g)["frame"] for g in got]
            assert frames == [3, 6, 9]
    finally:
        await pub.aclose()


async def test_garbage_gets_errors_and_connection_stays() -> None:
    pub = await _publisher(max_message_bytes=1024)
    try:
        async with connect(pub.url, compression=None) as ws, connect(pub.url, compression=None) as other:
            await _recv(ws)
            await _recv(other)
            for bad in ["not json", "{}", '{"type":"subscribe","rate":"never"}', "[1]"]:
                await ws.send(bad)
                err = await _recv(ws)
                assert err["type"] == "error" and err["message"]
            await ws.send(b"\x00\x01binary")
            assert (await _recv(ws))["type"] == "error"
            await _wait_clients(pub, 2)
            pub.publish(pose_frame(SKEL, 5))
            assert (await _recv(ws))["frame"] == 5
            assert (await _recv(other))["frame"] == 5
            # oversized: this client is closed with 1009, the other keeps receiving
            await ws.send("x" * 5000)
            with pytest.raises(ConnectionClosed) as info:
                for _ in range(10):
                    await asyncio.wait_for(ws.recv(), 5)
            assert info.value.rcvd is not None and info.value.rcvd.code == 1009
            pub.publish(pose_frame(SKEL, 6))
            assert (await _recv(other))["frame"] == 6
    finally:
        await pub.aclose()


async def test_token_and_origin() -> None:
    pub = await _publisher(token="s3cret", allowed_origins=("http://ok.example",))
    try:
        with pytest.raises(InvalidStatus) as info:
            async with connect(pub.url, compression=None):
                pass
        assert info.value.response.status_code == 401
        with pytest.raises(InvalidStatus) as info:
            async with connect(pub.url + "/?token=wrong", compression=None):
                pass
        assert info.value.response.status_code == 401
        async with connect(pub.url + "/?token=s3cret", compression=None) as ws:
            assert (await _recv(ws))["type"] == "hello"
        async with connect(pub.url, compression=None, additional_headers={"Authorization": "Bearer s3cret"}) as ws:
            assert (await _recv(ws))["type"] == "hello"
        with pytest.raises(InvalidStatus) as info:
            async with connect(pub.url, compression=None, origin="http://evil.example",  # type: ignore[arg-type]
                               additional_headers={"Authorization": "Bearer s3cret"}):
                pass
        assert info.value.response.status_code == 403
    finally:
        await pub.aclose()


def _get(port: int, path: str) -> tuple[int, str]:
    c = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
    c.request("GET", path)
    r = c.getresponse()
    body = r.read().decode()
    c.close()
    return r.status, body


async def test_http_side() -> None:
    state = {"ok": True}
    pub = await _publisher(health=lambda: (state["ok"], "ok" if state["ok"] else "silent"))
    try:
        status, body = await asyncio.to_thread(_get, pub.port, "/healthz")
        assert status == 200
        state["ok"] = False
        status, body = await asyncio.to_thread(_get, pub.port, "/healthz")
        assert status == 503 and "silent" in body
        status, body = await asyncio.to_thread(_get, pub.port, "/metrics")
        assert status == 200 and "# TYPE vststream_ws_clients gauge" in body
        status, _ = await asyncio.to_thread(_get, pub.port, "/no/such/thing.txt")
        assert status == 404
    finally:
        await pub.aclose()


async def test_stalled_client_is_aborted_and_others_continue() -> None:
    pub = await _publisher(stall_timeout_s=0.5, write_limit=16 * 1024)
    try:
        async with connect(pub.url, compression=None, max_queue=1, close_timeout=0.5) as slow, connect(pub.url, compression=None) as fast:
            await _recv(slow)
            await _recv(fast)
            await _wait_clients(pub, 2)
            # stop reading "slow": its kernel buffers fill, then its relay's send blocks
            slow.transport.pause_reading()
            fast_frames: list[int] = []

            async def read_fast() -> None:
                async for m in fast:
                    msg = orjson.loads(m)
                    if msg["type"] == "frame":
                        fast_frames.append(msg["frame"])

            reader = asyncio.create_task(read_fast())
            n = 0
            for i in range(3000):
                pub.publish(pose_frame(SKEL, i))
                await asyncio.sleep(0.001)
                n = i
                if pub.client_count == 1:
                    break
            assert pub.client_count == 1, "the stalled client was not aborted"
            assert pub.metrics.get("vststream_ws_stalled_total") == 1
            pub.publish(pose_frame(SKEL, n + 1))
            for _ in range(500):
                if fast_frames and fast_frames[-1] == n + 1:
                    break
                await asyncio.sleep(0.01)
            reader.cancel()
            assert fast_frames[-1] == n + 1
            assert fast_frames == sorted(fast_frames)
    finally:
        await pub.aclose()


async def test_close_sends_going_away() -> None:
    pub = await _publisher()
    async with connect(pub.url, compression=None) as ws:
        await _recv(ws)
        await _wait_clients(pub, 1)
        await pub.aclose()
        with pytest.raises(ConnectionClosed) as info:
            await asyncio.wait_for(ws.recv(), 5)
        assert info.value.rcvd is not None and info.value.rcvd.code == 1001


async def test_dropped_notice_for_rate_all_only() -> None:
    pub = await _publisher(stall_timeout_s=60.0, write_limit=16 * 1024)
    try:
        async with connect(pub.url, compression=None, max_queue=1) as all_ws, \
                connect(pub.url, compression=None, max_queue=1) as latest_ws:
            await _recv(all_ws)
            await _recv(latest_ws)
            await latest_ws.send('{"type":"subscribe","rate":"latest"}')
            await asyncio.sleep(0.2)
            await _wait_clients(pub, 2)
            all_ws.transport.pause_reading()
            latest_ws.transport.pause_reading()
            # publish until both connections' server-side buffers are over the write limit, then more:
            # the relays are blocked, their slots get replaced (latest wins)
            last = 0
            for i in range(5000):
                pub.publish(pose_frame(SKEL, i))
                last = i
                await asyncio.sleep(0.0005)
                if pub.metrics.get("vststream_ws_client_dropped_total") >= 20:
                    break
            assert pub.metrics.get("vststream_ws_client_dropped_total") >= 20
            all_ws.transport.resume_reading()
            latest_ws.transport.resume_reading()

            async def read_until_last(ws: object) -> list[dict[str, object]]:
                out = []
                while True:
                    m = await _recv(ws)
                    out.append(m)
                    if m.get("frame") == last:
                        return out

            got_all = await read_until_last(all_ws)
            got_latest = await read_until_last(latest_ws)
            notices = [m for m in got_all if m["type"] == "dropped"]
            assert notices and all(int(m["count"]) >= 1 for m in notices)  # type: ignore[call-overload]
            assert not [m for m in got_latest if m["type"] == "dropped"]
            frames = [m["frame"] for m in got_all if m["type"] == "frame"]
            assert frames == sorted(frames)
    finally:
        await pub.aclose()


async def test_client_that_never_answers_pings_is_dropped() -> None:
    pub = await _publisher(ping_interval_s=0.2, ping_timeout_s=0.2)
    try:
        async with connect(pub.url, compression=None, ping_interval=None, close_timeout=0.5) as mute, \
                connect(pub.url, compression=None) as alive:
            await _recv(mute)
            await _recv(alive)
            await _wait_clients(pub, 2)
            mute.transport.pause_reading()  # no pong will ever come back
            for _ in range(100):
                if pub.client_count == 1:
                    break
                pub.publish(pose_frame(SKEL, 1))
                await _recv(alive)
                await asyncio.sleep(0.05)
            assert pub.client_count == 1
    finally:
        await pub.aclose()


async def test_slow_reader_on_latest_gets_fresh_frames_not_a_backlog() -> None:
    """A reader slower than the stream skips frames; what it reads stays near the newest frame.

    Kernel socket buffers would otherwise hold hundreds of stale frames for it (the server's
    send buffer and vststream.client's receive buffer are both capped for that reason).
    """
    import dataclasses

    from vststream.client import Client

    pub = await _publisher()
    published = 0
    stop = asyncio.Event()
    # one pose, renumbered: building a pose per frame (forward kinematics in numpy) made the
    # stream's rate depend on the machine's speed, and on a slow one it was barely faster than
    # the reader
    base = pose_frame(SKEL, 0)

    async def produce() -> None:
        nonlocal published
        while not stop.is_set():
            pub.publish(dataclasses.replace(base, frame=published, latency_us={}))
            published += 1
            await asyncio.sleep(0.001)

    try:
        async with Client(pub.url, rate="latest") as client:
            task = asyncio.create_task(produce())
            behind: list[int] = []
            got: list[int] = []
            async for f in client:
                got.append(f.frame)
                behind.append(published - 1 - f.frame)
                if len(got) >= 150:
                    break
                await asyncio.sleep(0.02)  # a reader ~20× slower than the stream
            stop.set()
            await task
    finally:
        await pub.aclose()
    assert len(set(got)) == len(got) and got == sorted(got)
    assert published > 5 * len(got), f"the stream was not faster than the reader: {published} published, {len(got)} read"
    # frames buffered between server and reader come in unbroken runs; latest-wins shows as jumps.
    # The runs are bounded by the capped buffers (a few dozen frames; measured 13-47 here), not by the
    # kernel's autotuned MBs (before the caps: one unbroken run, seconds behind).
    runs, run = [], 1
    for a, b in itertools.pairwise(got):
        if b == a + 1:
            run += 1
        else:
            runs.append(run)
            run = 1
    runs.append(run)
    assert len(runs) >= 3 and max(runs) <= 80, runs


async def test_prebuilt_frames_and_deflate_clients_get_the_same_messages() -> None:
    """A client without extensions gets the frame pre-built once and written as-is; one that
    negotiated permessage-deflate goes through websockets' framing: both decode to the same."""
    pub = await _publisher(compression=True)
    try:
        async with connect(pub.url, compression=None) as plain, connect(pub.url, compression="deflate") as deflated:
            await _recv(plain)
            await _recv(deflated)
            await _wait_clients(pub, 2)
            kinds = sorted(c.plain for c in pub._clients)
            assert kinds == [False, True]
            for i in range(5):
                pub.publish(pose_frame(SKEL, i))
                a, b = await _recv(plain), await _recv(deflated)
                assert a == b and a["frame"] == i
            # a binary subscriber on the pre-built path: a Binary frame the library decodes
            await plain.send('{"type":"subscribe","format":"binary"}')
            await asyncio.sleep(0.1)
            pub.publish(pose_frame(SKEL, 7))
            data = await asyncio.wait_for(plain.recv(), 5)
            assert isinstance(data, bytes) and pose_binary.decode_frame(data).frame == 7
            # a payload of 126..65535 bytes (16-bit length) and one over 65535 (64-bit length)
            from vststream.publishers.websocket import _ws_header

            assert _ws_header(0x1, 125) == b"\x81\x7d"
            assert _ws_header(0x1, 300) == b"\x81\x7e\x01\x2c"
            assert _ws_header(0x2, 70000) == b"\x82\x7f" + (70000).to_bytes(8, "big")
    finally:
        await pub.aclose()


async def test_prebuilt_frames_follow_each_clients_subscription() -> None:
    """Clients on the pre-built path with different subscriptions, in any order in the client
    set, each get their own bytes of one frame (the encoder remembers the last subscription's)."""
    pub = await _publisher()
    try:
        async with connect(pub.url, compression=None) as a, connect(pub.url, compression=None) as b, \
                connect(pub.url, compression=None) as c, connect(pub.url, compression=None) as d:
            for ws in (a, b, c, d):
                await _recv(ws)
            await _wait_clients(pub, 4)
            await b.send('{"type":"subscribe","format":"binary"}')
            await c.send('{"type":"subscribe","fields":["segments"]}')
            await d.send('{"type":"subscribe","fields":["segments"]}')  # equal to c's, another object
            await asyncio.sleep(0.2)
            for i in range(3):
                pub.publish(pose_frame(SKEL, i))
                ja, jc, jd = await _recv(a), await _recv(c), await _recv(d)
                bb = await asyncio.wait_for(b.recv(), 5)
                assert isinstance(bb, bytes) and pose_binary.decode_frame(bb).frame == i
                assert ja["frame"] == jc["frame"] == jd["frame"] == i
                sa, sc = ja["subjects"][0], jc["subjects"][0]  # type: ignore[index]
                assert "markers" in sa and "segments" in sa and "markers" not in sc and "segments" in sc
                assert jc == jd
    finally:
        await pub.aclose()
