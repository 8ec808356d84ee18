"""WebSocket fan-out cost per client: ``WebSocketPublisher.publish`` against bare socket writes.

    python benchmarks/bench_fanout.py                      # 200 clients, 240 Hz, 2 400 frames
    python benchmarks/bench_fanout.py --clients 500 --rate 120
    python benchmarks/bench_fanout.py --dry                # also: publish() with every write a no-op

The publisher runs in this process on 127.0.0.1 with the daemon's settings; the clients are
``bench_e2e``'s raw RFC 6455 readers in a child process (they read everything and keep nothing).
Frames are the daemon's ``PoseFrame``s (demo model, target walk, default subscription: ~6 KB of
JSON), made before timing. The frames alternate between two ways of sending:

- ``publish``: ``WebSocketPublisher.publish(frame)``, what the daemon does (a new encoder per
  frame, so the JSON encoding is in it, once per frame);
- ``writes``: the same frame, encoded and framed before timing, written to every client's
  transport in a bare loop: the kernel's share (``socket.send`` on loopback) plus asyncio's
  ``write``.

Each figure is the median (p99) over frames of the wall time of the one call, and that divided by
the clients. ``publish`` − ``writes`` is what the publisher itself adds per client (its checks,
the subscription, the encoding). The reader's count of messages shows every frame arrived.
``--dry`` then times 400 more ``publish`` calls with every transport's ``write`` replaced by a
no-op: the publisher's Python alone, without the kernel's work evicting it from the caches
between clients (on this VM the difference above is 2-3 times the dry figure).
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_e2e import _RawClient
from bench_encode import pose_frames

from vststream.publishers.websocket import (
    DEFAULT_SUBSCRIPTION,
    WebSocketPublisher,
    WebSocketSettings,
    _framed,
)
from vststream.wire.pose_json import FrameEncoder


async def _reader(port: int, n: int) -> None:
    """Child process: n raw clients; prints the message count of the one that got the fewest."""
    loop = asyncio.get_running_loop()
    counts = [0] * n

    def counter(i: int) -> object:
        def on_message(head: bytes) -> None:
            counts[i] += 1

        return on_message

    for i in range(n):
        done: asyncio.Future[None] = loop.create_future()
        tr, _ = await loop.create_connection(lambda i=i, done=done: _RawClient(counter(i), done), "127.0.0.1", port)
        key = base64.b64encode(os.urandom(16)).decode()
        tr.write(
            f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
            f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n".encode()
        )
    print("READY", flush=True)
    await loop.run_in_executor(None, sys.stdin.readline)
    print(f"MIN {min(counts)}", flush=True)


async def _main(args: argparse.Namespace) -> int:
    frames = pose_frames(args.frames)
    pub = WebSocketPublisher(WebSocketSettings(host="127.0.0.1", port=0))
    await pub.open()
    child = subprocess.Popen(
        [sys.executable, __file__, "--reader", "--port", str(pub.port), "--clients", str(args.clients)],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
    )
    assert child.stdin is not None and child.stdout is not None
    loop = asyncio.get_running_loop()
    line = await loop.run_in_executor(None, child.stdout.readline)
    assert line.startswith("READY"), line
    t_end = time.monotonic() + 30
    while pub.client_count < args.clients and time.monotonic() < t_end:
        await asyncio.sleep(0.05)
    await asyncio.sleep(0.5)  # the hellos go out
    clients = list(pub._clients)
    period = 1.0 / args.rate
    pre = [_framed(FrameEncoder(pf, t_publish_us=0), DEFAULT_SUBSCRIPTION) for pf in frames]
    t_pub: list[int] = []
    t_wr: list[int] = []
    t_next = time.perf_counter()
    for k, pf in enumerate(frames):
        t_next += period
        delay = t_next - time.perf_counter()
        await asyncio.sleep(max(delay, 0.0))
        if k % 2 == 0:
            t0 = time.perf_counter_ns()
            pub.publish(pf)
            t_pub.append(time.perf_counter_ns() - t0)
        else:
            data = pre[k]
            t0 = time.perf_counter_ns()
            for c in clients:
                c.ws.transport.write(data)
            t_wr.append(time.perf_counter_ns() - t0)
    if args.dry:
        # the publisher's Python alone: every transport's write a no-op for a while
        real = [c.ws.transport.write for c in clients]
        for c in clients:
            c.ws.transport.write = lambda data: None  # type: ignore[method-assign]
        t_dry = []
        for pf in frames[:400]:
            t0 = time.perf_counter_ns()
            pub.publish(pf)
            t_dry.append(time.perf_counter_ns() - t0)
        for c, wr in zip(clients, real, strict=True):
            c.ws.transport.write = wr  # type: ignore[method-assign]
        print(f"  dry publish (writes are no-ops): p50 {np.percentile(t_dry, 50) / 1000 / len(clients):.2f} µs a client")
    await asyncio.sleep(1.0)
    child.stdin.write("stop\n")
    child.stdin.flush()
    got = -1
    for line in child.stdout:
        if line.startswith("MIN "):
            got = int(line.split()[1])
            break
    child.wait(timeout=30)
    await pub.close()
    n = len(clients)
    p = np.array(t_pub) / 1000.0
    w = np.array(t_wr) / 1000.0
    print(f"{n} clients, {args.rate} Hz, {len(frames)} frames ({len(pre[0])} bytes each), "
          f"load {os.getloadavg()[0]:.2f}")
    for name, v in (("publish", p), ("writes", w)):
        print(f"  {name:8s} per frame p50 {np.percentile(v, 50):8.1f} µs  p99 {np.percentile(v, 99):8.1f} µs"
              f"  = p50 {np.percentile(v, 50) / n:5.2f} µs a client")
    print(f"  publisher's own share: {(np.percentile(p, 50) - np.percentile(w, 50)) / n:.2f} µs a client (p50)")
    print(f"  messages to the client with the fewest: {got} (hello + {len(frames)} frames = {len(frames) + 1})")
    return 0 if got == len(frames) + 1 else 1


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--clients", type=int, default=200)
    ap.add_argument("--rate", type=float, default=240.0)
    ap.add_argument("--frames", type=int, default=2400)
    ap.add_argument("--dry", action="store_true", help="also time publish() with every write a no-op (its Python alone)")
    ap.add_argument("--reader", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--port", type=int, default=0, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.reader:
        asyncio.run(_reader(args.port, args.clients))
        return 0
    return asyncio.run(_main(args))


if __name__ == "__main__":
    raise SystemExit(main())
