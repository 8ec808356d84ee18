"""WebSocket publisher (PROTOCOLS.md section 2) with the HTTP side of the same port.

One mailbox and one relay task per client (DESIGN.md convention 7): ``publish`` never awaits. A
client whose relay is idle and whose transport buffer is empty gets the frame written at once:
the whole WebSocket frame (header + payload) is built once per frame per distinct subscription
and the same bytes go to ``transport.write`` of every client without an extension (measured with
benchmarks/bench_e2e.py: ~5 µs a client for 200 clients at 240 Hz, fan-out p50 ≈ 1 ms); a client
that negotiated permessage-deflate goes through websockets' own framing. Otherwise the frame goes
into the client's one-frame slot for its relay, and a frame still waiting there is replaced (latest
wins; counted, and told with a ``dropped`` notice when the client's rate is ``all``). Each frame is
encoded at most once per distinct subscription (``FrameEncoder`` cache).
A relay whose send does not finish within ``stall_timeout_s`` (the peer stopped reading, so the
write buffer sits above ``write_limit``) has its transport aborted: the buffer is freed and the
others never wait. permessage-deflate is off unless asked for (notes/fanout.md: it saturates near
6 000 messages/s).

HTTP on the same port: ``GET /healthz`` (200 while frames flow, 503 when the source is silent),
``GET /metrics`` (Prometheus text), any other GET goes to the browser viewer's
``static_response`` when that module is installed, else 404. A configured token is checked
before the upgrade (401): ``Authorization: Bearer <token>`` or ``?token=<token>``.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import http
import importlib
import logging
import socket
import ssl
import struct
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any
from urllib.parse import parse_qs, urlsplit

from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.datastructures import Headers
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response
from websockets.protocol import State

from vststream.errors import PublisherError
from vststream.frames import PoseFrame, now_us
from vststream.metrics import Registry
from vststream.publishers.base import Publisher, SubjectTopology
from vststream.wire import pose_binary
from vststream.wire.pose_json import (
    DEFAULT_SUBSCRIPTION,
    FORMAT_BINARY,
    SERVER_NAME,
    ClientMessageError,
    FrameEncoder,
    MarkerPlacement,
    Subscription,
    encode_dropped,
    encode_error,
    encode_hello,
    parse_client_message,
    topology_object,
)

log = logging.getLogger(__name__)

#: Largest client message accepted (bytes); a subscribe message is well under 4 KiB.
DEFAULT_MAX_MESSAGE_BYTES = 64 * 1024
#: Control messages (hello, error, dropped) waiting for one client; beyond it, errors are dropped.
CONTROL_QUEUE_BOUND = 16
#: A send that takes longer than this means the peer stopped reading: the connection is aborted.
DEFAULT_STALL_TIMEOUT_S = 3.0
#: Transport high-water mark per client (bytes): at most this is buffered for a slow client
#: (a few frames; more only delays a slow reader with stale frames).
DEFAULT_WRITE_LIMIT = 16 * 1024
#: Kernel send buffer per client socket (bytes, SO_SNDBUF; the kernel doubles it): bounds how many
#: stale frames can sit between the server and a slow reader.
DEFAULT_SOCKET_SEND_BUFFER = 16 * 1024
#: A connection that stays CLOSING this long (its peer does not answer the close) is aborted.
CLOSING_ABORT_S = 2.0
#: On shutdown, clients that have not completed the closing handshake after this are aborted (s).
SHUTDOWN_TIMEOUT_S = 1.0
#: Most simultaneous WebSocket clients; further upgrades get 503.
DEFAULT_MAX_CLIENTS = 2000
#: How often the watchdog looks for stalled clients (s).
WATCHDOG_PERIOD_S = 0.5


@dataclass(frozen=True, slots=True, kw_only=True)
class WebSocketSettings:
    host: str = "127.0.0.1"
    port: int = 8765
    token: str | None = None
    allowed_origins: tuple[str, ...] = ()
    tls_cert: str | None = None
    tls_key: str | None = None
    compression: bool = False
    max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES
    ping_interval_s: float | None = 5.0
    ping_timeout_s: float | None = 5.0
    stall_timeout_s: float = DEFAULT_STALL_TIMEOUT_S
    write_limit: int = DEFAULT_WRITE_LIMIT
    socket_send_buffer: int = DEFAULT_SOCKET_SEND_BUFFER
    max_clients: int = DEFAULT_MAX_CLIENTS


class _Client:
    """One connected client: its subscription, its one-frame slot and its control queue."""

    __slots__ = (
        "busy_since", "closing_since", "control", "dropped_pending", "dropped_total", "plain", "seen", "sent",
        "slot", "sub", "wake", "ws",
    )

    def __init__(self, ws: ServerConnection) -> None:
        self.ws = ws
        self.sub: Subscription = DEFAULT_SUBSCRIPTION
        self.slot: FrameEncoder | None = None
        self.control: deque[bytes] = deque()
        self.wake = asyncio.Event()
        self.seen = 0
        self.sent = 0
        self.dropped_pending = 0
        self.dropped_total = 0
        self.busy_since: float | None = None
        self.closing_since: float | None = None
        #: no extension (permessage-deflate) negotiated: a data frame on the wire is just header +
        #: payload, so the pre-built frame of ``_framed`` can be written to the transport directly
        self.plain = not ws.protocol.extensions

    def offer(self, enc: FrameEncoder, write_limit: int) -> bool:
        """Send or queue one frame; returns False when it replaced an unsent one.

        Fast path (the broadcast pattern): when the relay is idle, nothing is queued and the
        transport has flushed everything to the kernel, the frame is written to the connection
        right here, synchronously. A client whose bytes are still waiting takes the slot, so
        stale frames never pile up in user space for a slow reader.
        Otherwise it goes to the one-frame slot and the relay task sends it (latest wins).
        """
        sub = self.sub
        self.seen += 1
        if sub.rate == "divisor" and (self.seen - 1) % sub.divisor:
            return True
        ws = self.ws
        if (
            self.slot is None
            and self.busy_since is None
            and not self.control
            and not self.dropped_pending
            and ws.protocol.state is State.OPEN
            and ws.send_in_progress is None
            and ws.transport.get_write_buffer_size() == 0
        ):
            try:
                if self.plain:
                    # no extension: the frame is the same bytes for every such client, built once
                    ws.transport.write(_framed(enc, sub))
                else:
                    if sub.format == FORMAT_BINARY:
                        ws.protocol.send_binary(_binary(enc, sub))
                    else:
                        ws.protocol.send_text(enc.json(sub))
                    ws.send_data()
            except Exception:  # a connection failing under us: leave it to the handler
                return True
            self.sent += 1
            return True
        replaced = self.slot is not None
        self.slot = enc
        self.wake.set()
        if replaced:
            self.dropped_total += 1
            if sub.rate == "all":
                self.dropped_pending += 1
        return not replaced

    def post(self, msg: bytes, *, essential: bool = False) -> None:
        if len(self.control) >= CONTROL_QUEUE_BOUND:
            if not essential:
                return
            self.control.popleft()
        self.control.append(msg)
        self.wake.set()


def _declare(reg: Registry) -> None:
    reg.declare("vststream_ws_clients", "gauge", "Connected WebSocket clients.")
    reg.declare("vststream_ws_connections_total", "counter", "WebSocket connections accepted.")
    reg.declare("vststream_ws_rejected_total", "counter", "Upgrades refused, per reason.")
    reg.declare("vststream_ws_messages_sent_total", "counter", "Frame messages sent to WebSocket clients.")
    reg.declare("vststream_ws_client_dropped_total", "counter", "Frames a slow WebSocket client skipped (latest wins).")
    reg.declare("vststream_ws_stalled_total", "counter", "WebSocket clients aborted because they stopped reading.")
    reg.declare("vststream_ws_bad_messages_total", "counter", "Malformed messages received from WebSocket clients.")
    reg.declare("vststream_http_requests_total", "counter", "Plain HTTP requests on the WebSocket port, per path kind.")


class WebSocketPublisher(Publisher):
    """Serves hello + frames to every WebSocket client, and /healthz, /metrics, the viewer over HTTP."""

    def __init__(
        self,
        settings: WebSocketSettings | None = None,
        *,
        metrics: Registry | None = None,
        health: Callable[[], tuple[bool, str]] | None = None,
        marker_positions: Mapping[str, Mapping[str, MarkerPlacement]] | None = None,
    ) -> None:
        super().__init__()
        self.settings = settings or WebSocketSettings()
        self.metrics = metrics or Registry()
        self.health = health
        self.marker_positions: dict[str, Mapping[str, MarkerPlacement]] = dict(marker_positions or {})
        self._server: Server | None = None
        self._clients: set[_Client] = set()
        self._hello = encode_hello(server=SERVER_NAME, subjects=[])
        self._viewer: Any = None
        self._viewer_checked = False
        self._sent = 0
        self._watchdog_task: asyncio.Task[None] | None = None
        _declare(self.metrics)
        self.metrics.add_collector(self._collect)

    # -- lifecycle -------------------------------------------------------------------------

    @property
    def port(self) -> int:
        """The bound port (useful with port 0)."""
        if self._server is None:
            return self.settings.port
        for sock in self._server.sockets:
            return int(sock.getsockname()[1])
        return self.settings.port

    @property
    def url(self) -> str:
        scheme = "wss" if self.settings.tls_cert else "ws"
        host = self.settings.host
        if ":" in host:
            host = f"[{host}]"
        return f"{scheme}://{host}:{self.port}"

    async def open(self) -> None:
        s = self.settings
        ssl_ctx = None
        if s.tls_cert:
            ssl_ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
            try:
                ssl_ctx.load_cert_chain(s.tls_cert, s.tls_key)
            except (OSError, ssl.SSLError) as exc:
                raise PublisherError(f"websocket TLS: cannot load cert {s.tls_cert!r} / key {s.tls_key!r}: {exc}") from exc
        try:
            self._server = await serve(
                self._handler,
                s.host,
                s.port,
                compression="deflate" if s.compression else None,
                max_size=s.max_message_bytes,
                max_queue=4,
                write_limit=s.write_limit,
                ping_interval=s.ping_interval_s,
                ping_timeout=s.ping_timeout_s,
                close_timeout=CLOSING_ABORT_S,
                open_timeout=5.0,
                process_request=self._process_request,
                server_header=SERVER_NAME,
                ssl=ssl_ctx,
            )
        except OSError as exc:
            raise PublisherError(f"websocket: cannot listen on {s.host}:{s.port}: {exc}") from exc
        self._watchdog_task = asyncio.create_task(self._watchdog(), name="ws-watchdog")
        log.info("websocket listening on %s", self.url)

    async def close(self) -> None:
        server = self._server
        if server is None:
            return
        if self._watchdog_task is not None:
            self._watchdog_task.cancel()
        server.close()  # closes every connection with 1001 (going away)
        try:
            await asyncio.wait_for(server.wait_closed(), timeout=SHUTDOWN_TIMEOUT_S)
        except TimeoutError:
            for c in list(self._clients):
                c.ws.transport.abort()
        log.info("websocket closed")

    # -- topology and frames ---------------------------------------------------------------

    def set_topology(self, subjects: Sequence[SubjectTopology]) -> None:
        super().set_topology(subjects)
        objs = [
            topology_object(
                name=t.name, segments=t.segments, markers=t.markers, sticks=t.sticks,
                marker_positions=(
                    t.marker_positions if t.marker_positions is not None else self.marker_positions.get(t.name)
                ),
            )
            for t in self.topology
        ]
        self._hello = encode_hello(server=SERVER_NAME, subjects=objs)
        for c in self._clients:
            c.post(self._hello, essential=True)

    def set_marker_positions(self, positions: Mapping[str, Mapping[str, MarkerPlacement]]) -> None:
        self.marker_positions = dict(positions)
        self.set_topology(self.topology)

    def publish(self, frame: PoseFrame) -> None:
        if not self._clients:
            return
        enc = FrameEncoder(frame, t_publish_us=now_us())
        dropped = 0
        limit = self.settings.write_limit
        for c in self._clients:
            if not c.offer(enc, limit):
                dropped += 1
        if dropped:
            self.metrics.inc("vststream_ws_client_dropped_total", dropped)

    @property
    def client_count(self) -> int:
        return len(self._clients)

    def _collect(self) -> None:
        self.metrics.set("vststream_ws_clients", len(self._clients))
        self.metrics.set("vststream_ws_messages_sent_total", self._sent + sum(c.sent for c in self._clients))

    # -- HTTP side -------------------------------------------------------------------------

    def _process_request(self, conn: ServerConnection, request: Request) -> Response | None:
        upgrade = request.headers.get("Upgrade", "").lower() == "websocket"
        path = urlsplit(request.path).path
        if not upgrade:
            return self._http(conn, path)
        s = self.settings
        if s.token is not None and not self._token_ok(request):
            self.metrics.inc("vststream_ws_rejected_total", reason="token")
            resp = conn.respond(http.HTTPStatus.UNAUTHORIZED, "a valid token is required\n")
            resp.headers["WWW-Authenticate"] = 'Bearer realm="vststream"'
            return resp
        if s.allowed_origins:
            origin = request.headers.get("Origin")
            if origin is not None and origin not in s.allowed_origins:
                self.metrics.inc("vststream_ws_rejected_total", reason="origin")
                return conn.respond(http.HTTPStatus.FORBIDDEN, f"origin {origin!r} is not allowed\n")
        if len(self._clients) >= s.max_clients:
            self.metrics.inc("vststream_ws_rejected_total", reason="capacity")
            return conn.respond(http.HTTPStatus.SERVICE_UNAVAILABLE, "too many clients\n")
        return None

    def _token_ok(self, request: Request) -> bool:
        token = self.settings.token
        assert token is not None
        auth = request.headers.get("Authorization", "")
        if auth.lower().startswith("bearer ") and hmac.compare_digest(auth[7:].strip().encode(), token.encode()):
            return True
        q = parse_qs(urlsplit(request.path).query).get("token")
        return q is not None and len(q) > 0 and hmac.compare_digest(q[-1].encode(), token.encode())

    def _http(self, conn: ServerConnection, path: str) -> Response:
        if path == "/healthz":
            self.metrics.inc("vststream_http_requests_total", kind="healthz")
            ok, why = self.health() if self.health is not None else (True, "ok")
            return conn.respond(http.HTTPStatus.OK if ok else http.HTTPStatus.SERVICE_UNAVAILABLE, why + "\n")
        if path == "/metrics":
            self.metrics.inc("vststream_http_requests_total", kind="metrics")
            return _response(200, "text/plain; version=0.0.4; charset=utf-8", self.metrics.render().encode())
        viewer = self._viewer_module()
        if viewer is not None:
            got = viewer.static_response(path)
            if got is not None:
                self.metrics.inc("vststream_http_requests_total", kind="viewer")
                status, ctype, body = got
                return _response(int(status), str(ctype), bytes(body))
        self.metrics.inc("vststream_http_requests_total", kind="not_found")
        return conn.respond(http.HTTPStatus.NOT_FOUND, f"no such path: {path}\n")

    def _viewer_module(self) -> Any:
        if not self._viewer_checked:
            self._viewer_checked = True
            try:
                self._viewer = importlib.import_module("vststream.publishers.viewer")
            except ImportError:
                self._viewer = None
            if self._viewer is not None and not hasattr(self._viewer, "static_response"):
                self._viewer = None
        return self._viewer

    # -- one client ------------------------------------------------------------------------

    async def _handler(self, ws: ServerConnection) -> None:
        _bound_kernel_buffer(ws, self.settings.socket_send_buffer)
        client = _Client(ws)
        client.post(self._hello, essential=True)
        self._clients.add(client)
        self.metrics.inc("vststream_ws_connections_total")
        relay = asyncio.create_task(self._relay(client), name="ws-relay")
        try:
            async for msg in ws:
                self._on_message(client, msg)
        except ConnectionClosed:
            pass
        finally:
            self._clients.discard(client)
            self._sent += client.sent
            relay.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await relay
            if ws.state is not State.CLOSED:
                ws.transport.abort()

    def _on_message(self, client: _Client, msg: str | bytes) -> None:
        if isinstance(msg, bytes):
            self.metrics.inc("vststream_ws_bad_messages_total")
            client.post(encode_error("binary messages are not accepted; send a JSON text message"))
            return
        try:
            client.sub = parse_client_message(msg)
        except ClientMessageError as exc:
            self.metrics.inc("vststream_ws_bad_messages_total")
            client.post(encode_error(str(exc)[:500]))
            return
        client.seen = 0

    async def _relay(self, client: _Client) -> None:
        ws = client.ws
        while True:
            await client.wake.wait()
            client.wake.clear()
            try:
                while client.control:
                    client.busy_since = time.monotonic()
                    await ws.send(client.control.popleft(), text=True)
                enc = client.slot
                if enc is None:
                    client.busy_since = None
                    continue
                client.slot = None
                client.busy_since = time.monotonic()
                if client.dropped_pending:
                    n, client.dropped_pending = client.dropped_pending, 0
                    await ws.send(encode_dropped(n), text=True)
                sub = client.sub
                if sub.format == FORMAT_BINARY:
                    await ws.send(_binary(enc, sub), text=False)
                else:
                    await ws.send(enc.json(sub), text=True)
                client.busy_since = None
                client.sent += 1
            except ConnectionClosed:
                return

    async def _watchdog(self) -> None:
        """Abort clients whose send has been stuck (peer not reading) or that hang in CLOSING."""
        stall = self.settings.stall_timeout_s
        while True:
            await asyncio.sleep(WATCHDOG_PERIOD_S)
            now = time.monotonic()
            for c in list(self._clients):
                ws = c.ws
                if c.busy_since is not None and now - c.busy_since > stall:
                    self.metrics.inc("vststream_ws_stalled_total")
                    log.warning("websocket client %s stopped reading for %.1f s: connection aborted", _peer(ws), stall)
                    c.busy_since = None
                    ws.transport.abort()
                elif ws.state is State.CLOSING:
                    if c.closing_since is None:
                        c.closing_since = now
                    elif now - c.closing_since > CLOSING_ABORT_S:
                        ws.transport.abort()


def _bound_kernel_buffer(ws: ServerConnection, nbytes: int) -> None:
    """Cap the kernel's send buffer of one client socket.

    Without it the kernel (several MB on loopback, autotuned) swallows frames a slow client has
    not read, the user-space write buffer never fills, and "latest" or "all" with drops turns
    into an ever-growing backlog of stale frames (measured: 6 s behind after 8 s of reading at
    50 frames/s from a 240 Hz stream). With the cap the backlog stays at a few frames and the
    one-frame mailbox does its job.
    """
    if nbytes <= 0:
        return
    sock = ws.transport.get_extra_info("socket")
    if sock is None:
        return
    with contextlib.suppress(OSError):
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, nbytes)


def _binary(enc: FrameEncoder, sub: Subscription) -> bytes:
    """The binary encoding of a frame for a subscription, encoded once per distinct subscription."""
    key = sub.encoding_key
    data = enc.cached(key)
    if data is None:
        data = pose_binary.encode_frame(enc.frame, t_publish_us=enc.t_publish_us, subjects=sub.subjects, fields=sub.fields)
        enc.store(key, data)
    return data


#: FrameEncoder cache keys of the whole WebSocket frame (header + payload) per format.
_FRAMED_FORMAT = {FORMAT_BINARY: "ws-frame-binary"}


def _ws_header(opcode: int, length: int) -> bytes:
    """RFC 6455 header of an unfragmented, unmasked (server to client) frame without RSV bits."""
    if length < 126:
        return struct.pack("!BB", 0x80 | opcode, length)
    if length < 65536:
        return struct.pack("!BBH", 0x80 | opcode, 126, length)
    return struct.pack("!BBQ", 0x80 | opcode, 127, length)


def _framed(enc: FrameEncoder, sub: Subscription) -> bytes:
    """This frame for this subscription as one complete WebSocket frame, ready for
    ``transport.write``: built once per frame per distinct subscription, then the same bytes go
    to every client without an extension (websockets' ``send_text`` + ``send_data`` would frame
    and copy it again for each client: ~10 µs a client here)."""
    if sub is enc.last_sub:  # the previous client's subscription (usually the same object)
        return enc.last_framed
    subjects, fields, fmt = sub.encoding_key
    key = (subjects, fields, _FRAMED_FORMAT.get(fmt, "ws-frame-text"))
    data = enc.cached(key)
    if data is None:
        if fmt == FORMAT_BINARY:
            payload = _binary(enc, sub)
            data = _ws_header(0x2, len(payload)) + payload
        else:
            payload = enc.json(sub)
            data = _ws_header(0x1, len(payload)) + payload
        enc.store(key, data)
    enc.last_sub = sub
    enc.last_framed = data
    return data


def _peer(ws: ServerConnection) -> str:
    try:
        addr = ws.remote_address
        return f"{addr[0]}:{addr[1]}"
    except (TypeError, IndexError, OSError):
        return "?"


def _response(status: int, content_type: str, body: bytes) -> Response:
    try:
        reason = http.HTTPStatus(status).phrase
    except ValueError:
        reason = ""
    headers = Headers()
    headers["Content-Type"] = content_type
    headers["Content-Length"] = str(len(body))
    headers["Cache-Control"] = "no-store"
    return Response(status, reason, headers, body)
