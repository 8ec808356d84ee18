"""UDP source: one VSTM v1 message per datagram (``udp://HOST:PORT``).

URL forms: ``udp://0.0.0.0:9000``, ``udp://127.0.0.1:0`` (any free port; see ``bound``),
``udp://[::1]:9000``, ``udp://0.0.0.0:9000?group=239.1.2.3`` (join a multicast group; off by
default), ``?queue=64`` (receive queue bound, drop-oldest), ``?rcvbuf=4194304`` (socket receive
buffer asked of the kernel), ``?iface=ADDR`` (IPv4 multicast interface address, default any).
"""

from __future__ import annotations

import asyncio
import contextlib
import ipaddress
import logging
import platform
import socket
import struct
import sys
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


#: Largest datagram read (a VSTM frame fits one UDP payload: at most 65 507 bytes over IPv4).
MAX_DATAGRAM_BYTES = 65536
#: Linux architectures whose socket option numbers are asm-generic's (not alpha, mips, parisc, sparc).
_GENERIC_SOCKET_ABI = ("x86_64", "i686", "i386", "aarch64", "arm64", "armv7l", "armv6l", "riscv64",
                       "ppc64le", "s390x", "loongarch64")
#: SO_TIMESTAMPNS control message: a ``struct timespec`` (two native longs).
_TIMESPEC = struct.Struct("@ll")
_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", None)
if _SO_TIMESTAMPNS is None and sys.platform == "linux" and platform.machine() in _GENERIC_SOCKET_ABI:
    _SO_TIMESTAMPNS = 35  # Python does not export it; asm-generic/socket.h (SO_TIMESTAMPNS_OLD)
_ANC_BYTES = socket.CMSG_SPACE(_TIMESPEC.size) if hasattr(socket, "CMSG_SPACE") else 0
#: A kernel arrival time further than this from now (µs) is a clock step, not a wait: ignored.
MAX_BUFFER_WAIT_US = 10_000_000


def kernel_receive_us(ancdata: list[tuple[int, int, bytes]], now: int) -> int:
    """The datagram's arrival time in the kernel (µs since the epoch, ``SO_TIMESTAMPNS``) from
    ``recvmsg``'s control messages; ``now`` when there is none or it is implausible. The time a
    datagram waited in the socket buffer then counts as part of its ingest latency."""
    for level, kind, data in ancdata:
        if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(data) >= _TIMESPEC.size:
            sec, nsec = _TIMESPEC.unpack_from(data)
            t = sec * 1_000_000 + nsec // 1000
            if 0 <= now - t <= MAX_BUFFER_WAIT_US:
                return int(t)
    return now


class _Protocol(asyncio.DatagramProtocol):
    """Event loops without ``add_reader`` (Windows' proactor): the loop's own datagram transport,
    receive time = when the datagram is read."""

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
        self._sock: socket.socket | None = None
        self._transport: asyncio.BaseTransport | None = None  # the fallback without add_reader
        self._stamped = False  # the kernel stamps arrival times (SO_TIMESTAMPNS)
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
        if _SO_TIMESTAMPNS is not None:
            try:
                sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
                self._stamped = True
            except OSError:
                log.info("no kernel receive timestamps on %s: receive time is when it is read", self.url.raw)
        name = sock.getsockname()
        try:
            loop.add_reader(sock.fileno(), self._on_readable)
            self._sock = sock
        except NotImplementedError:
            self._stamped = False
            self._transport, _ = await loop.create_datagram_endpoint(lambda: _Protocol(self), sock=sock)
        self.bound = (str(name[0]), int(name[1]))
        log.info("listening for VSTM datagrams on %s:%d", *self.bound)

    def _on_readable(self) -> None:
        """One datagram per wake-up (the loop calls again while more wait). Datagrams the daemon
        has not caught up with stay in the socket buffer, each with its arrival time: the
        pipeline's staleness rule, not the read, decides which to drop."""
        sock = self._sock
        if sock is None:
            return
        try:
            if self._stamped:
                data, anc, _flags, _addr = sock.recvmsg(MAX_DATAGRAM_BYTES, _ANC_BYTES)
                t_rx = kernel_receive_us(anc, now_us())
            else:
                data = sock.recv(MAX_DATAGRAM_BYTES)
                t_rx = now_us()
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:  # e.g. an ICMP error reported on the socket: the next read goes on
            self._warn.warning("UDP receive error on %s: %s", self.url.raw, exc)
            return
        self._on_datagram(data, t_rx)

    def _on_datagram(self, data: bytes, t_rx: int | None = None) -> None:
        """One datagram; t_rx: when it arrived (µs since the epoch; now when not given)."""
        if t_rx is None:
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
        self._hand_over(self._channel, (out.to_marker_frame(t_receive_us=t_rx, source_id=self.url.raw),))

    async def read(self) -> MarkerFrame | None:
        return await self._channel.get()

    async def close(self) -> None:
        if self._sock is not None:
            with contextlib.suppress(Exception):  # the loop may be closing too
                asyncio.get_running_loop().remove_reader(self._sock.fileno())
            self._sock.close()
            self._sock = None
        if self._transport is not None:
            self._transport.close()
            self._transport = None
        self._channel.close()
