"""UDP publisher: one "VSTU" pose datagram per subject per frame to every target (PROTOCOLS.md §3).

Never awaits: ``publish`` calls ``sendto`` on a non-blocking socket; a full socket buffer drops
the datagram (counted). Topology datagrams go out at open, on every topology change and once a
second. Targets are unicast; a multicast group (224.0.0.0/4, ff00::/8) is refused unless
``multicast=True`` (then ``multicast_ttl`` applies, default 1 = the local network only).
"""

from __future__ import annotations

import asyncio
import ipaddress
import logging
import socket
import time
import zlib
from collections.abc import Sequence
from dataclasses import dataclass

from vststream.errors import PublisherError
from vststream.frames import PoseFrame, now_us
from vststream.metrics import Registry
from vststream.publishers.base import Publisher, SubjectTopology
from vststream.wire import pose_udp

log = logging.getLogger(__name__)

#: Seconds between two topology announcements.
TOPOLOGY_PERIOD_S = 1.0


@dataclass(frozen=True, slots=True, kw_only=True)
class UdpSettings:
    targets: tuple[tuple[str, int], ...]
    multicast: bool = False
    multicast_ttl: int = 1


def parse_target(text: str) -> tuple[str, int]:
    """``HOST:PORT`` or ``[v6]:PORT`` → (host, port); raise ``PublisherError``."""
    t = text.strip()
    if t.startswith("udp://"):
        t = t[6:]
    if t.startswith("["):
        host, _, rest = t[1:].partition("]")
        port_s = rest.lstrip(":")
    else:
        host, _, port_s = t.rpartition(":")
    try:
        port = int(port_s)
    except ValueError:
        raise PublisherError(f"UDP target {text!r}: expected HOST:PORT") from None
    if not host or not 0 < port < 65536:
        raise PublisherError(f"UDP target {text!r}: expected HOST:PORT with a port from 1 to 65535")
    return host, port


class UdpPublisher(Publisher):
    def __init__(self, settings: UdpSettings, *, metrics: Registry | None = None) -> None:
        super().__init__()
        if not settings.targets:
            raise PublisherError("UDP publisher: no targets")
        self.settings = settings
        self.metrics = metrics or Registry()
        self._socks: dict[int, socket.socket] = {}
        self._addrs: list[tuple[socket.socket, tuple[object, ...]]] = []
        self._topo_datagrams: list[bytes] = []
        self._topology_id = 0
        self._timer: asyncio.TimerHandle | None = None
        self._last_warn = -1e18
        self.sent = 0
        self.dropped = 0
        self.metrics.declare("vststream_udp_datagrams_sent_total", "counter", "UDP pose/topology datagrams sent.")
        self.metrics.declare("vststream_udp_dropped_total", "counter", "UDP datagrams dropped (socket buffer full or error).")
        self.metrics.add_collector(self._collect)

    def _collect(self) -> None:
        self.metrics.set("vststream_udp_datagrams_sent_total", self.sent)
        self.metrics.set("vststream_udp_dropped_total", self.dropped)

    async def open(self) -> None:
        loop = asyncio.get_running_loop()
        for host, port in self.settings.targets:
            try:
                infos = await loop.getaddrinfo(host, port, type=socket.SOCK_DGRAM)
            except OSError as exc:
                raise PublisherError(f"UDP target {host}:{port}: cannot resolve: {exc}") from exc
            family, _, _, _, addr = infos[0]
            ip = ipaddress.ip_address(addr[0])
            sock = self._socks.get(family)
            if sock is None:
                sock = socket.socket(family, socket.SOCK_DGRAM)
                sock.setblocking(False)
                self._socks[family] = sock
            if ip.is_multicast:
                if not self.settings.multicast:
                    raise PublisherError(
                        f"UDP target {host}:{port} is a multicast group: enable it with multicast = true"
                    )
                ttl = self.settings.multicast_ttl
                if family == socket.AF_INET:
                    sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, ttl)
                else:
                    sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_HOPS, ttl)
            self._addrs.append((sock, tuple(addr)))
        self._announce()
        log.info("UDP output to %s", ", ".join(f"{h}:{p}" for h, p in self.settings.targets))

    def set_topology(self, subjects: Sequence[SubjectTopology]) -> None:
        super().set_topology(subjects)
        key = repr([(t.name, t.segments) for t in self.topology]).encode()
        self._topology_id = zlib.crc32(key)
        n = len(self.topology)
        self._topo_datagrams = [
            pose_udp.encode_topology(
                subject_index=i, subject_count=n, topology_id=self._topology_id, name=t.name, segments=t.segments
            )
            for i, t in enumerate(self.topology)
        ]
        if self._addrs:
            self._send_topology()

    def _announce(self) -> None:
        self._send_topology()
        self._timer = asyncio.get_running_loop().call_later(TOPOLOGY_PERIOD_S, self._announce)

    def _send_topology(self) -> None:
        for d in self._topo_datagrams:
            self._send(d)

    def _send(self, data: bytes) -> None:
        for sock, addr in self._addrs:
            try:
                sock.sendto(data, addr)
                self.sent += 1
            except (BlockingIOError, InterruptedError):
                self.dropped += 1
            except OSError as exc:  # e.g. ECONNREFUSED reported from an earlier datagram
                self.dropped += 1
                now = time.monotonic()
                if now - self._last_warn >= 1.0:  # at most one line a second
                    self._last_warn = now
                    log.warning("UDP send to %s failed: %s (%d dropped so far)", addr, exc, self.dropped)

    def publish(self, frame: PoseFrame) -> None:
        if not self._addrs:
            return
        t_pub = now_us()
        index = {t.name: i for i, t in enumerate(self.topology)}
        for pose in frame.subjects:
            i = index.get(pose.name)
            if i is None:
                continue
            self._send(
                pose_udp.encode_pose(
                    pose, subject_index=i, frame=frame.frame, t_capture_us=frame.t_capture_us,
                    t_publish_us=t_pub, topology_id=self._topology_id,
                )
            )

    async def close(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
        for sock in self._socks.values():
            sock.close()
        self._addrs = []
