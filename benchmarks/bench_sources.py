"""Source and codec throughput: decode µs per frame, sustained frames/s per transport, serial line rate.

    python benchmarks/bench_sources.py [--quick]

Prints medians over repeats. Decode figures are one core, in process. Transport figures run the
emitter in another process (UDP, serial pty, slcan pty) or in a thread (CAN virtual) and count what
the source delivers; they depend on the machine's load (this one is shared), so read them as
orders of magnitude.
"""

from __future__ import annotations

import argparse
import asyncio
import importlib.util
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from vststream.frames import now_us  # noqa: E402
from vststream.sources.registry import open_source  # noqa: E402
from vststream.wire import can_frames, recording, serial_stream, vstm  # noqa: E402

EMIT = ROOT / "simulators" / "emit.py"


def load_emit() -> Any:
    spec = importlib.util.spec_from_file_location("bench_emit", EMIT)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules["bench_emit"] = mod
    spec.loader.exec_module(mod)
    return mod


def median_of(fn: Any, repeats: int) -> float:
    return statistics.median(fn() for _ in range(repeats))


# -- decode cost --------------------------------------------------------------------------------------


def decode_costs(n_points: int, n_frames: int, repeats: int) -> dict[str, float]:
    rng = np.random.default_rng(0)
    pts = [rng.uniform(-3000, 3000, (n_points, 3)) for _ in range(64)]
    msgs = [vstm.encode(p, frame=i, t_capture_us=i, ids=np.arange(n_points)) for i, p in enumerate(pts)]
    serial_bytes = [serial_stream.encode_serial(m) for m in msgs]
    can_msgs = [can_frames.encode_can(p, frame=i, t_capture_us=i) for i, p in enumerate(pts)]
    out: dict[str, float] = {}

    def udp() -> float:
        t0 = time.perf_counter()
        for i in range(n_frames):
            d = vstm.decode(msgs[i % 64])
            assert isinstance(d, vstm.Decoded)
            d.to_marker_frame(t_receive_us=now_us(), source_id="bench")
        return (time.perf_counter() - t0) / n_frames * 1e6

    def serial() -> float:
        dec = serial_stream.SerialFrameDecoder()
        t0 = time.perf_counter()
        for i in range(n_frames):
            for m in dec.feed(serial_bytes[i % 64]):
                d = vstm.decode(m)
                assert isinstance(d, vstm.Decoded)
                d.to_marker_frame(t_receive_us=now_us(), source_id="bench")
        return (time.perf_counter() - t0) / n_frames * 1e6

    def can() -> float:
        asm = can_frames.CanFrameAssembler()
        k = max(1, n_frames // 10)
        t0 = time.perf_counter()
        for i in range(k):
            # frame numbers must advance: re-encode cheaply by rewriting the frame field of the IDs
            for aid, data in can_msgs[i % 64]:
                asm.feed(aid, data, True)
            asm._recent.clear()
        return (time.perf_counter() - t0) / k * 1e6

    def rec() -> float:
        blob = recording.encode_header(0) + b"".join(recording.encode_record(m) for m in msgs) * (
            n_frames // 64 + 1
        )
        t0 = time.perf_counter()
        r = recording.RecordingReader()
        got = 0
        for j in range(0, len(blob), 1 << 16):
            for m in r.feed(blob[j : j + (1 << 16)]):
                vstm.decode(m)
                got += 1
        return (time.perf_counter() - t0) / got * 1e6

    def encode() -> float:
        t0 = time.perf_counter()
        for i in range(n_frames):
            vstm.encode(pts[i % 64], frame=i, t_capture_us=i)
        return (time.perf_counter() - t0) / n_frames * 1e6

    out["VSTM decode + MarkerFrame (UDP path)"] = median_of(udp, repeats)
    out["serial COBS+CRC + VSTM decode"] = median_of(serial, repeats)
    out["CAN assemble (N+2 CAN frames)"] = median_of(can, repeats)
    out[".vstm read + decode"] = median_of(rec, repeats)
    out["VSTM encode"] = median_of(encode, repeats)
    return out


# -- serial line rate ---------------------------------------------------------------------------------


def serial_line_rate(n_points: int, baud: int, decode_us: float) -> tuple[int, float, float]:
    rng = np.random.default_rng(1)
    framed = len(serial_stream.encode_serial(vstm.encode(rng.uniform(-3000, 3000, (n_points, 3)), frame=1)))
    wire_fps = baud / 10.0 / framed  # 8N1: 10 bits per byte
    decoder_fps = 1e6 / decode_us
    return framed, wire_fps, decoder_fps


# -- sustained transport throughput ---------------------------------------------------------------------


async def _drain(src: Any, want: int, idle_s: float = 2.0) -> tuple[int, float]:
    n = 0
    t_first = t_last = 0.0
    while n < want:
        try:
            await asyncio.wait_for(src.__anext__(), timeout=idle_s)
        except (TimeoutError, StopAsyncIteration):
            break
        t_last = time.perf_counter()
        if n == 0:
            t_first = t_last
        n += 1
    return n, (n - 1) / (t_last - t_first) if n > 1 and t_last > t_first else 0.0


def _emitter(*args: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, str(EMIT), "--scenario", "synthetic", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )


def _stop(p: subprocess.Popen[str]) -> None:
    if p.poll() is None:
        p.terminate()
        p.wait(5)
    if p.stdout:
        p.stdout.close()


async def udp_rate(n_points: int, frames: int) -> tuple[float, str]:
    async with open_source("udp://127.0.0.1:0?queue=100000") as src:
        port = src.info.extra["bound"].rsplit(":", 1)[1]
        p = _emitter(
            "--transport",
            "udp",
            "--to",
            f"127.0.0.1:{port}",
            "--points",
            str(n_points),
            "--frames",
            str(frames),
            "--fast",
        )
        try:
            n, fps = await _drain(src, frames)
        finally:
            _stop(p)
    return fps, f"{n}/{frames} delivered, dropped {src.counters.dropped}"


async def serial_pty_rate(n_points: int, frames: int) -> tuple[float, str]:
    p = _emitter(
        "--transport", "serial", "--pty", "--points", str(n_points), "--frames", str(frames), "--fast"
    )
    try:
        assert p.stdout is not None
        dev = p.stdout.readline().split(":", 1)[1].strip()
        async with open_source(f"serial://{dev}?queue=100000") as src:
            n, fps = await _drain(src, frames)
    finally:
        _stop(p)
    return fps, f"{n}/{frames} delivered (pty: no baud limit)"


async def slcan_rate(n_points: int, frames: int) -> tuple[float, str]:
    p = _emitter(
        "--transport",
        "can",
        "--interface",
        "slcan",
        "--pty",
        "--points",
        str(n_points),
        "--frames",
        str(frames),
        "--fast",
    )
    try:
        assert p.stdout is not None
        dev = p.stdout.readline().split(":", 1)[1].strip()
        async with open_source(f"can://slcan/{dev}?sleep_after_open=0&bitrate=1000000&queue=100000") as src:
            n, fps = await _drain(src, frames)
    finally:
        _stop(p)
    return fps, f"{n}/{frames} delivered (python-can slcan reads byte by byte)"


async def can_virtual_rate(n_points: int, frames: int, emit: Any) -> tuple[float, str]:
    channel = f"bench-{time.time_ns()}"
    async with open_source(f"can://virtual/{channel}?queue=100000") as src:
        sender = emit.CanBusSender("virtual", channel)
        make = emit.synthetic_frames(n_points=n_points, seed=1)
        th = threading.Thread(
            target=emit.stream,
            args=(sender, make),
            kwargs={"n_frames": frames, "rate_hz": 1000.0, "fast": True},
        )
        th.start()
        n, fps = await _drain(src, frames)
        th.join()
        sender.close()
    return fps, f"{n}/{frames} delivered (sender in a thread of the same process)"


async def file_rate(url: str, frames: int) -> tuple[float, str]:
    async with open_source(url) as src:
        n, fps = await _drain(src, frames)
    return fps, f"{n} frames"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer frames and repeats")
    args = ap.parse_args()
    repeats = 3 if args.quick else 5
    n_dec = 2000 if args.quick else 10000
    emit = load_emit()

    print(f"== decode cost, µs per frame (median of {repeats}) ==")
    costs: dict[int, dict[str, float]] = {}
    for n_points in (40, 400):
        costs[n_points] = decode_costs(n_points, n_dec if n_points == 40 else n_dec // 5, repeats)
        for name, us in costs[n_points].items():
            print(f"  {n_points:4d} points  {name:40s} {us:8.1f} µs  ({1e6 / us:9.0f} frames/s on one core)")

    print("== serial line-rate ceiling (8N1) ==")
    for n_points in (40, 400):
        dec_us = costs[n_points]["serial COBS+CRC + VSTM decode"]
        for baud in (921_600, 3_000_000):
            framed, wire, dec = serial_line_rate(n_points, baud, dec_us)
            verdict = "keeps up" if dec > wire else "DOES NOT keep up"
            print(
                f"  {n_points:4d} points  {baud:9d} baud: {framed} B/frame -> wire carries {wire:7.1f} frames/s;"
                f" decoder {dec:8.0f} frames/s ({dec / wire:5.0f}x): {verdict}"
            )

    runs = 1 if args.quick else 3
    print(f"== sustained transport throughput, frames/s delivered by the source (median of {runs}) ==")
    n_tx = 5000 if args.quick else 20000
    with_tmp = ROOT / ".bench_take.vstm"
    for n_points in (40, 400):
        cases: list[tuple[str, Any]] = [
            ("UDP loopback", lambda n=n_points: udp_rate(n, n_tx)),
            ("serial pty", lambda n=n_points: serial_pty_rate(n, n_tx // (1 if n == 40 else 4))),
            (
                "CAN virtual",
                lambda n=n_points: can_virtual_rate(n, max(200, n_tx // (20 if n == 40 else 200)), emit),
            ),
            ("CAN slcan pty", lambda n=n_points: slcan_rate(n, max(100, n_tx // (40 if n == 40 else 400)))),
        ]
        subprocess.run(
            [
                sys.executable,
                str(EMIT),
                "--scenario",
                "synthetic",
                "--record",
                str(with_tmp),
                "--points",
                str(n_points),
                "--frames",
                str(n_tx),
                "--fast",
            ],
            check=True,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        cases.append((".vstm replay fast", lambda: file_rate(f"file://{with_tmp}?fast=1", n_tx)))
        for name, make in cases:
            results = [asyncio.run(make()) for _ in range(runs)]
            fps = statistics.median(r[0] for r in results)
            print(f"  {n_points:4d} points  {name:20s} {fps:9.0f} frames/s   {results[-1][1]}")
        with_tmp.unlink(missing_ok=True)
    c3d = ROOT.parent / "shared" / "data" / "c3d" / "BTKData" / "PiG_Motion-FlatFoot-One.c3d"
    if c3d.exists():
        fps, note = asyncio.run(file_rate(f"file://{c3d}?fast=1&loop=1", 5000))
        print(f"    35 markers  C3D replay fast      {fps:9.0f} frames/s   {note}")


if __name__ == "__main__":
    main()
