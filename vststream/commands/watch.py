"""``vststream watch ws://HOST:PORT``: live frames/s, latency p50/p99 and per-subject quality, in place."""

from __future__ import annotations

import argparse
import asyncio
import sys
import time
from collections import deque

import numpy as np

from vststream.client import Client

NAME = "watch"
HELP = "show live frames/s, latency p50/p99 and per-subject quality of a running server"

#: Frames kept for the rolling statistics.
WINDOW_FRAMES = 2000


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("url", nargs="?", default="ws://127.0.0.1:8765", help="server URL (default ws://127.0.0.1:8765)")
    parser.add_argument("--token", help="bearer token")
    parser.add_argument("--interval", type=float, default=0.5, help="refresh period in seconds")
    parser.add_argument("--duration", type=float, default=0.0, help="stop after this many seconds (0 = never)")
    parser.add_argument("--once", action="store_true", help="print plain lines instead of refreshing in place")


def _pct(values: deque[float], q: float) -> float:
    return float(np.percentile(np.fromiter(values, float), q)) if values else float("nan")


async def _watch(args: argparse.Namespace) -> int:
    lat_total: deque[float] = deque(maxlen=WINDOW_FRAMES)
    lat_e2e: deque[float] = deque(maxlen=WINDOW_FRAMES)
    stamps: deque[float] = deque(maxlen=WINDOW_FRAMES)
    quality: dict[str, tuple[float, float | None, int, int]] = {}
    inplace = sys.stdout.isatty() and not args.once
    t_end = time.monotonic() + args.duration if args.duration > 0 else None
    last_print = 0.0
    lines_printed = 0
    n = 0
    async with Client(args.url, token=args.token) as client:
        async for f in client:
            n += 1
            now = time.monotonic()
            stamps.append(now)
            if "total" in f.latency_us:
                lat_total.append(f.latency_us["total"] / 1000.0)
            lat_e2e.append((f.t_received_us - f.t_publish_us) / 1000.0)
            for s in f.subjects:
                occ = sum(1 for seg in s.segments.values() if seg.occluded)
                seen = sum(1 for m in s.markers.values() if m is not None)
                quality[s.name] = (s.quality, s.residual_mm, occ, seen)
            if now - last_print >= args.interval:
                last_print = now
                span = stamps[-1] - stamps[0] if len(stamps) > 1 else 0.0
                fps = (len(stamps) - 1) / span if span > 0 else 0.0
                out = [
                    f"{args.url}  frame {f.frame}  {fps:7.1f} frames/s  received {n}  dropped {client.dropped}",
                    f"server receive→publish p50 {_pct(lat_total, 50):6.2f} ms  p99 {_pct(lat_total, 99):6.2f} ms"
                    f"   publish→here p50 {_pct(lat_e2e, 50):6.2f} ms  p99 {_pct(lat_e2e, 99):6.2f} ms",
                ]
                for name, (q, r, occ, seen) in sorted(quality.items()):
                    rs = "-" if r is None else f"{r:.2f}"
                    out.append(f"  {name:<20} quality {q:4.2f}  residual {rs:>6} mm  occluded segments {occ:3d}  markers seen {seen}")
                if inplace and lines_printed:
                    sys.stdout.write(f"\x1b[{lines_printed}F\x1b[J")
                sys.stdout.write("\n".join(out) + "\n")
                sys.stdout.flush()
                lines_printed = len(out)
            if t_end is not None and now >= t_end:
                break
    return 0


def run(args: argparse.Namespace) -> int:
    try:
        return asyncio.run(_watch(args))
    except KeyboardInterrupt:
        return 0
