"""``vststream probe URL [--seconds S]``: open any source and report what arrives.

What a user runs first when wiring up hardware: frames/s, points per frame, drops, corrupt bytes
and messages, resyncs and reconnects, printed once a second and as a summary.
"""

from __future__ import annotations

import argparse
import asyncio
import time

import numpy as np

from vststream.errors import SourceError
from vststream.frames import MarkerFrame
from vststream.sources.base import Source
from vststream.sources.registry import open_source

NAME = "probe"
HELP = "open a source URL and print frames/s, points per frame, drops and corrupt counts"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("url", help="source URL, e.g. udp://0.0.0.0:9000 (see `vststream sources`)")
    parser.add_argument("--seconds", type=float, default=5.0, help="how long to listen (default 5)")
    parser.add_argument("--quiet", action="store_true", help="print only the summary")


def _line(label: str, src: Source, n: int, points: list[int], elapsed: float) -> str:
    c = src.counters
    ppf = f"{np.mean(points):.1f} (min {min(points)}, max {max(points)})" if points else "-"
    rate = n / elapsed if elapsed > 0 else 0.0
    return (
        f"{label}: {rate:8.1f} frames/s  points/frame {ppf}  dropped {c.dropped}  "
        f"corrupt {c.corrupt_bytes} B / {c.corrupt_messages} msgs  invalid points {c.invalid_points}  "
        f"resyncs {c.resyncs}  reconnects {c.reconnects}"
    )


async def probe(url: str, seconds: float, quiet: bool = False) -> int:
    src = open_source(url)
    total = 0
    points: list[int] = []
    ended = False
    async with src:
        info = src.info
        print(f"probing {info.url} ({info.kind}: {info.description}) for {seconds:g} s")
        for k, v in info.extra.items():
            print(f"  {k}: {v}")
        t0 = time.monotonic()
        deadline = t0 + seconds
        window_t, window_n, window_pts = t0, 0, []
        last_frame: MarkerFrame | None = None
        while True:
            now = time.monotonic()
            if now >= deadline:
                break
            try:
                frame = await asyncio.wait_for(src.__anext__(), timeout=min(1.0, deadline - now))
            except StopAsyncIteration:
                ended = True
                break
            except TimeoutError:
                frame = None
            if frame is not None:
                total += 1
                window_n += 1
                points.append(frame.n)
                window_pts.append(frame.n)
                last_frame = frame
            now = time.monotonic()
            if not quiet and now - window_t >= 1.0:
                print(_line(f"{now - t0:5.1f} s", src, window_n, window_pts, now - window_t), flush=True)
                window_t, window_n, window_pts = now, 0, []
        elapsed = time.monotonic() - t0
    print(_line("summary", src, total, points, elapsed))
    if last_frame is not None:
        print(
            f"last frame {last_frame.frame}, capture time {last_frame.t_capture_us} µs, "
            f"ids {'yes' if last_frame.ids is not None else 'no'}"
        )
    if ended:
        print("the source ended (end of file)")
    if total == 0:
        print("no frames received")
        return 1
    return 0


def run(args: argparse.Namespace) -> int:
    if args.seconds <= 0:
        raise SourceError("--seconds must be positive")
    return asyncio.run(probe(args.url, args.seconds, args.quiet))
