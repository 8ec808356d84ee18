"""One contract for every source: real transports, the emitter in another process where it can be.

Each case delivers >= 99.9 % of 2 000 frames, in order, with positions equal to what was sent
(within the CAN quantisation): the simulator in process (``sim://``, unpaced), UDP, serial (pty),
CAN virtual (in process), CAN slcan (pty, emulator in another process), C3D replay, .vstm replay of
an emitter recording.
"""

from __future__ import annotations

import asyncio
import contextlib
import importlib.util
import itertools
import subprocess
import sys
import threading
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.conftest import shared_data
from vststream.frames import MarkerFrame
from vststream.sources.base import Source
from vststream.sources.c3d import read_c3d
from vststream.sources.registry import open_source
from vststream.wire import can_frames

ROOT = Path(__file__).resolve().parent.parent
EMIT = ROOT / "simulators" / "emit.py"
N_FRAMES = 2000
MIN_FRAMES = int(np.ceil(0.999 * N_FRAMES))
SEED = 11


def load_emit() -> Any:
    spec = importlib.util.spec_from_file_location("vststream_emit", EMIT)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules["vststream_emit"] = mod
    spec.loader.exec_module(mod)
    return mod


emit = load_emit()

Expected = Callable[[MarkerFrame], np.ndarray]


@dataclass
class Case:
    source: Source
    expected: Expected  # the points that were sent for a received frame
    tolerance_mm: float
    n_frames: int = N_FRAMES


def synthetic_expected(n_points: int, quantise: bool = False) -> Expected:
    make = emit.synthetic_frames(n_points=n_points, seed=SEED, rate_hz=1000.0, start_us=1_000_000)

    def expected(f: MarkerFrame) -> np.ndarray:
        pts = make(f.frame).points
        return can_frames.quantise(pts) if quantise else pts

    return expected


def start_emitter(*args: str) -> subprocess.Popen[str]:
    cmd = [
        sys.executable,
        str(EMIT),
        "--scenario",
        "synthetic",
        "--seed",
        str(SEED),
        "--rate",
        "1000",
        "--start-us",
        "1000000",
        "--frames",
        str(N_FRAMES),
        *args,
    ]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def first_line(proc: subprocess.Popen[str], prefix: str) -> str:
    assert proc.stdout is not None
    line = proc.stdout.readline().strip()
    assert line.startswith(prefix), (
        line,
        proc.stderr.read() if proc.poll() is not None and proc.stderr else "",
    )
    return line[len(prefix) :].strip()


def stop(proc: subprocess.Popen[str]) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
    for stream in (proc.stdout, proc.stderr):
        if stream is not None:
            stream.close()


@contextlib.asynccontextmanager
async def sim_case(tmp_path: Path) -> AsyncIterator[Case]:
    """The simulator source against a simulator of its own: noise, bursty occlusion (the point
    count varies), ghosts anywhere and near markers, shuffled order; unpaced (``realtime=0``)."""
    from vststream.sim import SimConfig, Simulator, load_model

    url = f"sim://?scenario=walk&noise=1&occlusion=0.1&ghosts=3&ghosts_near=2&seed={SEED}&realtime=0"
    cfg = SimConfig(scenario="walk", noise_mm=1.0, occlusion=0.1, ghosts=3, ghosts_near=2, seed=SEED)
    reference = Simulator(load_model(None), cfg)

    def expected(f: MarkerFrame) -> np.ndarray:
        return reference.frame(f.frame - cfg.first_frame).points

    async with open_source(url) as src:
        yield Case(source=src, expected=expected, tolerance_mm=0.0)


@contextlib.asynccontextmanager
async def udp_case(tmp_path: Path) -> AsyncIterator[Case]:
    src = open_source("udp://127.0.0.1:0?queue=4096")
    async with src:
        assert src.info.extra["bound"].startswith("127.0.0.1:")
        port = src.info.extra["bound"].rsplit(":", 1)[1]
        proc = start_emitter("--transport", "udp", "--to", f"127.0.0.1:{port}", "--points", "40")
        try:
            yield Case(source=src, expected=synthetic_expected(40), tolerance_mm=0.0)
        finally:
            stop(proc)


@contextlib.asynccontextmanager
async def serial_case(tmp_path: Path) -> AsyncIterator[Case]:
    proc = start_emitter("--transport", "serial", "--pty", "--fast", "--points", "40")
    try:
        dev = first_line(proc, "serial device:")
        async with open_source(f"serial://{dev}?baud=921600&queue=4096") as src:
            yield Case(source=src, expected=synthetic_expected(40), tolerance_mm=0.0)
    finally:
        stop(proc)


@contextlib.asynccontextmanager
async def can_virtual_case(tmp_path: Path) -> AsyncIterator[Case]:
    channel = f"contract-{id(tmp_path)}"
    async with open_source(f"can://virtual/{channel}?queue=4096") as src:
        sender = emit.CanBusSender("virtual", channel)
        make = emit.synthetic_frames(n_points=12, seed=SEED, rate_hz=1000.0, start_us=1_000_000)
        th = threading.Thread(
            target=emit.stream,
            args=(sender, make),
            kwargs={"n_frames": N_FRAMES, "rate_hz": 1000.0, "fast": True},
        )
        th.start()
        try:
            yield Case(source=src, expected=synthetic_expected(12, quantise=True), tolerance_mm=1e-9)
        finally:
            th.join(30)
            sender.close()


@contextlib.asynccontextmanager
async def can_slcan_case(tmp_path: Path) -> AsyncIterator[Case]:
    proc = start_emitter("--transport", "can", "--interface", "slcan", "--pty", "--fast", "--points", "8")
    try:
        dev = first_line(proc, "slcan device:")
        async with open_source(f"can://slcan/{dev}?bitrate=1000000&sleep_after_open=0&queue=4096") as src:
            yield Case(source=src, expected=synthetic_expected(8, quantise=True), tolerance_mm=1e-9)
    finally:
        stop(proc)


@contextlib.asynccontextmanager
async def c3d_case(tmp_path: Path) -> AsyncIterator[Case]:
    path = shared_data("c3d/BTKData/PiG_Motion-FlatFoot-One.c3d")
    trial = read_c3d(path)
    markers = trial.marker_points()

    def expected(f: MarkerFrame) -> np.ndarray:
        pts = markers[(f.frame - trial.first_frame) % trial.n_frames]
        return pts[np.isfinite(pts).all(axis=1)]

    async with open_source(f"file://{path}?fast=1&loop=1") as src:
        yield Case(source=src, expected=expected, tolerance_mm=0.0)


@contextlib.asynccontextmanager
async def vstm_case(tmp_path: Path) -> AsyncIterator[Case]:
    take = tmp_path / "take.vstm"
    proc = start_emitter("--record", str(take), "--fast", "--points", "40")
    assert proc.wait(60) == 0
    stop(proc)
    async with open_source(f"file://{take}?fast=1") as src:
        yield Case(source=src, expected=synthetic_expected(40), tolerance_mm=0.0)


CASES = {
    "sim": sim_case,
    "udp": udp_case,
    "serial-pty": serial_case,
    "can-virtual": can_virtual_case,
    "can-slcan-pty": can_slcan_case,
    "c3d-replay": c3d_case,
    "vstm-replay": vstm_case,
}


@pytest.mark.timeout(120)
@pytest.mark.parametrize("kind", list(CASES))
async def test_source_contract(kind: str, tmp_path: Path) -> None:
    async with CASES[kind](tmp_path) as case:
        src = case.source
        got: list[MarkerFrame] = []
        while len(got) < case.n_frames:
            try:
                f = await asyncio.wait_for(src.__anext__(), timeout=10.0)
            except (StopAsyncIteration, TimeoutError):
                break
            got.append(f)
        counters = src.counters.as_dict()
    assert len(got) >= MIN_FRAMES, (kind, len(got), counters)
    numbers = [f.frame for f in got]
    assert all(b > a for a, b in itertools.pairwise(numbers)), "frames out of order"
    for f in got:
        exp = case.expected(f)
        assert f.points.shape == exp.shape, (kind, f.frame)
        assert f.points.dtype == np.float64
        if case.tolerance_mm == 0.0:
            np.testing.assert_array_equal(f.points, exp)
        else:
            np.testing.assert_allclose(f.points, exp, atol=case.tolerance_mm, rtol=0)
        assert f.t_receive_us > 0 and f.source_id == src.url.raw
    assert counters["corrupt_bytes"] == 0 and counters["corrupt_messages"] == 0
    assert counters["frames"] == len(got)
