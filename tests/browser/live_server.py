"""A small live test server for the browser tests: the viewer page plus a WebSocket that streams
synthetic frames in the PROTOCOLS.md section 2 schema, as the daemon would, from a thread.

On purpose it leaves a gap of ``GAP_FRAMES`` frame numbers every ``GAP_EVERY`` frames and sends one
``{"type": "dropped", "count": DROPPED_NOTICE}`` after the first frames, so the page's dropped
counter has both kinds to count. It records every client message it receives.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import threading
from typing import Any

import orjson
from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.datastructures import Headers
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response

from tests.browser import synthetic
from vststream.publishers.viewer import static_response

GAP_EVERY = 240
GAP_FRAMES = 5
DROPPED_NOTICE = 7
CYCLE_FRAMES = 480   # precomputed poses, replayed in a cycle with rising frame numbers

# Malformed messages a broken or hostile server might send (``junk=True``): 8 text messages the page
# must count as bad, and 6 frames with broken fields it must survive, plus one binary message.
JUNK_BAD = 8
JUNK_TEXT = [
    "not json", "[1, 2, 3]", "42", "null", '"frame"', '{"type": "weird"}', "{", '{"type": 5}',
    '{"type": "frame"}',
    '{"type": "frame", "frame": "x", "subjects": "Test", "unlabeled": 3, "latency_us": {"total": "fast"}}',
    '{"type": "frame", "frame": 1, "subjects": [null, 1, {"name": 5}, {"name": "Test", "segments": [], "markers": 7}]}',
    '{"type": "frame", "frame": 2, "subjects": [{"name": "Test", "quality": "good", "segments": {"Pelvis":'
    ' {"p": ["a", 0, 0], "q": [0, 0, 0]}, "LFemur": null}, "markers": {"LASI": [1, 2], "RASI": "x"}}],'
    ' "unlabeled": [[1, 2], null, "p", [1e308, 1, 1]]}',
    '{"type": "frame", "frame": 3, "subjects": [{"name": "Ghost", "segments": {"A": {"p": [0, 0, 0],'
    ' "q": [0, 0, 0, 1]}}, "markers": {"m": [0, 0, 0]}}]}',
    '{"type": "dropped", "count": "many"}',
    '{"type": "hello", "subjects": [{"name": "Test", "segments": "none", "markers": null,'
    ' "sticks": [[1, 2, 3]], "marker_positions": {"LASI": {"segment": 3}}}]}',
]


class LiveTestServer:
    """``with LiveTestServer(rate_hz=240) as srv: srv.url``; stops its thread on exit."""

    def __init__(self, *, rate_hz: float = 240.0, marker_positions: bool = True, extra_ghosts: int = 0,
                 junk: bool = False) -> None:
        self.rate_hz = rate_hz
        self.junk = junk
        self.hello_text = orjson.dumps(synthetic.hello(marker_positions=marker_positions)).decode()
        self.frames = [synthetic.frame(i, rate_hz=rate_hz) for i in range(CYCLE_FRAMES)]
        # extra unlabeled points spread over a 6 m x 6 m x 2 m volume (a cloud the size of a busy capture)
        for i, f in enumerate(self.frames):
            f["unlabeled"] += [[round(3000.0 * math.sin(k * 1.7 + i * 0.01), 1), round(3000.0 * math.cos(k * 2.3), 1),
                                round(1000.0 + 1000.0 * math.sin(k * 0.9), 1)] for k in range(extra_ghosts)]
        self.received: list[dict[str, Any]] = []
        self.port = 0
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._main, name="live-test-server", daemon=True)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}/"

    def __enter__(self) -> LiveTestServer:
        self._thread.start()
        if not self._ready.wait(timeout=20) or not self.port:
            raise RuntimeError("live test server did not start")
        return self

    def __exit__(self, *exc: object) -> None:
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(timeout=20)

    def _main(self) -> None:
        asyncio.run(self._serve())

    async def _serve(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        server: Server
        async with serve(self._handler, "127.0.0.1", 0, process_request=self._http) as server:
            self.port = next(iter(server.sockets)).getsockname()[1]
            self._ready.set()
            await self._stop.wait()

    @staticmethod
    def _http(connection: ServerConnection, request: Request) -> Response | None:
        if request.headers.get("Upgrade", "").lower() == "websocket":
            return None
        found = static_response(request.path)
        if found is None:
            return connection.respond(404, "not found\n")
        status, ctype, body = found
        response = connection.respond(status, "")
        headers: Headers = response.headers
        del headers["Content-Type"], headers["Content-Length"]
        headers["Content-Type"] = ctype
        headers["Content-Length"] = str(len(body))
        response.body = body
        return response

    async def _handler(self, ws: ServerConnection) -> None:
        reader = asyncio.create_task(self._read(ws))
        try:
            await ws.send(self.hello_text)
            loop = asyncio.get_running_loop()
            start = loop.time()
            number = 5000
            for i in range(10**9):
                await asyncio.sleep(max(0.0, start + i / self.rate_hz - loop.time()))
                msg = self.frames[i % CYCLE_FRAMES]
                msg["frame"] = number
                await ws.send(orjson.dumps(msg).decode())
                number += 1
                if i % GAP_EVERY == GAP_EVERY - 1:
                    number += GAP_FRAMES
                if i == 10:
                    await ws.send(orjson.dumps({"type": "dropped", "count": DROPPED_NOTICE}).decode())
                if self.junk and i == 20:
                    for text in JUNK_TEXT:
                        await ws.send(text)
                    await ws.send(b"\x00\x01binary")
        except ConnectionClosed:
            pass
        finally:
            reader.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await reader

    async def _read(self, ws: ServerConnection) -> None:
        with contextlib.suppress(ConnectionClosed):
            async for raw in ws:
                self.received.append(orjson.loads(raw))
