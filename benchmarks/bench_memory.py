"""Does memory grow with frames? tracemalloc over label + solve and over the WebSocket fan-out.

    python benchmarks/bench_memory.py                       # 20 000 frames, 40 clients
    python benchmarks/bench_memory.py --frames 50000 --clients 100

Two parts, each warmed up first, then measured in chunks:

- ``process``: ``FrameProcessor`` (labeler + solver) on the simulator's target walk; the growth of
  Python allocations it keeps (the simulator's own block cache is left out).
- ``fanout``: the WebSocket publisher on 127.0.0.1 with ``--clients`` websockets clients in the
  same process, a quarter of them pausing now and then (they fall behind and catch up), fed
  pre-built pose frames every 1 ms.

Prints, per chunk, the traced bytes and the RSS, then the growth from the end of the first chunk
to the end (what is in flight at any moment is not growth) and its largest allocation sites.
``bench_e2e.py --only soak`` shows the daemon's RSS over minutes; this one says where any growth
is allocated. A flat figure is bytes per frame near zero after warm-up.
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import sys
import tracemalloc
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from vststream.kinematics import compile as compile_model
from vststream.labeling.processor import FrameProcessor
from vststream.sim import Simulator, preset
from vststream.template import load_demo


def _rss_mb() -> float:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * 4096 / 2**20


def _report(name: str, s0: tracemalloc.Snapshot, n_frames: int, skip: str = "") -> None:
    s1 = tracemalloc.take_snapshot()
    diffs = [d for d in s1.compare_to(s0, "traceback") if not (skip and any(skip in f.filename for f in d.traceback))]
    net = sum(d.size_diff for d in diffs)
    print(f"{name}: net traced growth {net / 1024:+.1f} KB over {n_frames} frames ({net / max(n_frames, 1):+.2f} B/frame)")
    for d in [d for d in diffs if d.size_diff > 0][:4]:
        where = d.traceback.format()[-2:]
        print(f"  {d.size_diff / 1024:+.1f} KB {d.count_diff:+d} blocks at {' | '.join(w.strip() for w in where)}")


def bench_process(frames: int, chunks: int) -> None:
    skel = compile_model(load_demo())
    warm = 2000
    sim = Simulator(skel, preset("target", frames=warm + frames, seed=1))
    proc = FrameProcessor([("Demo", skel)], rate_hz=240)
    for i in range(warm):
        proc.process(sim.frame(i).to_marker_frame())
    gc.collect()
    tracemalloc.start(8)
    per = frames // chunks
    s0 = None
    for c in range(chunks):
        for i in range(warm + c * per, warm + (c + 1) * per):
            proc.process(sim.frame(i).to_marker_frame())
        gc.collect()
        print(f"process: {warm + (c + 1) * per} frames, traced {tracemalloc.get_traced_memory()[0] / 1024:.1f} KB, "
              f"RSS {_rss_mb():.1f} MB", flush=True)
        if s0 is None:
            s0 = tracemalloc.take_snapshot()  # growth is counted from the end of the first chunk
    assert s0 is not None
    _report("process", s0, per * (chunks - 1), skip="vststream/sim/")
    tracemalloc.stop()


async def bench_fanout(frames: int, chunks: int, n_clients: int) -> None:
    from websockets.asyncio.client import connect

    from tests.e2e.helpers import demo_skeleton, pose_frame, topology
    from vststream.daemon import marker_positions_of
    from vststream.metrics import Registry
    from vststream.publishers.websocket import WebSocketPublisher, WebSocketSettings

    skel = demo_skeleton()
    pub = WebSocketPublisher(WebSocketSettings(host="127.0.0.1", port=0), metrics=Registry(), health=None,
                             marker_positions={skel.name: marker_positions_of(skel)})
    await pub.open()
    pub.set_topology([topology(skel)])
    got = [0] * n_clients

    async def reader(i: int, pauses: bool) -> None:
        async with connect(pub.url, compression=None, max_size=None) as ws:
            async for _ in ws:
                got[i] += 1
                if pauses and got[i] % 50 == 0:
                    await asyncio.sleep(0.05)

    tasks = [asyncio.create_task(reader(i, i % 4 == 0)) for i in range(n_clients)]
    while pub.client_count < n_clients:
        await asyncio.sleep(0.05)
    pre = [pose_frame(skel, i) for i in range(100)]  # building frames is not what is measured
    sent = 0

    async def run(n: int) -> None:
        nonlocal sent
        for _ in range(n):
            pub.publish(pre[sent % len(pre)])
            sent += 1
            await asyncio.sleep(0.001)

    await run(3000)
    gc.collect()
    tracemalloc.start(8)
    per = frames // chunks
    s0 = None
    for _ in range(chunks):
        await run(per)
        gc.collect()
        print(f"fanout: {sent} frames to {n_clients} clients, traced {tracemalloc.get_traced_memory()[0] / 1024:.1f} KB, "
              f"RSS {_rss_mb():.1f} MB", flush=True)
        if s0 is None:
            s0 = tracemalloc.take_snapshot()
    assert s0 is not None
    _report("fanout", s0, per * (chunks - 1))
    tracemalloc.stop()
    print(f"fanout: frames each client got: {min(got)}..{max(got)} of {sent}")
    for t in tasks:
        t.cancel()
    await asyncio.gather(*tasks, return_exceptions=True)
    await pub.close()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=20000, help="measured frames per part (after warm-up)")
    ap.add_argument("--chunks", type=int, default=4, help="report after each of this many equal chunks (at least 2)")
    ap.add_argument("--clients", type=int, default=40, help="WebSocket clients of the fan-out part")
    ap.add_argument("--only", choices=["process", "fanout"], default=None)
    args = ap.parse_args()
    if args.chunks < 2:
        ap.error("--chunks must be at least 2")
    if args.only in (None, "process"):
        bench_process(args.frames, args.chunks)
    if args.only in (None, "fanout"):
        asyncio.run(bench_fanout(args.frames, args.chunks, args.clients))
    return 0


if __name__ == "__main__":
    sys.exit(main())
