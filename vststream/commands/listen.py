"""``vststream listen udp://[HOST]:PORT``: print the VSTU pose datagrams that arrive (reference receiver)."""

from __future__ import annotations

import argparse
import socket
import sys
import time

from vststream.errors import VstStreamError
from vststream.frames import now_us
from vststream.sources.base import SourceUrl
from vststream.wire import pose_udp

NAME = "listen"
HELP = "print the UDP pose datagrams arriving on udp://[HOST]:PORT"

#: Receive buffer per datagram (the largest UDP payload).
RECV_BYTES = 65535


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("url", help="udp://:PORT, udp://HOST:PORT (multicast: udp://GROUP:PORT)")
    parser.add_argument("--count", type=int, default=0, help="stop after this many pose datagrams (0 = never)")
    parser.add_argument("--timeout", type=float, default=0.0, help="stop after this many seconds (0 = never)")
    parser.add_argument("--segments", action="store_true", help="print every segment of every pose")


def _bind(url: str) -> socket.socket:
    u = SourceUrl.parse(url)
    if u.scheme != "udp":
        raise VstStreamError(f"{url!r}: only udp:// is supported")
    host, _, port_s = u.netloc.rpartition(":")
    host = host.strip("[]")
    try:
        port = int(port_s)
    except ValueError:
        raise VstStreamError(f"{url!r}: expected udp://[HOST]:PORT") from None
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    import ipaddress

    is_mc = bool(host) and ipaddress.ip_address(host).is_multicast
    try:
        sock.bind(("" if is_mc else host, port))
    except OSError as exc:
        raise VstStreamError(f"{url!r}: cannot bind: {exc}") from exc
    if is_mc and family == socket.AF_INET:
        mreq = socket.inet_aton(host) + socket.inet_aton("0.0.0.0")
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, mreq)
    return sock


def run(args: argparse.Namespace) -> int:
    sock = _bind(args.url)
    sock.settimeout(0.5)
    print(f"listening on {args.url} (Ctrl-C to stop)", flush=True)
    topo: dict[tuple[int, int], pose_udp.TopologyDatagram] = {}
    poses = bad = 0
    t_end = time.monotonic() + args.timeout if args.timeout > 0 else None
    try:
        while (args.count <= 0 or poses < args.count) and (t_end is None or time.monotonic() < t_end):
            try:
                data, addr = sock.recvfrom(RECV_BYTES)
            except TimeoutError:
                continue
            try:
                d = pose_udp.decode(data)
            except pose_udp.UdpDecodeError as exc:
                bad += 1
                print(f"from {addr[0]}:{addr[1]}: not a VSTU datagram ({exc})", flush=True)
                continue
            if isinstance(d, pose_udp.TopologyDatagram):
                key = (d.subject_index, d.topology_id)
                if key not in topo:
                    names = ", ".join(s for s, _ in d.segments)
                    print(f"topology subject {d.subject_index} {d.name!r} ({len(d.segments)} segments: {names})", flush=True)
                topo[key] = d
                continue
            poses += 1
            t = topo.get((d.subject_index, d.topology_id))
            name = t.name if t else f"subject#{d.subject_index}"
            lat_ms = (now_us() - d.t_publish_us) / 1000.0
            occ = int(d.occluded.sum())
            first = ""
            if len(d.p):
                x, y, z = d.p[0]
                first = f" {t.segments[0][0] if t else 'seg0'}=({x:.1f}, {y:.1f}, {z:.1f})"
            resid = "-" if d.residual_mm is None else f"{d.residual_mm:.2f}"
            print(
                f"frame {d.frame} {name} quality {d.quality:.2f} residual {resid} mm "
                f"segments {len(d.p)} occluded {occ}{first} age {lat_ms:.2f} ms",
                flush=True,
            )
            if args.segments:
                for i, idx in enumerate(d.segment_index.tolist()):
                    sname = t.segments[idx][0] if t and idx < len(t.segments) else f"#{idx}"
                    p, q = d.p[i], d.q[i]
                    print(f"    {sname:<16} p=({p[0]:.1f}, {p[1]:.1f}, {p[2]:.1f}) "
                          f"q=({q[0]:.4f}, {q[1]:.4f}, {q[2]:.4f}, {q[3]:.4f}){' occluded' if d.occluded[i] else ''}")
    except KeyboardInterrupt:
        pass
    finally:
        sock.close()
    print(f"{poses} pose datagrams, {bad} not understood", file=sys.stderr)
    return 0
