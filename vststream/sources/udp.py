"""UDP source: one VSTM v1 message per datagram (``udp://HOST:PORT``).

URL forms: ``udp://0.0.0.0:9000``, ``udp://127.0.0.1:0`` (any free port; see ``bound``),
``udp://[::1]:9000``, ``udp://0.0.0.0:9000?group=239.1.2.3`` (join a multicast group; off by
default), ``?queue=64`` (receive queue bound, drop-oldest), ``?rcvbuf=4194304`` (socket receive
buffer asked of the kernel), ``?iface=ADDR`` (IPv4 multicast interface address, default any).
"""

from __future__ import annotations

import asyncio
import ipaddress
import logging
import socket
import struct
from typing import ClassVar

from vststream.errors import SourceError
from vststream.frames import MarkerFrame, now_us
from vststream.sources._bounded import DEFAULT_QUEUE_FRAMES, FrameChannel
from vststream.sources.base import RateLimitedLog, Source, SourceInfo, SourceUrl
from vststream.wire import vstm

log = logging.getLogger(__name__)

#: Receive buffer asked of the kernel by default (bursts at high rates while the loop is busy).
DEFAULT_RCVBUF_BYTES = 4 * 1024 * 1024


def parse_host_port(url: SourceUrl) -> tuple[str, int]:
    netloc = url.netloc
    if netloc.startswith("["):
        host, sep, rest = netloc[1:].partition("]")
        if not sep or not rest.startswith(":"):
            raise SourceError(f"source URL {url.raw!r}: IPv6 form is udp://[ADDR]:PORT")
        port_s = rest[1:]
    else:
        host, sep, port_s = netloc.rpartition(":")
        if not sep:
            raise SourceError(f"source URL {url.raw!r} has no port (udp://HOST:PORT)")
    try:
        port = int(port_s)
    except ValueError:
        raise SourceError(f"source URL {url.raw!r}: port {port_s!r} is not a number") from None
    if not 0 <= port <= 65535:
        raise SourceError(f"source URL {url.raw!r}: port {port} is out of range")
    return host or "0.0.0.0", port


class _Protocol(asyncio.DatagramProtocol):
    def __init__(self, source: UdpSource) -> None:
        self.source = source

    def datagram_received(self, data: bytes, addr: tuple[str | int, ...]) -> None:
        self.source._on_datagram(data)

    def error_received(self, exc: Exception) -> None:
        self.source._warn.warning("UDP receive error on %s: %s", self.source.url.raw, exc)


class UdpSource(Source):
    URL_FORMS: ClassVar[tuple[str, ...]] = (
        "udp://HOST:PORT",
        "udp://[::1]:PORT",
        "udp://0.0.0.0:PORT?group=239.1.2.3",
    )
    DESCRIPTION: ClassVar[str] = "VSTM v1 datagrams over UDP (IPv4/IPv6, optional multicast)"

    def __init__(self, url: SourceUrl) -> None:
        super().__init__(url)
        self.host, self.port = parse_host_port(url)
        self.group = url.query.get("group") or None
        self.iface = url.query.get("iface", "0.0.0.0")
        self.queue_frames = url.get_int("queue", DEFAULT_QUEUE_FRAMES)
        self.rcvbuf = url.get_int("rcvbuf", DEFAULT_RCVBUF_BYTES)
        if self.queue_frames < 1:
            raise SourceError(f"source URL {url.raw!r}: queue must be at least 1")
        try:
            self._family = socket.AF_INET6 if ipaddress.ip_address(self.host).version == 6 else socket.AF_INET
        except ValueError:
            self._family = socket.AF_INET  # a host name: resolved by bind
        if self.group is not None:
            try:
                g = ipaddress.ip_address(self.group)
            except ValueError:
                raise SourceError(
                    f"source URL {url.raw!r}: group {self.group!r} is not an IP address"
                ) from None
            if not g.is_multicast:
                raise SourceError(f"source URL {url.raw!r}: group {self.group} is not a multicast address")
            self._family = socket.AF_INET6 if g.version == 6 else socket.AF_INET
        self._channel = FrameChannel(self.queue_frames)
        self._transport: asyncio.DatagramTransport | None = None
        self._warn = RateLimitedLog(log)
        self.bound: tuple[str, int] | None = None

    @property
    def info(self) -> SourceInfo:
        extra = {"queue": str(self.queue_frames)}
        if self.bound is not None:
            extra["bound"] = f"{self.bound[0]}:{self.bound[1]}"
        if self.group:
            extra["group"] = self.group
        return SourceInfo(url=self.url.raw, kind="udp", description="VSTM v1 over UDP", extra=extra)

    def _make_socket(self) -> socket.socket:
        sock = socket.socket(self._family, socket.SOCK_DGRAM)
        try:
            if self.group is not None:
                # several receivers may share a multicast port; a unicast port stays exclusive so a
                # second daemon on the same port is an error, not a silent split of the stream
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            if self.rcvbuf > 0:
                try:
                    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, self.rcvbuf)
                except OSError:
                    log.info("could not set SO_RCVBUF=%d on %s", self.rcvbuf, self.url.raw)
            sock.bind((self.host, self.port))
            if self.group is not None:
                if self._family == socket.AF_INET:
                    mreq = struct.pack("4s4s", socket.inet_aton(self.group), socket.inet_aton(self.iface))
                    sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, mreq)
                else:
                    mreq6 = socket.inet_pton(socket.AF_INET6, self.group) + struct.pack("@I", 0)
                    sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_JOIN_GROUP, mreq6)
            sock.setblocking(False)
        except OSError as exc:
            sock.close()
            raise SourceError(f"cannot listen on {self.url.raw}: {exc}") from exc
        return sock

    async def open(self) -> None:
        loop = asyncio.get_running_loop()
        sock = self._make_socket()
        transport, _ = await loop.create_datagram_endpoint(lambda: _Protocol(self), sock=sock)
        self._transport = transport
        name = sock.getsockname()
        self.bound = (str(name[0]), int(name[1]))
        log.info("listening for VSTM datagrams on %s:%d", *self.bound)

    def _on_datagram(self, data: bytes) -> None:
        t_rx = now_us()
        out = vstm.decode(data)
        c = self.counters
        if isinstance(out, vstm.Rejected):
            c.corrupt_messages += 1
            c.corrupt_bytes += out.n_bytes
            self._warn.warning(
                "%s: datagram of %d bytes rejected: %s", self.url.raw, out.n_bytes, out.reason.value
            )
            return
        if out.invalid_points:
            c.invalid_points += out.invalid_points
            self._warn.warning(
                "%s: %d points with non-finite coordinates dropped", self.url.raw, out.invalid_points
            )
        if self._channel.put(out.to_marker_frame(t_receive_us=t_rx, source_id=self.url.raw)):
            c.dropped += 1

    async def read(self) -> MarkerFrame | None:
        return await self._channel.get()

    async def close(self) -> None:
        if self._transport is not None:
            self._transport.close()
            self._transport = None
        self._channel.close()
