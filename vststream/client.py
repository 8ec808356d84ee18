"""A Python client of the WebSocket API: an async iterator of typed frames, with reconnect.

::

    async with Client("ws://127.0.0.1:8765", subjects=["Demo"]) as client:
        async for frame in client:
            pelvis = frame.subjects[0].segments["Pelvis"]
            print(frame.frame, pelvis.p, pelvis.q)

The connection is reopened with a capped backoff when it drops (``reconnect=True``); the
subscription is sent again and ``client.hello`` is refreshed. A refused token (HTTP 401) is not
retried: it raises ``ClientError``. ``dropped`` counts frames the server said it skipped. The
subscription is sent right after the handshake: a frame published before the server has read it
comes with the default fields.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import socket
import time
from collections.abc import AsyncIterator, Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import Any, Self

import orjson
from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidStatus, InvalidURI

from vststream.errors import VstStreamError
from vststream.frames import now_us
from vststream.wire import pose_binary

log = logging.getLogger(__name__)

BACKOFF_FIRST_S = 0.2
BACKOFF_MAX_S = 5.0
#: Largest server message accepted by the client (bytes).
MAX_MESSAGE_BYTES = 16 * 1024 * 1024
#: Messages websockets may hold for us before it stops reading the socket.
RECEIVE_QUEUE_FRAMES = 4
#: Kernel receive buffer of the connection (SO_RCVBUF, bytes). TCP buffers what a slow reader has
#: not read yet: with the kernel's autotuned buffers (MB on loopback) a reader that falls behind
#: gets frames seconds old even with ``rate: "latest"``, and the server can't see it. A small buffer
#: lets the server's latest-wins mailbox skip frames for us instead (measured: lag bounded under
#: 1 s instead of growing past 6 s at 50 reads/s of a 240 Hz stream).
RECEIVE_BUFFER_BYTES = 16 * 1024

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]


class ClientError(VstStreamError):
    """The server refused the client (bad token, not a vststream server)."""


@dataclass(frozen=True, slots=True, kw_only=True)
class SubjectInfo:
    name: str
    segments: tuple[str, ...]
    parents: tuple[str | None, ...]
    markers: tuple[str, ...]
    sticks: tuple[tuple[str, str], ...]
    marker_positions: dict[str, tuple[str, Vec3]]  # marker -> (segment, local position mm)


@dataclass(frozen=True, slots=True, kw_only=True)
class Hello:
    server: str
    version: int
    subjects: tuple[SubjectInfo, ...]

    def subject(self, name: str) -> SubjectInfo | None:
        return next((s for s in self.subjects if s.name == name), None)


@dataclass(frozen=True, slots=True, kw_only=True)
class SegmentPose:
    p: Vec3  # mm, world
    q: Quat  # x, y, z, w
    occluded: bool
    local_p: Vec3 | None = None
    local_q: Quat | None = None


@dataclass(frozen=True, slots=True, kw_only=True)
class SubjectFrame:
    name: str
    quality: float
    residual_mm: float | None
    segments: dict[str, SegmentPose]
    markers: dict[str, Vec3 | None]


@dataclass(frozen=True, slots=True, kw_only=True)
class Frame:
    frame: int
    t_capture_us: int
    t_publish_us: int
    t_received_us: int  # when this client got it (this machine's clock)
    latency_us: dict[str, int]
    subjects: tuple[SubjectFrame, ...]
    unlabeled: tuple[Vec3, ...]

    def subject(self, name: str) -> SubjectFrame | None:
        return next((s for s in self.subjects if s.name == name), None)


def parse_hello(msg: dict[str, Any]) -> Hello:
    subjects = []
    for s in msg.get("subjects", []):
        segs = s.get("segments", [])
        mp = {
            m: (v["segment"], tuple(v["position"]))
            for m, v in (s.get("marker_positions") or {}).items()
        }
        subjects.append(
            SubjectInfo(
                name=s["name"],
                segments=tuple(x["name"] for x in segs),
                parents=tuple(x.get("parent") for x in segs),
                markers=tuple(s.get("markers", [])),
                sticks=tuple((a, b) for a, b in s.get("sticks", [])),
                marker_positions=mp,
            )
        )
    return Hello(server=str(msg.get("server", "")), version=int(msg.get("version", 0)), subjects=tuple(subjects))


def parse_json_frame(msg: dict[str, Any], t_received_us: int) -> Frame:
    subjects = []
    for s in msg.get("subjects", []):
        segs = {}
        for name, seg in (s.get("segments") or {}).items():
            loc = seg.get("local")
            segs[name] = SegmentPose(
                p=tuple(seg["p"]), q=tuple(seg["q"]), occluded=bool(seg.get("occluded", False)),
                local_p=tuple(loc["p"]) if loc else None, local_q=tuple(loc["q"]) if loc else None,
            )
        markers = {m: (tuple(v) if v is not None else None) for m, v in (s.get("markers") or {}).items()}
        subjects.append(
            SubjectFrame(
                name=s["name"], quality=float(s.get("quality", 0.0)), residual_mm=s.get("residual_mm"),
                segments=segs, markers=markers,
            )
        )
    return Frame(
        frame=int(msg["frame"]), t_capture_us=int(msg.get("t_capture_us", 0)),
        t_publish_us=int(msg.get("t_publish_us", 0)), t_received_us=t_received_us,
        latency_us=dict(msg.get("latency_us", {})), subjects=tuple(subjects),
        unlabeled=tuple(tuple(p) for p in msg.get("unlabeled", [])),
    )


def parse_binary_frame(data: bytes, hello: Hello | None, t_received_us: int) -> Frame:
    bf = pose_binary.decode_frame(data)
    subjects = []
    for s in bf.subjects:
        info = hello.subject(s.name) if hello is not None else None
        seg_names = info.segments if info else ()
        mk_names = info.markers if info else ()
        segs: dict[str, SegmentPose] = {}
        if s.p is not None and s.q is not None and s.occluded is not None:
            for i in range(s.p.shape[0]):
                name = seg_names[i] if i < len(seg_names) else f"#{i}"
                segs[name] = SegmentPose(
                    p=tuple(s.p[i].tolist()), q=tuple(s.q[i].tolist()), occluded=bool(s.occluded[i]),
                    local_p=tuple(s.local_p[i].tolist()) if s.local_p is not None else None,
                    local_q=tuple(s.local_q[i].tolist()) if s.local_q is not None else None,
                )
        markers: dict[str, Vec3 | None] = {}
        if s.markers is not None:
            for i, row in enumerate(s.markers.tolist()):
                name = mk_names[i] if i < len(mk_names) else f"#{i}"
                markers[name] = None if any(v != v for v in row) else tuple(row)
        resid = None if s.residual_mm != s.residual_mm else float(s.residual_mm)
        subjects.append(SubjectFrame(name=s.name, quality=s.quality, residual_mm=resid, segments=segs, markers=markers))
    unl = tuple(tuple(r) for r in bf.unlabeled.tolist()) if bf.unlabeled is not None else ()
    return Frame(
        frame=bf.frame, t_capture_us=bf.t_capture_us, t_publish_us=bf.t_publish_us, t_received_us=t_received_us,
        latency_us=bf.latency_us, subjects=tuple(subjects), unlabeled=unl,
    )


class Client:
    """Connects, subscribes, yields ``Frame`` records; reconnects when the connection drops."""

    def __init__(
        self,
        url: str,
        *,
        token: str | None = None,
        subjects: Sequence[str] | None = None,
        fields: Sequence[str] | None = None,
        rate: str | int = "all",
        format: str = "json",
        reconnect: bool = True,
        open_timeout_s: float = 5.0,
    ) -> None:
        self.url = url
        self.token = token
        self.reconnect = reconnect
        self.open_timeout_s = open_timeout_s
        sub: dict[str, Any] = {"type": "subscribe", "format": format}
        if subjects is not None:
            sub["subjects"] = list(subjects)
        if fields is not None:
            sub["fields"] = list(fields)
        sub["rate"] = {"divisor": rate} if isinstance(rate, int) else rate
        self._subscribe = orjson.dumps(sub)
        self._default_sub = subjects is None and fields is None and rate == "all" and format == "json"
        self.hello: Hello | None = None
        self.dropped = 0
        self.errors: list[str] = []
        self.connects = 0
        self._ws: ClientConnection | None = None
        self._closed = False

    async def __aenter__(self) -> Self:
        try:
            await self._connect()
        except (OSError, TimeoutError) as exc:
            reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else (str(exc) or type(exc).__name__)
            raise ClientError(f"{self.url}: cannot connect: {reason} (is `vststream serve` running there?)") from None
        return self

    async def __aexit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        self._closed = True
        if self._ws is not None:
            await self._ws.close()
            self._ws = None

    async def _connect(self) -> None:
        headers = {"Authorization": f"Bearer {self.token}"} if self.token else None
        try:
            ws = await connect(
                self.url, additional_headers=headers, compression=None, max_size=MAX_MESSAGE_BYTES,
                open_timeout=self.open_timeout_s, max_queue=RECEIVE_QUEUE_FRAMES,
            )
        except (InvalidURI, ValueError) as exc:
            raise ClientError(f"{self.url!r} is not a WebSocket URL (ws://HOST:PORT or wss://HOST:PORT): {exc}") from None
        except InvalidStatus as exc:
            code = exc.response.status_code
            if code in (401, 403):
                raise ClientError(f"{self.url}: server refused the connection (HTTP {code})") from exc
            raise
        _bound_receive_buffer(ws, RECEIVE_BUFFER_BYTES)
        self._ws = ws
        self.connects += 1
        if not self._default_sub:
            await ws.send(self._subscribe, text=True)

    def __aiter__(self) -> AsyncIterator[Frame]:
        return self._frames()

    async def _frames(self) -> AsyncIterator[Frame]:
        backoff = BACKOFF_FIRST_S
        while not self._closed:
            if self._ws is None:
                try:
                    await self._connect()
                    backoff = BACKOFF_FIRST_S
                except (OSError, InvalidHandshake, TimeoutError) as exc:
                    if not self.reconnect:
                        raise
                    log.info("connect to %s failed (%s); retrying in %.1f s", self.url, exc, backoff)
                    await asyncio.sleep(backoff)
                    backoff = min(2 * backoff, BACKOFF_MAX_S)
                    continue
            ws = self._ws
            assert ws is not None
            try:
                async for data in ws:
                    t_rx = now_us()
                    if isinstance(data, bytes):
                        yield parse_binary_frame(data, self.hello, t_rx)
                        continue
                    msg = orjson.loads(data)
                    kind = msg.get("type")
                    if kind == "frame":
                        yield parse_json_frame(msg, t_rx)
                    elif kind == "hello":
                        self.hello = parse_hello(msg)
                    elif kind == "dropped":
                        self.dropped += int(msg.get("count", 0))
                    elif kind == "error":
                        self.errors.append(str(msg.get("message", "")))
                        log.warning("server error: %s", msg.get("message"))
            except ConnectionClosed:
                pass
            self._ws = None
            if not self.reconnect or self._closed:
                return
            log.info("connection to %s lost; reconnecting", self.url)
            await asyncio.sleep(backoff)
            backoff = min(2 * backoff, BACKOFF_MAX_S)


async def wait_for_server(url: str, timeout_s: float = 10.0) -> None:
    """Wait until a WebSocket upgrade to ``url`` succeeds (a helper for scripts and tests)."""
    deadline = time.monotonic() + timeout_s
    last: BaseException | None = None
    while time.monotonic() < deadline:
        try:
            async with connect(url, compression=None, open_timeout=1.0):
                return
        except (OSError, InvalidHandshake, TimeoutError) as exc:
            last = exc
            await asyncio.sleep(0.1)
    raise TimeoutError(f"{url} did not accept a connection within {timeout_s} s: {last}")


def _bound_receive_buffer(ws: ClientConnection, nbytes: int) -> None:
    sock = ws.transport.get_extra_info("socket")
    if sock is None:
        return
    with contextlib.suppress(OSError):
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, nbytes)
