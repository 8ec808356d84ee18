"""``vststream view``: the replay server over real sockets on 127.0.0.1, and its command line."""

from __future__ import annotations

import asyncio
import itertools
import subprocess
import sys
import urllib.error
import urllib.request
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import orjson
import pytest
from websockets.asyncio.client import ClientConnection, connect
from websockets.asyncio.server import serve

from tests.browser.synthetic import frame, hello, write_recording
from vststream.commands.view import (
    MAX_GAP_US,
    ReplayServer,
    ViewError,
    index_recording,
    parse_hostport,
)

FIRST_FRAME = 1000   # frame number of index 0 in tests.browser.synthetic


async def _next(ws: ClientConnection, kind: str, *, limit: int = 2000) -> dict[str, Any]:
    """The next message of type ``kind`` (others skipped, at most ``limit``)."""
    for _ in range(limit):
        raw = await asyncio.wait_for(ws.recv(), timeout=10)
        msg: dict[str, Any] = orjson.loads(raw)
        if msg["type"] == kind:
            return msg
    raise AssertionError(f"no {kind!r} message within {limit} messages")


class _Running:
    def __init__(self, url: str, server: ReplayServer) -> None:
        self.url = url
        self.server = server


async def _start(path: Path, **kw: Any) -> AsyncIterator[_Running]:
    server = ReplayServer(index_recording(path), **kw)
    async with serve(server.handler, "127.0.0.1", 0, process_request=server.process_request) as ws_server:
        port = next(iter(ws_server.sockets)).getsockname()[1]
        yield _Running(f"ws://127.0.0.1:{port}/", server)
    server.close()


@pytest.fixture
def recording(tmp_path: Path) -> Path:
    return write_recording(tmp_path / "take.jsonl", frames=240, rate_hz=120.0)


@pytest.fixture
async def paused(recording: Path) -> AsyncIterator[_Running]:
    async for r in _start(recording, paused=True):
        yield r


async def test_hello_announces_replay_and_topology(paused: _Running) -> None:
    async with connect(paused.url) as ws:
        h = orjson.loads(await ws.recv())
        assert h["type"] == "hello" and h["version"] == 1
        assert h["mode"] == "replay"
        assert h["replay"]["frames"] == 240
        assert h["replay"]["file"] == "take.jsonl"
        assert h["replay"]["t_last_us"] - h["replay"]["t_first_us"] == round(239 * 1e6 / 120)
        (subject,) = h["subjects"]
        assert subject["name"] == "Test"
        assert {"name": "LFemur", "parent": "Pelvis"} in subject["segments"]
        assert subject["marker_positions"]["LASI"] == {"segment": "Pelvis", "position": [60.0, 120.0, 0.0]}
        first = await _next(ws, "frame")
        assert first["frame"] == FIRST_FRAME
        state = await _next(ws, "replay_state")
        assert state == {"type": "replay_state", "index": 0, "frames": 240, "playing": False, "speed": 1.0,
                         "loop": False, "t_us": first["t_capture_us"]}


async def test_seek_and_step_show_those_frames(paused: _Running) -> None:
    async with connect(paused.url) as ws:
        await _next(ws, "replay_state")
        await ws.send(orjson.dumps({"type": "replay", "action": "seek", "index": 100}).decode())
        assert (await _next(ws, "frame"))["frame"] == FIRST_FRAME + 100
        assert (await _next(ws, "replay_state"))["index"] == 100
        await ws.send(orjson.dumps({"type": "replay", "action": "step", "delta": -3}).decode())
        assert (await _next(ws, "frame"))["frame"] == FIRST_FRAME + 97
        await ws.send(orjson.dumps({"type": "replay", "action": "seek", "index": 10_000}).decode())
        assert (await _next(ws, "frame"))["frame"] == FIRST_FRAME + 239   # clamped to the last frame
        await ws.send(orjson.dumps({"type": "replay", "action": "seek", "index": -5}).decode())
        assert (await _next(ws, "frame"))["frame"] == FIRST_FRAME


async def test_play_runs_every_frame_in_order_to_the_end(paused: _Running) -> None:
    async with connect(paused.url) as ws:
        await ws.send(orjson.dumps({"type": "subscribe", "rate": "all"}).decode())
        await ws.send(orjson.dumps({"type": "replay", "action": "speed", "speed": 20}).decode())
        await ws.send(orjson.dumps({"type": "replay", "action": "play"}).decode())
        seen: list[int] = []
        dropped = 0
        state: dict[str, Any] = {}
        for _ in range(5000):
            msg = orjson.loads(await asyncio.wait_for(ws.recv(), timeout=10))
            if msg["type"] == "frame":
                seen.append(msg["frame"])
            elif msg["type"] == "replay_state":
                state = msg
                if state["index"] == 239 and not state["playing"]:
                    break
            elif msg["type"] == "dropped":
                dropped += msg["count"]   # only if this process stalled over MAX_BURST_FRAMES frames
        assert state["index"] == 239 and state["playing"] is False
        # frame 0 is shown first, then every later frame in order, each one sent or counted as dropped
        tail = seen[seen.index(FIRST_FRAME + 1) if FIRST_FRAME + 1 in seen else 1:]
        assert tail == sorted(set(tail)) and tail[-1] == FIRST_FRAME + 239
        assert len(tail) + dropped == 239


async def test_divisor_and_latest_rates(paused: _Running) -> None:
    async with connect(paused.url) as ws:
        await ws.send(orjson.dumps({"type": "subscribe", "rate": {"divisor": 4}}).decode())
        await ws.send(orjson.dumps({"type": "replay", "action": "speed", "speed": 50}).decode())
        await ws.send(orjson.dumps({"type": "replay", "action": "play"}).decode())
        numbers = []
        while True:
            msg = orjson.loads(await asyncio.wait_for(ws.recv(), timeout=10))
            if msg["type"] == "frame":
                numbers.append(msg["frame"] - FIRST_FRAME)
            if msg["type"] == "replay_state" and not msg["playing"] and msg["index"] == 239:
                break
        assert [n for n in numbers[1:] if n % 4] == []
        assert numbers[-1] == 236
    async with connect(paused.url) as ws:
        await ws.send(orjson.dumps({"type": "subscribe", "rate": "latest"}).decode())
        await ws.send(orjson.dumps({"type": "replay", "action": "play"}).decode())
        a = await _next(ws, "frame")
        b = await _next(ws, "frame")
        assert b["frame"] > a["frame"]


async def test_subjects_filter_and_errors_keep_the_connection(paused: _Running) -> None:
    async with connect(paused.url) as ws:
        await _next(ws, "replay_state")
        for bad, words in [
            (b"not json", "not JSON"),
            (b"[1, 2]", "JSON object"),
            (orjson.dumps({"type": "nope"}), "unknown message type"),
            (orjson.dumps({"type": "replay", "action": "speed", "speed": 0}), "speed"),
            (orjson.dumps({"type": "replay", "action": "seek", "index": "3"}), "index"),
            (orjson.dumps({"type": "replay", "action": "fly"}), "unknown action"),
            (orjson.dumps({"type": "subscribe", "rate": "sometimes"}), "rate"),
            (orjson.dumps({"type": "subscribe", "format": "binary"}), "json only"),
            (orjson.dumps({"type": "subscribe", "subjects": "Test"}), "subjects"),
        ]:
            await ws.send(bad.decode())
            err = await _next(ws, "error")
            assert words in err["message"], (bad, err)
        await ws.send(orjson.dumps({"type": "subscribe", "subjects": ["Nobody"]}).decode())
        await ws.send(orjson.dumps({"type": "replay", "action": "seek", "index": 5}).decode())
        f = await _next(ws, "frame")
        assert f["frame"] == FIRST_FRAME + 5 and f["subjects"] == [] and len(f["unlabeled"]) == 3
        await ws.send(orjson.dumps({"type": "subscribe", "subjects": ["Test"]}).decode())
        await ws.send(orjson.dumps({"type": "replay", "action": "step", "delta": 1}).decode())
        f = await _next(ws, "frame")
        assert f["frame"] == FIRST_FRAME + 6 and [s["name"] for s in f["subjects"]] == ["Test"]


async def test_loop_starts_again(tmp_path: Path) -> None:
    path = write_recording(tmp_path / "short.jsonl", frames=12, rate_hz=120.0)
    async for r in _start(path, loop=True, speed=10.0):
        async with connect(r.url) as ws:
            await ws.send(orjson.dumps({"type": "subscribe", "rate": "all"}).decode())
            numbers = []
            while len(numbers) < 40:
                numbers.append((await _next(ws, "frame"))["frame"] - FIRST_FRAME)
            wraps = sum(1 for a, b in itertools.pairwise(numbers) if b < a)
            assert wraps >= 2
            assert set(numbers) == set(range(12))


async def test_http_side_serves_the_page(paused: _Running) -> None:
    base = paused.url.replace("ws://", "http://")

    def get(path: str) -> tuple[int, str, bytes]:
        try:
            with urllib.request.urlopen(base + path.lstrip("/"), timeout=5) as resp:
                return resp.status, resp.headers["Content-Type"], resp.read()
        except urllib.error.HTTPError as exc:
            return exc.code, exc.headers["Content-Type"], exc.read()

    status, ctype, body = await asyncio.to_thread(get, "/?mode=file")
    assert status == 200 and ctype.startswith("text/html") and b"viewer.js" in body
    status, ctype, body = await asyncio.to_thread(get, "/viewer.js")
    assert status == 200 and ctype.startswith("text/javascript") and len(body) > 1000
    assert (await asyncio.to_thread(get, "/healthz"))[0] == 200
    assert (await asyncio.to_thread(get, "/nothing.js"))[0] == 404
    assert (await asyncio.to_thread(get, "/%2e%2e/view.py"))[0] == 404


def test_index_skips_garbage_builds_a_hello_and_caps_gaps(tmp_path: Path) -> None:
    path = tmp_path / "odd.jsonl"
    f0, f1, f2 = (frame(i, rate_hz=100.0) for i in range(3))
    f1.pop("type")                                       # an untyped frame line is still a frame
    f2["t_capture_us"] = f1["t_capture_us"] + 60_000_000  # a minute-long pause in the recording
    lines = [orjson.dumps(f0), b"{broken", b"", orjson.dumps([1]), orjson.dumps({"type": "dropped", "count": 2}),
             orjson.dumps(f1), b"   " + orjson.dumps(f2)]
    path.write_bytes(b"\n".join(lines) + b"\n")
    idx = index_recording(path)
    assert idx.frames == 3
    assert idx.skipped_lines == 3
    assert idx.synthesized_hello
    assert idx.untyped == frozenset({1})
    assert idx.t_us[1] - idx.t_us[0] == 10_000
    assert idx.t_us[2] - idx.t_us[1] == MAX_GAP_US
    (subject,) = idx.hello["subjects"]
    assert subject["name"] == "Test" and "LASI" in subject["markers"]
    assert {"name": "Pelvis", "parent": None} in subject["segments"]
    # the byte ranges give back exactly the frame lines
    server = ReplayServer(idx)
    try:
        from vststream.commands.view import RecordingReader
        reader = RecordingReader(idx)
        try:
            assert orjson.loads(reader.frame_bytes(2)) == f2
            assert orjson.loads(reader.frame_bytes(1)) == f1
        finally:
            reader.close()
    finally:
        server.close()


def test_hellos_apply_to_the_frames_after_them(tmp_path: Path) -> None:
    path = tmp_path / "h.jsonl"
    empty = {"type": "hello", "version": 1, "subjects": []}   # the recorder's before the topology is known
    lines = [empty, hello(marker_positions=False), frame(0, rate_hz=100.0), hello(), frame(1, rate_hz=100.0),
             frame(2, rate_hz=100.0), empty]
    path.write_bytes(b"\n".join(orjson.dumps(x) for x in lines) + b"\n")
    idx = index_recording(path)
    assert not idx.synthesized_hello
    assert idx.hello_starts == (0, 1)              # the trailing hello applies to no frame
    assert idx.hello["subjects"][0]["name"] == "Test" and "marker_positions" not in idx.hello["subjects"][0]
    assert "marker_positions" in idx.hellos[1]["subjects"][0]
    assert [idx.epoch_of(i) for i in range(3)] == [0, 1, 1]


async def test_a_client_gets_the_hello_of_the_frames_it_sees(tmp_path: Path) -> None:
    path = tmp_path / "h.jsonl"
    lines = [hello(marker_positions=False), frame(0, rate_hz=100.0), hello(), frame(1, rate_hz=100.0),
             frame(2, rate_hz=100.0)]
    path.write_bytes(b"\n".join(orjson.dumps(x) for x in lines) + b"\n")
    async for r in _start(path, paused=True):
        async with connect(r.url) as ws:
            first = orjson.loads(await ws.recv())
            assert first["type"] == "hello" and "marker_positions" not in first["subjects"][0]
            assert first["replay"]["first_frame_index"] == 0
            await _next(ws, "replay_state")
            await ws.send(orjson.dumps({"type": "replay", "action": "seek", "index": 2}).decode())
            h = orjson.loads(await ws.recv())
            assert h["type"] == "hello" and "marker_positions" in h["subjects"][0]
            assert h["replay"]["first_frame_index"] == 1 and h["mode"] == "replay"
            assert orjson.loads(await ws.recv())["frame"] == FIRST_FRAME + 2
            await _next(ws, "replay_state")
            await ws.send(orjson.dumps({"type": "replay", "action": "step", "delta": -1}).decode())
            assert orjson.loads(await ws.recv())["frame"] == FIRST_FRAME + 1   # same hello: none re-sent
            await _next(ws, "replay_state")
            await ws.send(orjson.dumps({"type": "replay", "action": "seek", "index": 0}).decode())
            h = orjson.loads(await ws.recv())
            assert h["type"] == "hello" and "marker_positions" not in h["subjects"][0]
            assert orjson.loads(await ws.recv())["frame"] == FIRST_FRAME


def test_no_frames_is_a_user_error(tmp_path: Path) -> None:
    path = tmp_path / "empty.jsonl"
    path.write_bytes(orjson.dumps(hello()) + b"\nnot json\n")
    with pytest.raises(ViewError, match=r"empty\.jsonl: no frame messages in the file \(1 lines skipped\)"):
        index_recording(path)
    with pytest.raises(ViewError, match="cannot open"):
        index_recording(tmp_path / "absent.jsonl")


@pytest.mark.parametrize(("text", "expected"), [
    ("127.0.0.1:8766", ("127.0.0.1", 8766)), ("[::1]:0", ("::1", 0)), (":9000", ("127.0.0.1", 9000)),
    ("localhost:1", ("localhost", 1)),
])
def test_parse_hostport(text: str, expected: tuple[str, int]) -> None:
    assert parse_hostport(text) == expected


@pytest.mark.parametrize("text", ["8766", "host:", "host:port", "host:70000"])
def test_parse_hostport_rejects(text: str) -> None:
    with pytest.raises(ViewError, match="HOST:PORT"):
        parse_hostport(text)


def test_cli_user_errors_are_one_line(tmp_path: Path) -> None:
    for argv, words in [
        ([str(tmp_path / "absent.jsonl")], "cannot open"),
        ([str(tmp_path / "x.jsonl"), "--http", "nonsense"], "HOST:PORT"),
        ([str(tmp_path / "x.jsonl"), "--speed", "0"], "--speed"),
    ]:
        proc = subprocess.run([sys.executable, "-m", "vststream", "view", *argv], capture_output=True,
                              text=True, timeout=60)
        assert proc.returncode == 2, proc.stderr
        assert proc.stderr.count("\n") == 1 and words in proc.stderr, proc.stderr
        assert proc.stderr.startswith("vststream view: error: ")


def test_cli_serves_until_sigterm(recording: Path) -> None:
    proc = subprocess.Popen([sys.executable, "-m", "vststream", "view", str(recording), "--http", "127.0.0.1:0"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert "240 frames" in line and "open http://127.0.0.1:" in line, line
        url = line.rsplit("open ", 1)[1].strip()
        with urllib.request.urlopen(url, timeout=10) as resp:
            assert resp.status == 200 and b"<canvas" in resp.read()
    finally:
        proc.terminate()
        rc = proc.wait(timeout=10)
    assert rc == 0, proc.stderr.read() if proc.stderr else ""
